"""Loading a user's own SMPL model file (never shipped: its licence forbids it).

Two layouts are read:

- the official ``.npz`` (``np.load(..., allow_pickle=False)``: a file that
  needs pickle is refused);
- the official ``.pkl`` (Python 2 pickle with chumpy objects and a scipy
  sparse ``J_regressor``), read WITHOUT chumpy or unpickling arbitrary code:
  a restricted unpickler resolves only numpy's array/dtype/scalar
  reconstruction (protocol 5's ``_frombuffer`` too), ``copyreg._reconstructor``, ``_codecs.encode``,
  ``object`` and the set/frozenset/slice/complex builtins; chumpy classes and scipy.sparse matrices become inert stubs that
  only collect their pickled state, converted afterwards into plain arrays.
  Anything else in the file is an error (:class:`~mocapd.daemon.errors.ModelError`).

SMPL keys: ``v_template (6890,3)``, ``shapedirs (6890,3,B)``, ``posedirs
(6890,3,207)``, ``J_regressor (24,6890)``, ``weights (6890,24)``,
``kintree_table (2,24)`` (root parent 4294967295), ``f (13776,3)``.

The model's gender (:func:`smpl_gender`): the file's own ``gender`` key when it holds one
of neutral / male / female (or n / m / f, any case), else the official file names
(``SMPL_NEUTRAL``, ``SMPL_FEMALE``, ``SMPL_MALE``, ``basicModel_neutral_lbs_...``,
``basicModel_f_lbs_...``, ``basicmodel_m_lbs_...``, any case and suffix), else unknown (None).

The 26 Halpe keypoints are added from SMPL vertex ids that are well known from
the smplx package's ``vertex_ids`` table (nose, eyes, ears, toes, heels) and
the head-top vertex used by several SMPL-based pose datasets; the others are
SMPL joints (their J_regressor rows applied to the skinned vertices).
"""

from __future__ import annotations

import io
import logging
import pickle
import re
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import ModelError
from mocapd.fitting.body_model import GENDERS, BodyModel, _dense
from mocapd.fitting.types import HALPE_INDEX, N_BETAS, N_JOINTS, N_KP

log = logging.getLogger(__name__)

__all__ = [
    "SMPL_KEYPOINT_JOINTS",
    "SMPL_KEYPOINT_VERTICES",
    "load_smpl_pkl",
    "read_smpl_pkl",
    "smpl_arrays_to_model",
    "smpl_gender",
    "smpl_kp_regressor",
]

SMPL_N_VERTICES = 6890
# (vertices, joints) of the SMPL family's other models, to say what a refused file is
_SMPL_FAMILY = {
    (6890, 52): "an SMPL+H model (SMPL's body with 30 hand joints: 52 joints)",
    (10475, 55): "an SMPL-X model (10475 vertices, 55 joints: body, jaw, eyes, hands)",
    (778, 16): "a MANO hand model (778 vertices, 16 joints)",
    (5023, 5): "a FLAME head model (5023 vertices, 5 joints)",
}
# Halpe keypoint -> SMPL vertex id (6890-vertex topology).
SMPL_KEYPOINT_VERTICES = {
    "nose": 332, "l_eye": 2800, "r_eye": 6260, "l_ear": 583, "r_ear": 4071, "head": 411,
    "l_big_toe": 3216, "l_small_toe": 3226, "l_heel": 3387,
    "r_big_toe": 6617, "r_small_toe": 6624, "r_heel": 6787,
}  # fmt: skip
# Halpe keypoint -> SMPL joint index (keypoint = that joint's regressor row).
SMPL_KEYPOINT_JOINTS = {
    "l_shoulder": 16, "r_shoulder": 17, "l_elbow": 18, "r_elbow": 19, "l_wrist": 20,
    "r_wrist": 21, "l_hip": 1, "r_hip": 2, "l_knee": 4, "r_knee": 5, "l_ankle": 7,
    "r_ankle": 8, "neck": 12, "hip": 0,
}  # fmt: skip
assert len(SMPL_KEYPOINT_VERTICES) + len(SMPL_KEYPOINT_JOINTS) == N_KP


