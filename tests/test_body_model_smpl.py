"""Loading user SMPL files (npz and chumpy pkl, without chumpy) written by the test in SMPL's layout."""

from __future__ import annotations

import contextlib
import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp

from mocapd.daemon.errors import ModelError
from mocapd.fitting import load_body_model
from mocapd.fitting.body_model import BodyModel
from mocapd.fitting.smpl_io import SMPL_KEYPOINT_VERTICES, read_smpl_pkl
from mocapd.fitting.toy_body import make_toy_body
from mocapd.fitting.types import HALPE_INDEX, SMPL_PARENTS

V = 6890


@pytest.fixture(scope="module")
def smpl_arrays():
    """SMPL-sized arrays: the toy body's vertices tiled to 6890 with jitter."""
    toy = make_toy_body()
    rng = np.random.default_rng(0)
    idx = np.arange(V) % toy.n_vertices
    v = toy.v_template[idx] + rng.normal(scale=1e-3, size=(V, 3))
    Jreg = np.zeros((24, V))
    Jreg[:, : toy.n_vertices] = toy.J_regressor
    kintree = np.stack([SMPL_PARENTS, np.arange(24)]).astype(np.int64)
    kintree[0, 0] = 4294967295
    return {
        "v_template": v,
        "shapedirs": toy.shapedirs[idx],
        "posedirs": 1e-3 * rng.normal(size=(V, 3, 207)),
        "J_regressor": Jreg,
        "weights": toy.weights[idx],
        "kintree_table": kintree,
        "f": (toy.faces % V).astype(np.uint32),
    }


@pytest.fixture(scope="module")
def toy_npz_arrays():
    """The toy body in mocapd's own npz format, as arrays."""
    return make_toy_body().to_arrays()


def _fake_chumpy():
    """A module named chumpy.ch with a Ch class, standing in for chumpy while pickling."""
    pkg = types.ModuleType("chumpy")
    mod = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)
            self._dirty_vars = set()
            self.label = None

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    mod.Ch = Ch
    pkg.ch = mod
    return pkg, mod


@contextlib.contextmanager
def _modules(mods: dict):
    """Stand-in modules in sys.modules while pickling (the previous entries come back after)."""
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _write_pkl(path, arrays):
    pkg, mod = _fake_chumpy()
    with _modules({"chumpy": pkg, "chumpy.ch": mod}):
        d = dict(arrays)
        for k in ("v_template", "shapedirs", "weights"):
            d[k] = mod.Ch(d[k])
        d["J"] = mod.Ch(arrays["J_regressor"] @ arrays["v_template"])
        d["J_regressor"] = sp.csc_matrix(arrays["J_regressor"])
        d["bs_style"] = "lbs"
        d["bs_type"] = "lrotmin"
        with open(path, "wb") as f:
            pickle.dump(d, f, protocol=2)


def test_load_smpl_npz(tmp_path, smpl_arrays):
    path = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(path, **smpl_arrays)
    m = load_body_model(path)
    assert isinstance(m, BodyModel) and m.name == "SMPL_NEUTRAL"
    assert m.parents[0] == -1 and list(m.parents[1:]) == list(SMPL_PARENTS[1:])
    assert m.posedirs is not None and m.n_betas == 10
    for name, vid in SMPL_KEYPOINT_VERTICES.items():
        assert m.kp_regressor[HALPE_INDEX[name], vid] == 1.0
    np.testing.assert_allclose(
        m.kp_regressor[HALPE_INDEX["l_wrist"]], smpl_arrays["J_regressor"][20]
    )
    poses = np.random.default_rng(1).normal(scale=0.3, size=(2, 72))
    kp = m.keypoints(poses, np.ones(10))
    v = m.vertices(poses, np.ones(10))
    np.testing.assert_allclose(kp, np.einsum("kv,tvc->tkc", m.kp_regressor, v), atol=1e-9)


@pytest.mark.parametrize("which", ["smpl", "open"])
def test_joints_and_keypoints_are_joints_and_keypoints_bit_for_bit(tmp_path, smpl_arrays, which):
    """One forward pass for both (what npz_poses uses): the same bytes as joints() and
    keypoints() called apart, with posedirs (an SMPL file) and without (the open body), over
    one chunk of frames and over several (the last one short), per-frame betas, trans and
    scale; and its rotations' finite mask is a Rodrigues of the poses' own."""
    from mocapd.fitting import body_model as bm
    from mocapd.fitting.rotations import rotvec_to_rotmat

    if which == "smpl":
        np.savez(tmp_path / "SMPL_NEUTRAL.npz", **smpl_arrays)
        m = load_body_model(tmp_path / "SMPL_NEUTRAL.npz")
        assert m.posedirs is not None
    else:
        m = load_body_model("open")
    n = bm._CHUNK // m._kp_per_frame()  # frames in one chunk
    rng = np.random.default_rng(7)
    for T in (3, 2 * n + n // 3):
        poses = rng.normal(scale=0.4, size=(T, 72))
        poses[1, 30:33] = 1e200  # l_foot's: finite, but no rotation (a leaf: the joints stay finite)
        betas = rng.normal(scale=0.8, size=(T, m.n_betas))
        trans, scale = rng.normal(size=(T, 3)), rng.uniform(0.8, 1.2, T)
        for b, t, s in ((betas, trans, scale), (betas[0], None, 1.1), (None, trans[0], None)):
            with np.errstate(over="ignore", invalid="ignore"):
                J, K, finite = m.joints_and_keypoints(poses, b, t, s)
                J1, K1 = m.joints(poses, b, t, s), m.keypoints(poses, b, t, s)
                want = np.isfinite(rotvec_to_rotmat(poses.reshape(-1, 24, 3))).all(axis=(1, 2, 3))
            assert J.shape == (T, 24, 3) and K.shape == (T, 26, 3) and finite.dtype == bool
            assert J.tobytes() == J1.tobytes() and K.tobytes() == K1.tobytes(), (which, T)
            np.testing.assert_array_equal(finite, want)
            assert not finite[1] and finite[0] and finite[2:].all()
            assert np.isfinite(J[:2]).all()  # (what only the rotations' mask says)


def test_a_refine_job_s_poses_carry_the_joints_and_keypoints_of_each_refined_frame(tmp_path, smpl_arrays):
    """refined_poses (the refine job's BodyPose per frame, what its npz, BVH and MCAP topic
    get) places every frame in one forward pass: each frame's joints and keypoints are what
    joints() and keypoints() give for its own refined pose, translation, betas and scale."""
    from types import SimpleNamespace

    from mocapd.fitting.anerf.job import refined_poses

    np.savez(tmp_path / "SMPL_NEUTRAL.npz", **smpl_arrays)
    m = load_body_model(tmp_path / "SMPL_NEUTRAL.npz")
    rng = np.random.default_rng(3)
    T = 4
    refined = {"pose_aa": rng.normal(scale=0.3, size=(T, 24, 3)), "trans": rng.normal(size=(T, 3))}
    scene = SimpleNamespace(meta={"frame": "world", "seqs": [5, 6, 7, 8]}, n_frames=T,
                            betas=rng.normal(scale=0.8, size=(T, 10)), scale=rng.uniform(0.9, 1.1, T),
                            timestamps_ns=np.arange(T) * 16_666_667)
    out = refined_poses(scene, refined, m)
    assert [p.seq for p in out] == [5, 6, 7, 8]
    for f, p in enumerate(out):
        args = (refined["pose_aa"][f].reshape(1, 72), scene.betas[f], refined["trans"][f][None], scene.scale[f])
        np.testing.assert_allclose(p.joints_m, m.joints(*args)[0], atol=1e-12)
        np.testing.assert_allclose(p.keypoints_m, m.keypoints(*args)[0], atol=1e-12)
        assert p.scale == scene.scale[f] and np.array_equal(p.betas, scene.betas[f])


def test_load_smpl_pkl_without_chumpy(tmp_path, smpl_arrays):
    path = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    _write_pkl(path, smpl_arrays)
    assert "chumpy" not in sys.modules
    raw = read_smpl_pkl(path)
    assert isinstance(raw["shapedirs"], np.ndarray) and raw["shapedirs"].shape == (V, 3, 10)
    assert isinstance(raw["J_regressor"], np.ndarray) and raw["J_regressor"].shape == (24, V)
    assert raw["bs_style"] == "lbs"
    m = load_body_model(path)
    assert "chumpy" not in sys.modules
    ref = load_body_model_from_arrays(tmp_path, smpl_arrays)
    poses = np.random.default_rng(2).normal(scale=0.3, size=(3, 72))
    np.testing.assert_allclose(m.vertices(poses), ref.vertices(poses), atol=1e-12)
    np.testing.assert_allclose(m.keypoints(poses), ref.keypoints(poses), atol=1e-12)
    assert m.parents[0] == -1


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_plain_numpy_pkl_at_every_protocol(tmp_path, smpl_arrays, protocol):
    """An SMPL pkl of plain numpy arrays and a scipy sparse J_regressor, at protocol 5 too
    (pickle.HIGHEST_PROTOCOL: its arrays are rebuilt by numpy's ``_frombuffer``, which the
    restricted unpickler refused)."""
    d = dict(smpl_arrays, J_regressor=sp.csc_matrix(smpl_arrays["J_regressor"]))
    d["shapedirs"] = np.asfortranarray(d["shapedirs"])  # an F-ordered array: order "F"
    # one block in memory, its axes permuted: order "K" with axis_order
    d["posedirs"] = d["posedirs"].transpose(1, 0, 2).copy().transpose(1, 0, 2)
    path = tmp_path / f"SMPL_p{protocol}.pkl"
    with open(path, "wb") as f:
        pickle.dump(d, f, protocol=protocol)
    m = load_body_model(path)
    ref = load_body_model_from_arrays(tmp_path, smpl_arrays)
    poses = np.random.default_rng(2).normal(scale=0.3, size=(2, 72))
    np.testing.assert_array_equal(m.vertices(poses, np.ones(10)), ref.vertices(poses, np.ones(10)))


class _Evil:
    def __init__(self, *args):
        self.args = args

    def __reduce__(self):
        try:
            from numpy._core.numeric import _frombuffer
        except ImportError:  # numpy < 2
            from numpy.core.numeric import _frombuffer
        return _frombuffer, self.args


@pytest.mark.parametrize("args, what", [
    ((b"\0" * 8, np.dtype(object), (1,), "C"), "holds Python objects"),
    ((b"\0" * 8, np.dtype([("a", "f8"), ("o", "O")]), (1,), "C"), "holds Python objects"),
    ((sp.eye(1, format="csr"), np.dtype("f8"), (1,), "C"), "array buffer of type"),
    ((b"\0" * 8, np.dtype("f8"), (1,), "X"), "array order"),
])  # fmt: skip
def test_protocol5_array_reconstruction_is_checked(tmp_path, args, what):
    """_frombuffer is resolved only with a bytes buffer and a dtype without objects."""
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump({"v_template": _Evil(*args)}, f, protocol=5)
    with pytest.raises(ModelError, match=what):
        load_body_model(path)


def test_npz_members_read_only_when_needed(tmp_path, smpl_arrays, toy_npz_arrays):
    """An SMPL (or mocapd) npz with an unused object-array member (a converted file's
    pose_training_info dict; an object-array gender) loads: only the members needed are read;
    a needed member that is an object array is refused by name."""
    obj = np.array({"a": 1}, dtype=object)
    path = tmp_path / "SMPL_extra.npz"
    np.savez(path, **smpl_arrays, pose_training_info=obj, gender=np.array(["neutral"], dtype=object))
    m = load_body_model(path)
    ref = load_body_model_from_arrays(tmp_path, smpl_arrays)
    poses = np.random.default_rng(2).normal(scale=0.3, size=(2, 72))
    np.testing.assert_array_equal(m.keypoints(poses), ref.keypoints(poses))
    np.savez(tmp_path / "ours.npz", **toy_npz_arrays, notes=obj)
    assert load_body_model(tmp_path / "ours.npz").n_vertices == make_toy_body().n_vertices
    for key, arrays in (("shapedirs", smpl_arrays), ("weights", toy_npz_arrays)):
        bad = tmp_path / f"obj_{key}.npz"
        np.savez(bad, **{**arrays, key: np.array([arrays[key]], dtype=object)})
        with pytest.raises(ModelError, match=rf"obj_{key}\.npz: member '{key}' holds pickled objects"):
            load_body_model(bad)


def test_pkl_under_another_name_and_non_model_files(tmp_path, smpl_arrays):
    """What a file holds decides how it is read, not its name: an SMPL pickle saved without
    .pkl goes through the same chumpy-free reader; a file that is neither a zip nor a pickle
    is named as such (numpy's own message called any such file 'pickled data')."""
    path = tmp_path / "SMPL_NEUTRAL.model"
    _write_pkl(path, smpl_arrays)
    m = load_body_model(path)
    assert "chumpy" not in sys.modules and m.parents[0] == -1
    text = tmp_path / "notes.npz"
    text.write_text("not a model\n")
    with pytest.raises(ModelError, match=r"notes\.npz: not a body model: neither an \.npz"):
        load_body_model(text)


def load_body_model_from_arrays(tmp_path, arrays):
    p = tmp_path / "ref.npz"
    np.savez(p, **arrays)
    return load_body_model(p)


def test_pkl_with_foreign_classes_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump({"v_template": os.getcwd}, f, protocol=2)
    with pytest.raises(ModelError, match="refusing"):
        load_body_model(path)


def test_smpl_with_other_topology_is_refused(tmp_path, smpl_arrays):
    small = dict(smpl_arrays)
    for k in ("v_template", "shapedirs", "posedirs", "weights"):
        small[k] = small[k][:1000]
    small["J_regressor"] = small["J_regressor"][:, :1000]
    small["f"] = np.zeros((1, 3), np.uint32)
    path = tmp_path / "small.npz"
    np.savez(path, **small)
    with pytest.raises(ModelError, match="6890"):
        load_body_model(path)
    bad = dict(smpl_arrays)
    bad["J_regressor"] = np.zeros((52, V))
    np.savez(path, **bad)
    with pytest.raises(ModelError, match="24-joint"):
        load_body_model(path)


def test_chumpy_operator_nodes_are_refused(tmp_path, smpl_arrays):
    pkg, mod = _fake_chumpy()

    class Select:  # a chumpy operator node: its value needs chumpy to evaluate
        def __init__(self, a):
            self.a = a

    Select.__module__, Select.__qualname__ = "chumpy.reordering", "Select"
    reord = types.ModuleType("chumpy.reordering")
    reord.Select = Select
    with _modules({"chumpy": pkg, "chumpy.ch": mod, "chumpy.reordering": reord}):
        d = dict(smpl_arrays, shapedirs=Select(mod.Ch(smpl_arrays["shapedirs"])))
        del d["posedirs"]
        path = tmp_path / "op.pkl"
        with open(path, "wb") as f:
            pickle.dump(d, f, protocol=2)
    with pytest.raises(ModelError, match="not a plain Ch"):
        load_body_model(path)


def _without_posedirs(arrays):
    return {k: v for k, v in arrays.items() if k != "posedirs"}


@pytest.mark.parametrize(
    "key,value,msg",
    [
        ("J_regressor", lambda a: a["J_regressor"][:, :100], r"J_regressor must be \(24, V\)"),
        ("shapedirs", lambda a: np.zeros((100, 10)), r"flat shapedirs must be \(V\*3, B\)"),
        ("shapedirs", lambda a: np.zeros((3 * V, 0)), r"shapedirs .* no shape components"),
        ("shapedirs", lambda a: np.zeros((V, 3, 0)), r"shapedirs .* no shape components"),
        ("posedirs", lambda a: np.ones((100, 207)), r"flat posedirs must be \(V\*3, B\)"),
        ("kintree_table", lambda a: a["kintree_table"][0], r"kintree_table must be \(2, 24\)"),
        ("v_template", lambda a: np.full((V, 3), "x"), r"v_template must be an array of numbers"),
        ("weights", lambda a: a["weights"][:, :10], r"weights \(6890, 10\)"),
    ],
    ids=["J-columns", "flat-shapedirs", "flat-0-betas", "0-betas", "flat-posedirs",
         "1d-kintree", "string-vertices", "weights"],  # fmt: skip
)
def test_malformed_smpl_npz_is_a_model_error(tmp_path, smpl_arrays, key, value, msg):
    """A malformed SMPL file is a ModelError naming the file and the array, never numpy's
    broadcast / reshape / index error."""
    d = _without_posedirs(smpl_arrays)
    d[key] = value(smpl_arrays)
    path = tmp_path / "SMPL_BAD.npz"
    np.savez(path, **d)
    with pytest.raises(ModelError, match=r"SMPL_BAD\.npz: .*" + msg):
        load_body_model(path)


def test_malformed_smpl_pkl_names_the_file(tmp_path, smpl_arrays):
    d = _without_posedirs(smpl_arrays)
    d["kintree_table"] = d["kintree_table"][0]
    path = tmp_path / "bad.pkl"
    _write_pkl(path, d)
    with pytest.raises(ModelError, match=r"bad\.pkl: .*kintree_table must be \(2, 24\)"):
        load_body_model(path)


_SPARSE_OUT_OF_RANGE = """
import pickle, sys
import numpy as np, scipy.sparse as sp
from mocapd.daemon.errors import ModelError
from mocapd.fitting import load_body_model
J = np.zeros((24, 6890))
J[np.arange(24), 7 * np.arange(24)] = 1.0
for fmt, off in (("csc", 10**9), ("csc", -10**6), ("csr", 10**9)):
    m = getattr(sp, fmt + "_matrix")(J)
    m.indices = (m.indices + off).astype(np.int64)
    path = sys.argv[1] + f"/bad_{fmt}_{off}.pkl"
    with open(path, "wb") as f:
        pickle.dump({"J_regressor": m}, f, protocol=2)
    try:
        load_body_model(path)
    except ModelError as e:
        assert "bad_" in str(e) and "sparse matrix" in str(e) and "indices must be" in str(e), e
    else:
        raise AssertionError("loaded")
print("ok")
"""


def test_a_sparse_matrix_with_indices_out_of_range_is_refused_not_a_crash(tmp_path):
    """A pkl's scipy.sparse J_regressor whose row (csc) or column (csr) indices lie outside
    its shape (a corrupt file): scipy checks only the arrays' lengths, and toarray() wrote
    outside the dense array: the process died of a segfault. (In a child process.)"""
    import subprocess

    r = subprocess.run([sys.executable, "-c", _SPARSE_OUT_OF_RANGE, str(tmp_path)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stderr[-2000:])


def test_a_pkl_with_an_unknown_codec_or_objects_that_hold_themselves_is_refused(tmp_path):
    """_codecs.encode with a codec name no Python has raised LookupError, and a list (or a
    chumpy object's x) holding itself, or nested thousands deep, RecursionError: tracebacks
    out of load_body_model instead of a ModelError naming the file."""
    loop: list = []
    loop.append(loop)
    files = {
        "codec.pkl": b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x05\x00\x00\x00bogus\x86R.",
        "loop.pkl": pickle.dumps({"weights": loop}, protocol=2),
        "deep.pkl": b"\x80\x02}X\x01\x00\x00\x00x" + b"]" * 100000 + b"a" * 99999 + b"s.",
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ModelError, match=name.replace(".", r"\.") + ": not a readable SMPL pickle"):
            load_body_model(tmp_path / name)


def test_a_kintree_of_more_joints_than_the_regressor_is_named(tmp_path, smpl_arrays):
    """kintree_table of 52 joints with a 24-row J_regressor (an SMPL+H tree): the message named
    '24 joints; only the 24-joint SMPL body is supported', contradicting itself."""
    kt = np.stack([np.r_[SMPL_PARENTS, np.full(28, 20)], np.arange(52)])
    path = tmp_path / "mixed.npz"
    np.savez(path, **dict(_without_posedirs(smpl_arrays), kintree_table=kt))
    with pytest.raises(ModelError, match=r"mixed\.npz: .*kintree_table has 52 joints.*24-joint SMPL body"):
        load_body_model(path)


def _family(arrays, V_new, nj, parents, **extra):
    """``arrays`` re-sized to another SMPL-family model's vertices and joints (the layout its
    files have: kintree_table (2, nj), J_regressor (nj, V), weights (V, nj), extra keys)."""
    rng = np.random.default_rng(5)
    idx = np.arange(V_new) % V
    w = rng.random((V_new, nj))
    kt = np.stack([parents, np.arange(nj)]).astype(np.int64)
    kt[0, 0] = 4294967295
    return {"v_template": arrays["v_template"][idx], "shapedirs": arrays["shapedirs"][idx],
            "posedirs": np.zeros((V_new, 3, 9 * (nj - 1))), "J_regressor": rng.random((nj, V_new)),
            "weights": w / w.sum(1, keepdims=True), "kintree_table": kt,
            "f": np.zeros((1, 3), np.uint32), **extra}  # fmt: skip


def test_smpl_h_smpl_x_and_mano_files_are_named_as_such(tmp_path, smpl_arrays):
    """An SMPL+H, SMPL-X, MANO or FLAME file given where SMPL is expected was refused as '52 joints;
    ... (not SMPL-H/SMPL-X)' whatever it was (a MANO hand too): the message says what the file
    is and which file to use."""
    hands = [20, 22, 23, 20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35]
    smplh = np.r_[SMPL_PARENTS[:22], hands, np.array(hands) + 15 + (np.array(hands) < 22)]
    smplx = np.r_[SMPL_PARENTS[:22], 15, 15, 15, np.where(smplh[22:] < 22, smplh[22:], smplh[22:] + 3)]
    mano = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])
    cases = {
        "SMPLH_MALE.npz": (_family(smpl_arrays, V, 52, smplh, hands_componentsl=np.eye(45)),
                           r"an SMPL\+H model .*52 joints\)"),
        "SMPLX_NEUTRAL.npz": (_family(smpl_arrays, 10475, 55, smplx, lmk_faces_idx=np.zeros(51, int)),
                              r"an SMPL-X model \(10475 vertices, 55 joints.*\)"),
        "MANO_RIGHT.npz": (_family(smpl_arrays, 778, 16, mano, hands_components=np.eye(45)),
                           r"a MANO hand model \(778 vertices, 16 joints\)"),
        "FLAME2020.npz": (_family(smpl_arrays, 5023, 5, np.array([-1, 0, 1, 1, 1])),
                          r"a FLAME head model \(5023 vertices, 5 joints\)"),
    }  # fmt: skip
    for name, (arrays, what) in cases.items():
        path = tmp_path / name
        np.savez(path, **arrays)
        with pytest.raises(ModelError, match=rf"{name.replace('.', '[.]')}: .*this is {what}, not SMPL: "
                                             r"only the 24-joint SMPL body .*SMPL_NEUTRAL"):
            load_body_model(path)
    pkl = tmp_path / "SMPLH_male.pkl"
    _write_pkl(pkl, cases["SMPLH_MALE.npz"][0])
    with pytest.raises(ModelError, match=r"SMPLH_male\.pkl: .*this is an SMPL\+H model"):
        load_body_model(pkl)