def smpl_kp_regressor(J_regressor: np.ndarray, n_vertices: int = SMPL_N_VERTICES) -> np.ndarray:
    """(26, V) keypoint regressor for SMPL's topology from its (24, V) J_regressor."""
    if n_vertices != SMPL_N_VERTICES:
        raise ModelError(
            f"SMPL keypoint vertex ids need the {SMPL_N_VERTICES}-vertex SMPL mesh; "
            f"this file has {n_vertices} vertices"
        )
    K = np.zeros((N_KP, n_vertices))
    for name, v in SMPL_KEYPOINT_VERTICES.items():
        K[HALPE_INDEX[name], v] = 1.0
    for name, j in SMPL_KEYPOINT_JOINTS.items():
        K[HALPE_INDEX[name]] = J_regressor[j]
    return K


# ----------------------------------------------------------------- unpickling
class _Stub:
    """Inert stand-in for a class of the pickle: keeps the pickled state only."""

    _module = ""
    _qualname = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj._state = {}
        obj._args = args
        return obj

    def __init__(self, *args, **kwargs) -> None:  # REDUCE with args: keep them only
        pass

    def __setstate__(self, state) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            d = dict(state[0] or {})
            d.update(state[1] or {})
            state = d
        # copyreg._reconstructor makes the object with object.__new__: no _state yet
        own = self.__dict__.setdefault("_state", {})
        if isinstance(state, dict):
            own.update(state)
        else:
            own["__state__"] = state

    def __repr__(self) -> str:
        return f"<stub {self._module}.{self._qualname}>"


def _stub_class(module: str, name: str, base: type) -> type:
    return type(name, (base,), {"_module": module, "_qualname": name})


class _ChumpyStub(_Stub):
    pass


class _SparseStub(_Stub):
    pass


def _safe_globals() -> dict:
    import _codecs
    import copyreg

    try:
        from numpy._core import multiarray as ma
    except ImportError:  # numpy < 2
        from numpy.core import multiarray as ma  # type: ignore[no-redef]
    ok = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("copy_reg", "_reconstructor"): copyreg._reconstructor,
        ("copyreg", "_reconstructor"): copyreg._reconstructor,
        ("__builtin__", "object"): object,
        ("builtins", "object"): object,
        ("_codecs", "encode"): _codecs.encode,
    }
    for mod in ("__builtin__", "builtins"):  # plain containers (chumpy keeps sets)
        for t in (set, frozenset, slice, complex):
            ok[(mod, t.__name__)] = t
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        ok[(mod, "_reconstruct")] = ma._reconstruct
        ok[(mod, "scalar")] = ma.scalar
    # pickle protocol 5 writes a contiguous array as _frombuffer(buf, dtype, shape, order[,
    # axis_order]): np.frombuffer(buf, dtype) reshaped (and transposed): no code of the file's
    # choosing runs, and frombuffer refuses a dtype holding objects
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        ok[(mod, "_frombuffer")] = _frombuffer
    return ok


def _frombuffer(buf, dtype, shape, order, axis_order=None):
    """numpy's ``_core.numeric._frombuffer`` (what protocol 5 pickles of arrays call), with
    its arguments checked: a bytes-like ``buf``, a dtype without objects, an order of "C",
    "F" or "K" (numpy's own is the same code, unchecked)."""
    if not isinstance(buf, bytes | bytearray | memoryview | pickle.PickleBuffer):
        raise pickle.UnpicklingError(f"array buffer of type {type(buf).__name__}")
    dt = np.dtype(dtype)
    if dt.hasobject:
        raise pickle.UnpicklingError(f"array of dtype {dt} holds Python objects")
    if order not in ("C", "F", "K"):
        raise pickle.UnpicklingError(f"array order {order!r}")
    a = np.frombuffer(buf, dtype=dt)
    if order == "K" and axis_order is not None:
        return a.reshape(shape, order="C").transpose(axis_order)
    return a.reshape(shape, order=order)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, f) -> None:
        super().__init__(f, encoding="latin1")
        self._ok = _safe_globals()
        self._stubs: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str):
        key = (module, name)
        if key in self._ok:
            return self._ok[key]
        if module == "chumpy" or module.startswith("chumpy."):
            base = _ChumpyStub
        elif module.startswith("scipy.sparse") and name in (
            "csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"
        ):  # fmt: skip
            base = _SparseStub
        else:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from a model file")
        if key not in self._stubs:
            self._stubs[key] = _stub_class(module, name, base)
        return self._stubs[key]