def test_a_24_joint_file_with_another_joint_tree_is_refused(tmp_path, smpl_arrays):
    """24 joints but not SMPL's tree (a collar hung from spine2) or kintree's joint ids out of
    order loaded: every fit and pose output then read joint j as SMPL's joint j. The mocapd
    npz is checked the same way (BodyModel)."""
    kt = smpl_arrays["kintree_table"].copy()
    kt[0, 13] = 6
    path = tmp_path / "SMPL_other_tree.npz"
    np.savez(path, **dict(smpl_arrays, kintree_table=kt))
    with pytest.raises(ModelError, match=r"SMPL_other_tree\.npz: .*parents are not SMPL's joint tree "
                                         r"\(joint 13 'l_collar' has parent 6, SMPL's is 9\)"):
        load_body_model(path)
    kt = smpl_arrays["kintree_table"].copy()
    kt[1, [3, 4]] = kt[1, [4, 3]]
    np.savez(path, **dict(smpl_arrays, kintree_table=kt))
    with pytest.raises(ModelError, match=r"kintree_table's second row must be the joint ids 0\.\.23"):
        load_body_model(path)
    toy = make_toy_body().to_arrays()
    toy["parents"] = toy["parents"].copy()
    toy["parents"][16] = 12
    np.savez(tmp_path / "ours.npz", **toy)
    with pytest.raises(ModelError, match=r"ours\.npz: .*joint 16 'l_shoulder' has parent 12"):
        load_body_model(tmp_path / "ours.npz")