def _to_plain(obj):
    """Turn stubs into arrays (chumpy: its ``x``; sparse: a dense array)."""
    if isinstance(obj, _ChumpyStub):
        # a plain chumpy.Ch pickles its __dict__, the value under "x"; an operator
        # node (Select, transpose, ...) would need chumpy to evaluate: refused
        st = getattr(obj, "_state", {})
        if "x" in st:
            return np.asarray(_to_plain(st["x"]))
        raise ModelError(
            f"cannot read chumpy object {obj!r}: not a plain Ch array (convert the file to "
            "npz with chumpy installed, or use SMPL's npz release)"
        )
    if isinstance(obj, _SparseStub):
        st = getattr(obj, "_state", {})
        shape = st.get("_shape", st.get("shape"))
        fmt = obj._qualname[:3]
        try:
            import scipy.sparse as sp

            if fmt == "coo":
                row = st.get("row", st.get("coords", (None, None))[0])
                col = st.get("col", st.get("coords", (None, None))[1])
                return sp.coo_matrix((st["data"], (row, col)), shape=shape).toarray()
            cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
            m = cls((st["data"], st["indices"], st["indptr"]), shape=shape)
            # scipy checks only the index arrays' lengths: an index out of range (a corrupt
            # file) made toarray() write outside its array (a segfault, or a heap silently
            # corrupted)
            m.check_format(full_check=True)
            return m.toarray()
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"cannot read sparse matrix {obj!r}: {e}") from e
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_plain(v) for v in obj)
    return obj


def read_smpl_pkl(path) -> dict:
    """Read an SMPL ``.pkl`` into a dict of plain numpy arrays (no chumpy, no code run)."""
    path = Path(path)
    try:
        data = path.read_bytes()
        raw = _RestrictedUnpickler(io.BytesIO(data)).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError,
            LookupError) as e:  # (LookupError: _codecs.encode with an unknown codec's name)
        if data[:1] != b"\x80":  # no binary pickle's magic: pickle's own word ("could not find
            # MARK") did not say the file is text (an HTML page the download gave) or another format
            what = (f"the file starts with {data[:16]!r}: text or another format? SMPL's .pkl "
                    "files are binary pickles") if data else "the file is empty"  # fmt: skip
            raise ModelError(f"{path}: not a readable SMPL pickle ({e}; {what})") from e
        raise ModelError(f"{path}: not a readable SMPL pickle ({e})") from e
    if not isinstance(raw, dict):
        raise ModelError(f"{path}: expected a dict of SMPL arrays, got {type(raw).__name__}")
    try:
        return _to_plain(raw)
    except RecursionError as e:  # a list or chumpy object holding itself, or nested ~1000 deep
        raise ModelError(f"{path}: not a readable SMPL pickle (its objects nest too deeply or "
                         "hold themselves)") from e  # fmt: skip


_GENDER_WORDS = {"neutral": "neutral", "n": "neutral", "male": "male", "m": "male", "female": "female",
                 "f": "female"}
# the official files' names: SMPL_NEUTRAL / SMPL_FEMALE / SMPL_MALE (.pkl, .npz), and the
# SMPL website's basicModel_f_lbs_10_207_0_v1.0.0.pkl, basicmodel_m_lbs_10_207_0_v1.1.0.pkl,
# basicModel_neutral_lbs_10_207_0_v1.0.0.pkl (SMPLify's)
_GENDER_NAMES = (re.compile(r"smpl_(neutral|female|male)(?![a-z])", re.IGNORECASE),
                 re.compile(r"basicmodel_(neutral|f|m)_lbs_", re.IGNORECASE))


def smpl_gender(d, source=None) -> str | None:
    """The gender of the SMPL arrays ``d`` read from the file ``source``: its ``gender`` key
    (neutral / male / female, or n / m / f, any case; another value is said and left aside),
    else the official file name's, else None (not known)."""
    try:
        g = d.get("gender")
    except ModelError:  # an unreadable member that only names the gender: left out
        g = None
    if g is not None:
        v = g.item() if isinstance(g, np.ndarray) and g.size == 1 else g
        v = v.decode("latin-1") if isinstance(v, bytes) else v
        word = _GENDER_WORDS.get(v.strip().lower()) if isinstance(v, str) else None
        if word is not None:
            return word
        log.warning("%s: gender %r is none of %s; told by the file name if it is an official one",
                    source or "SMPL model", v, "/".join(GENDERS))  # fmt: skip
    if source is not None:
        stem = Path(source).name
        for pat in _GENDER_NAMES:
            if m := pat.match(stem):
                return _GENDER_WORDS[m.group(1).lower()]
    return None


def load_smpl_pkl(path) -> BodyModel:
    """Load an official SMPL ``.pkl`` as a :class:`BodyModel` with the Halpe-26 regressor."""
    path = Path(path)
    return smpl_arrays_to_model(read_smpl_pkl(path), name=path.stem, source=path)


def smpl_arrays_to_model(d: dict, name: str = "smpl", source=None) -> BodyModel:
    """Build a BodyModel from SMPL-layout arrays (npz or unpickled pkl); ``source``: the file
    they come from, for the warnings (a missing ``posedirs``)."""
    missing = [k for k in ("v_template", "shapedirs", "J_regressor", "weights") if k not in d]
    if "kintree_table" not in d:
        missing.append("kintree_table")
    if "f" not in d and "faces" not in d:
        missing.append("f")
    if missing:
        raise ModelError(f"SMPL model {name!r}: missing keys {missing}")
    who = f"SMPL model {name!r}"
    v = _dense(d["v_template"], np.float64, "v_template", who)
    J_reg = _dense(d["J_regressor"], np.float64, "J_regressor", who)  # dense or scipy.sparse
    kintree = _dense(d["kintree_table"], np.int64, "kintree_table", who)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ModelError(f"{who}: v_template must be (V, 3), got {v.shape}")
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        raise ModelError(f"{who}: kintree_table must be (2, {N_JOINTS}) (parent ids over "
                         f"joint ids), got {kintree.shape}")  # fmt: skip
    if J_reg.ndim != 2 or J_reg.shape[0] != N_JOINTS or kintree.shape[-1] != N_JOINTS:
        nj = J_reg.shape[0] if J_reg.ndim else 0
        what = (f"{nj} joints" if nj == kintree.shape[-1] else
                f"J_regressor has {nj} joints, kintree_table has {kintree.shape[-1]} joints")  # fmt: skip
        family = _SMPL_FAMILY.get((v.shape[0], nj)) if nj == kintree.shape[-1] else None
        if family is not None:  # what the file is, and what to use instead
            raise ModelError(f"{who}: this is {family}, not SMPL: only the 24-joint SMPL body is "
                             "supported; use the SMPL model file of the same gender (SMPL_NEUTRAL / "
                             "SMPL_MALE / SMPL_FEMALE .npz, or basicModel_*.pkl)")  # fmt: skip
        raise ModelError(f"{who}: {what}; only the 24-joint SMPL body is supported (not SMPL+H, "
                         "SMPL-X, MANO or FLAME)")  # fmt: skip
    if J_reg.shape[1] != v.shape[0]:
        raise ModelError(f"{who}: J_regressor must be ({N_JOINTS}, V) with V = {v.shape[0]} "
                         f"vertices of v_template, got {J_reg.shape}")  # fmt: skip
    if not np.array_equal(kintree[1], np.arange(N_JOINTS)):  # (its first row is read by joint id)
        raise ModelError(f"{who}: kintree_table's second row must be the joint ids 0..{N_JOINTS - 1} "
                         f"in order, got {kintree[1].tolist()}")  # fmt: skip
    parents = kintree[0].copy()
    parents[(parents < 0) | (parents >= 2**31)] = -1  # root stored as 4294967295
    sd = _dense(d["shapedirs"], np.float64, "shapedirs", who)
    if sd.ndim not in (2, 3):  # (V, 3, B) or flat (V*3, B); BodyModel checks the sizes
        raise ModelError(f"{who}: shapedirs must be (V, 3, B), got {sd.shape}")
    sd = sd[..., :N_BETAS]
    pd = d.get("posedirs")
    if pd is None or not np.any(pd):  # (BodyModel leaves all-zero posedirs out too)
        # every official SMPL file has them: a converted or cut-down file's mesh then differs
        # from SMPL's wherever a joint bends (the keypoints by up to ~1-2 cm)
        log.warning("%s: %s posedirs: the body is skinned without SMPL's pose blend shapes (plain "
                    "linear blend skinning), unlike the official SMPL model", source or who,
                    "no" if pd is None else "all-zero")  # fmt: skip
    faces = _dense(d.get("f", d.get("faces")), np.int64, "f", who)
    meta = {}
    gender = smpl_gender(d, source)
    if gender is not None:
        meta["provenance"] = f"user SMPL file, gender={gender}"
    return BodyModel(
        v_template=v,
        shapedirs=sd,
        J_regressor=J_reg,
        weights=d["weights"],
        parents=parents,
        faces=faces,
        kp_regressor=smpl_kp_regressor(J_reg, v.shape[0]),
        posedirs=pd,
        name=name,
        meta=meta,
        gender=gender,
    )