def test_an_smpl_file_without_posedirs_is_said(tmp_path, smpl_arrays, caplog):
    """An SMPL file without posedirs (or all zero) loaded as plain LBS without a word: a body
    that bends unlike SMPL's. It still loads; the warning names the file."""
    for name, arrays in (("SMPL_NOPOSE.npz", _without_posedirs(smpl_arrays)),
                         ("SMPL_ZEROPOSE.npz", dict(smpl_arrays, posedirs=np.zeros((V, 3, 207)))),
                         ("SMPL_FULL.npz", smpl_arrays)):  # fmt: skip
        np.savez(tmp_path / name, **arrays)
        caplog.clear()
        with caplog.at_level("WARNING", logger="mocapd.fitting.smpl_io"):
            m = load_body_model(tmp_path / name)
        said = [r.getMessage() for r in caplog.records if "posedirs" in r.getMessage()]
        if name == "SMPL_FULL.npz":
            assert m.posedirs is not None and not said
        else:
            assert m.posedirs is None and len(said) == 1 and name in said[0], said
            assert "without SMPL's pose blend shapes" in said[0]
    caplog.clear()
    pkl = tmp_path / "basicModel_m_nopose.pkl"
    _write_pkl(pkl, _without_posedirs(smpl_arrays))
    with caplog.at_level("WARNING", logger="mocapd.fitting.smpl_io"):
        load_body_model(pkl)
    assert any("basicModel_m_nopose.pkl: no posedirs" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("name,key,want", [
    ("SMPL_FEMALE.npz", None, "female"),
    ("SMPL_MALE.npz", None, "male"),
    ("smpl_neutral.npz", None, "neutral"),
    ("SMPL_FEMALE.pkl", None, "female"),
    ("basicModel_f_lbs_10_207_0_v1.0.0.pkl", None, "female"),
    ("basicmodel_m_lbs_10_207_0_v1.1.0.pkl", None, "male"),
    ("basicModel_neutral_lbs_10_207_0_v1.0.0.pkl", None, "neutral"),
    ("my_body.npz", np.array("female"), "female"),
    ("my_body.pkl", "Male", "male"),
    ("SMPL_MALE.npz", np.array(b"f"), "female"),  # the file's own key wins over its name
    ("my_body.npz", None, None),
    ("SMPL_MALES.npz", None, None),  # (not an official name)
    ("basicModel_m_nopose.pkl", None, None),
])
def test_an_smpl_file_says_its_gender_by_its_key_else_its_official_name(tmp_path, smpl_arrays, name, key, want):
    """Replay's POSES.npz said "neutral" whatever SMPL file was fitted; the model knows its
    gender now where the file tells it, and keeps it through mocapd's own npz format."""
    from mocapd.fitting.body_model import save_body_model

    arrays = dict(smpl_arrays) if key is None else dict(smpl_arrays, gender=key)
    path = tmp_path / name
    if name.endswith(".pkl"):
        _write_pkl(path, arrays)
    else:
        np.savez(path, **arrays)
    m = load_body_model(path)
    assert m.gender == want
    again = load_body_model(save_body_model(m, tmp_path / "ours.npz"))
    assert again.gender == want


def test_a_gender_key_of_another_value_is_said_and_the_name_tells(tmp_path, smpl_arrays, caplog):
    np.savez(tmp_path / "SMPL_FEMALE.npz", **dict(smpl_arrays, gender=np.array("unknown")))
    with caplog.at_level("WARNING", logger="mocapd.fitting.smpl_io"):
        m = load_body_model(tmp_path / "SMPL_FEMALE.npz")
    assert m.gender == "female"
    assert any("gender 'unknown' is none of neutral/male/female" in r.getMessage() for r in caplog.records)
    bad = make_toy_body().to_arrays()
    bad["gender"] = np.array("f")  # mocapd's own format: one of the three words, or no key
    np.savez(tmp_path / "ours.npz", **bad)
    with pytest.raises(ModelError, match=r"ours\.npz: .*gender must be one of neutral, male, female.*'f'"):
        load_body_model(tmp_path / "ours.npz")


def test_the_open_body_is_neutral():
    """Its shape space spans anny's whole gender range (provenance: sampling.gender 0..1)."""
    import json

    m = load_body_model("open")
    assert m.gender == "neutral"
    from mocapd.fitting.body_model import OPEN_BODY_PATH

    assert load_body_model(str(OPEN_BODY_PATH)).gender == "neutral"  # (its file by its path: the same body)
    assert json.loads(m.meta["provenance"])["sampling"]["gender"] == ["uniform", 0.0, 1.0]


@pytest.mark.parametrize("name,want", [("SMPL_FEMALE.npz", "female"), ("my_body.npz", "neutral")])
def test_replay_poses_npz_carries_the_fitted_models_gender(tmp_path, smpl_arrays, monkeypatch, caplog, name, want):
    """POSES.npz's gender is the body model's (it was "neutral" always); a model that does not
    say is written "neutral", and the log says why."""
    import mocapd.daemon.replay as rp
    from mocapd.daemon.cli import build_parser
    from tests.daemon_fakes import FakeFitter, FakeRig, FakeSink, make_components

    np.savez(tmp_path / name, **smpl_arrays)
    fitter = FakeFitter()
    fitter.body = load_body_model(tmp_path / name)
    monkeypatch.setattr(rp, "default_components", lambda: make_components(
        FakeRig(fps=30, n_frames=5, file_time=True), [FakeSink()], fitter=fitter))
    vid = tmp_path / "cam01.mp4"
    vid.write_bytes(b"")
    out = tmp_path / "poses.npz"
    args = build_parser("replay").parse_args(["replay", str(vid), "--no-outputs", "--out-poses", str(out)])
    with caplog.at_level("INFO", logger="mocapd.replay"):
        assert rp.main(args) == 0  # (the verb's main: the CLI's log set-up is not under test)
    with np.load(out) as z:
        assert str(z["gender"]) == want and len(z["poses"]) == 5
    said = [r.getMessage() for r in caplog.records if "does not say its gender" in r.getMessage()]
    assert len(said) == (want == "neutral" and name == "my_body.npz")


@pytest.mark.parametrize("configured,want", [(None, "female"), ("male", "male")])
def test_an_amass_output_says_the_fitted_models_gender_unless_its_own_is_set(tmp_path, smpl_arrays, configured,
                                                                            want):
    """An ``amass`` output's takes said the config's ``gender`` (default "neutral") whatever body
    was fitted; now the body model's, unless the output sets its own."""
    import dataclasses

    from mocapd.daemon.pipeline import Pipeline
    from mocapd.daemon.sinks import build_sinks
    from tests.daemon_fakes import FakeFitter, FakeRig, config, make_components

    np.savez(tmp_path / "SMPL_FEMALE.npz", **smpl_arrays)
    fitter = FakeFitter()
    fitter.body = load_body_model(tmp_path / "SMPL_FEMALE.npz")
    out = {"kind": "amass", "path": str(tmp_path / "take.npz")} | ({"gender": configured} if configured else {})
    comp = dataclasses.replace(make_components(FakeRig(fps=30, n_frames=5, file_time=True), fitter=fitter),
                               build_sinks=build_sinks)
    pipe = Pipeline(config(1, tmp=tmp_path, outputs=[out]), comp, lossless=True)
    pipe.start()
    try:
        assert pipe.wait_done(20)
    finally:
        pipe.stop(3)
    with np.load(tmp_path / "take.npz") as z:
        assert str(z["gender"]) == want and len(z["poses"]) == 5
        assert str(z["body"]) == "SMPL_FEMALE"  # (whose shape space its betas are in: replay --poses checks it)


def test_an_npz_named_pkl_is_read_as_the_npz_it_is(tmp_path, smpl_arrays):
    """What a file holds decides how it is read: an SMPL npz saved as ``.pkl`` went to the
    pickle reader on its suffix ('not a readable SMPL pickle (A load persistent id instruction
    was encountered, ...)'), though its first bytes say zip."""
    np.savez(tmp_path / "SMPL_NEUTRAL.npz", **smpl_arrays)
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    os.replace(tmp_path / "SMPL_NEUTRAL.npz", path)
    m = load_body_model(path)
    assert m.n_vertices == V and m.gender == "neutral" and m.posedirs is not None


def test_a_text_file_named_pkl_is_said_to_be_no_pickle(tmp_path):
    """A text file named .pkl (a README saved under the model's name, an HTML login page the
    download gave): pickle's own 'could not find MARK' was all the message said."""
    path = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    path.write_text("<!DOCTYPE html><html>please log in</html>\n")
    with pytest.raises(ModelError, match=r"lbs_10_207_0_v1\.0\.0\.pkl: not a readable SMPL pickle "
                                         r"\(.*starts with b'<!DOCTYPE html><'.*text"):
        load_body_model(path)
    path.write_bytes(b"")  # (a download cut off before its first byte)
    with pytest.raises(ModelError, match=r"\.pkl: not a readable SMPL pickle \(.*the file is empty"):
        load_body_model(path)


@pytest.mark.parametrize("key,bad,want", [
    ("weights", lambda a: a[:, :23], r"weights \(6890, 23\), must be \(6890, 24\)"),
    ("weights", lambda a: a.T, r"weights \(24, 6890\), must be \(6890, 24\)"),
    ("posedirs", lambda a: a[:, :, :200], r"posedirs \(6890, 3, 200\), must be \(6890, 3, 207\)"),
])  # fmt: skip
def test_a_wrong_shape_names_the_shape_it_must_have(tmp_path, smpl_arrays, key, bad, want):
    """'bad array shapes: weights (6890, 23)' named the array and its shape but not the shape
    a body model needs, so a user could not tell which axis was wrong."""
    path = tmp_path / f"bad_{key}.npz"
    np.savez(path, **{**smpl_arrays, key: bad(smpl_arrays[key])})
    with pytest.raises(ModelError, match=rf"bad_{key}\.npz: .*{want}"):
        load_body_model(path)


def test_vertices_without_skin_weight_are_named(tmp_path, smpl_arrays):
    """'a vertex has no skin weight' said neither which vertex nor how many."""
    w = smpl_arrays["weights"].copy()
    w[[5, 332]] = 0.0
    path = tmp_path / "w0.npz"
    np.savez(path, **{**smpl_arrays, "weights": w})
    with pytest.raises(ModelError, match=r"w0\.npz: .*2 vertices have no skin weight \(their weights rows "
                                         r"sum to 0 or less: vertex 5, 332\)"):
        load_body_model(path)


def test_negative_skin_weights_are_named(tmp_path, smpl_arrays):
    """A vertex with weights (-0.5, 1.5) was loaded (its row summed above 0) and skinned by
    extrapolation: posed, it leaves the body. SMPL's weights are convex; rounding noise
    (-1e-9) is not refused."""
    w = smpl_arrays["weights"].copy()
    w[7] = 0.0
    w[7, [1, 2]] = [-0.5, 1.5]
    path = tmp_path / "wneg.npz"
    np.savez(path, **{**smpl_arrays, "weights": w})
    with pytest.raises(ModelError, match=r"wneg\.npz: .*1 vertices have negative skin weights \(down to "
                                         r"-0\.5: vertex 7\)"):
        load_body_model(path)
    w[7, [1, 2]] = [-1e-9, 1.0 + 1e-9]
    np.savez(path, **{**smpl_arrays, "weights": w})
    assert load_body_model(path).weights.min() >= -1e-9


@pytest.mark.parametrize("row_sum", [0.0, 0.5])
def test_a_joint_regressor_row_that_is_no_average_is_named(tmp_path, smpl_arrays, row_sum):
    """A J_regressor row of zeros (or one summing to 0.5) put that joint at (or towards) the
    origin whatever the body: the fit then bent the limb to reach it. Joints are weighted
    averages of vertices, so each row must sum to 1."""
    J = smpl_arrays["J_regressor"].copy()
    J[18] *= row_sum
    path = tmp_path / "jreg.npz"
    np.savez(path, **{**smpl_arrays, "J_regressor": J})
    with pytest.raises(ModelError, match=rf"jreg\.npz: .*J_regressor rows must sum to 1 \(joints are "
                                         rf"averages of vertices\): joint 18 'l_elbow' sums to {row_sum:g}"):
        load_body_model(path)


def test_a_keypoint_regressor_row_that_is_no_average_is_named(tmp_path, toy_npz_arrays):
    K = toy_npz_arrays["kp_regressor"].copy()
    K[HALPE_INDEX["l_big_toe"]] = 0.0
    path = tmp_path / "kreg.npz"
    np.savez(path, **{**toy_npz_arrays, "kp_regressor": K})
    with pytest.raises(ModelError, match=r"kreg\.npz: .*kp_regressor rows must sum to 1 .*keypoint "
                                         rf"{HALPE_INDEX['l_big_toe']} 'l_big_toe' sums to 0"):
        load_body_model(path)


@pytest.mark.parametrize(
    "drop, missing",
    [
        (("kintree_table",), "['kintree_table']"),
        (("f",), "['f']"),
        (("v_template", "weights"), "['v_template', 'weights']"),
    ],
)
def test_an_smpl_npz_without_a_key_it_needs_names_the_keys(tmp_path, smpl_arrays, drop, missing):
    """An SMPL npz (it has kintree_table or f) lacking arrays it needs: a ModelError naming the
    file and every key missing, not a KeyError from wherever the first one was read."""
    path = tmp_path / "SMPL_PART.npz"
    np.savez(path, **{k: v for k, v in smpl_arrays.items() if k not in drop})
    with pytest.raises(ModelError) as e:
        load_body_model(path)
    assert "SMPL_PART.npz" in str(e.value) and f"missing keys {missing}" in str(e.value), e.value


@pytest.mark.parametrize(
    "key, bad, want",
    [
        ("v_template", lambda a: a[:, :2], r"v_template must be \(V, 3\), got \(6890, 2\)"),
        ("shapedirs", lambda a: a.reshape(-1), r"shapedirs must be \(V, 3, B\), got \(206700,\)"),
    ],
)
def test_an_smpl_npz_array_of_the_wrong_rank_is_named(tmp_path, smpl_arrays, key, bad, want):
    path = tmp_path / "SMPL_RANK.npz"
    np.savez(path, **{**_without_posedirs(smpl_arrays), key: bad(smpl_arrays[key])})
    with pytest.raises(ModelError, match=r"SMPL_RANK\.npz: .*" + want):
        load_body_model(path)


def test_a_pkl_of_something_other_than_a_dict_is_named(tmp_path):
    path = tmp_path / "list.pkl"
    with open(path, "wb") as f:
        pickle.dump([np.zeros(3)], f, protocol=2)
    with pytest.raises(ModelError, match=r"list\.pkl: expected a dict of SMPL arrays, got list"):
        load_body_model(path)


def test_a_pkl_with_a_coo_j_regressor_loads_as_the_dense_one(tmp_path, smpl_arrays):
    """A pkl's J_regressor as scipy.sparse COO (not only csc/csr) is read as its dense array."""
    d = _without_posedirs(smpl_arrays)
    ref = tmp_path / "csc.pkl"
    _write_pkl(ref, d)
    pkg, mod = _fake_chumpy()
    with _modules({"chumpy": pkg, "chumpy.ch": mod}):
        arrays = dict(d)
        for k in ("v_template", "shapedirs", "weights"):
            arrays[k] = mod.Ch(arrays[k])
        arrays["J_regressor"] = sp.coo_matrix(d["J_regressor"])
        path = tmp_path / "coo.pkl"
        with open(path, "wb") as f:
            pickle.dump(arrays, f, protocol=2)
    a, b = load_body_model(path), load_body_model(ref)
    np.testing.assert_array_equal(a.J_regressor, b.J_regressor)
    np.testing.assert_array_equal(a.J_regressor, d["J_regressor"])
