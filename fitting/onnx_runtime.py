"""ONNX Runtime session wrapper and the model spec (a small TOML beside each ``.onnx``).

A spec says everything the runtime needs to feed a model and read it back, so
a model that follows one plugs in without code::

    [model]
    name = "my_model"            # free text
    file = "my_model.onnx"       # relative to the spec (default: spec name with .onnx)
    family = "generic"           # "blazepose" enables its auxiliary-landmark ROI rule
    keypoints = ["nose", ...]    # the model's keypoint names, in its order

    [input]
    name = "input"               # graph input name
    width = 256
    height = 256
    layout = "NCHW"              # or "NHWC"
    colour = "RGB"               # or "BGR"
    mean = [0.0, 0.0, 0.0]       # x = (pixel / 255 - mean) / std, per channel
    std = [1.0, 1.0, 1.0]

    [[outputs]]
    name = "heatmaps"            # graph output name
    kind = "heatmaps_2p5d"       # heatmaps_2p5d | regressed | presence | mask | world | heatmaps | ignore
    depth = "depthmaps"          # heatmaps_2p5d: the output holding the per-keypoint depth maps
    layout = "NCHW"              # of the heatmaps and depth maps
    beta = 1.0                   # softmax sharpness
    conf = "peak_sigmoid"        # peak_sigmoid | peak_prob | none
    depth_unit = "metres"        # of the depth maps: metres | bone (units of the reference-bone sum)
    depth_scale = 1.0            # multiplies the decoded depth

    [halpe]                      # Halpe-26 name = model name, or [a, b] for the midpoint (lower conf)
    nose = "nose"
    neck = ["l_shoulder", "r_shoulder"]

``regressed`` outputs hold ``(K * values_per_keypoint)`` numbers with
``fields`` naming them (x, y, z, visibility, presence; x, y in input pixels);
``activation`` says which fields are logits ("sigmoid").

Every key and value is checked when the spec loads (:func:`load_spec`): a value of the wrong
type or range, an unknown key (a typo) or an unknown section is a ModelError naming the file,
the section or output and the key, so ``mocapd check-config`` and start-up refuse it instead
of every frame failing later.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mocapd.daemon.errors import ModelError
from mocapd.fitting.types import HALPE_26, N_KP

log = logging.getLogger(__name__)

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
OUTPUT_KINDS = ("heatmaps_2p5d", "regressed", "presence", "mask", "world", "heatmaps", "ignore")


@dataclass(frozen=True)
class OutputSpec:
    name: str
    kind: str
    opts: dict = field(default_factory=dict)

    def get(self, key, default=None):
        return self.opts.get(key, default)


@dataclass(frozen=True)
class ModelSpec:
    """A parsed model spec. ``halpe_map[i]`` = tuple of model keypoint indices for Halpe keypoint i
    (empty = not given, 1 = direct, 2 = midpoint with the lower confidence)."""

    path: Path  # the .toml
    onnx_path: Path
    name: str
    family: str
    input_name: str
    width: int
    height: int
    layout: str
    colour: str
    mean: np.ndarray
    std: np.ndarray
    keypoints: tuple[str, ...]
    outputs: tuple[OutputSpec, ...]
    halpe_map: tuple[tuple[int, ...], ...]
    extra: dict = field(default_factory=dict)

    def output(self, kind: str) -> OutputSpec | None:
        for o in self.outputs:
            if o.kind == kind:
                return o
        return None

    def output_named(self, name: str) -> OutputSpec | None:
        for o in self.outputs:
            if o.name == name:
                return o
        return None

    @property
    def main_kind(self) -> str:
        if self.output("heatmaps_2p5d"):
            return "heatmaps_2p5d"
        if self.output("regressed"):
            return "regressed"
        raise ModelError(f"{self.path}: spec has no heatmaps_2p5d or regressed output")


def resolve_model_path(path_or_name: str | Path) -> Path:
    """A shipped model name ("blazepose_full"), an .onnx or a .toml path → the spec's path."""
    p = Path(path_or_name).expanduser()
    if not p.name:  # "", "." or "/": no file name to look for (with_suffix raised ValueError)
        raise ModelError(f"model {str(path_or_name)!r}: not a model name or file (a folder)")
    cands = []
    if p.suffix == ".toml":
        cands.append(p)
    elif p.suffix == ".onnx":
        cands.append(p.with_suffix(".toml"))
    else:
        cands += [p.with_suffix(".toml"), MODELS_DIR / f"{p.name}.toml"]
    for c in cands:
        try:
            if c.is_file():
                return c
        except OSError as e:  # is_file() raises for all but "not there" (a name too long, no permission)
            raise ModelError(f"model {str(path_or_name)!r}: cannot read {c}: {e.strerror or e}") from e
    try:
        shipped = sorted(f.stem for f in MODELS_DIR.glob("*.toml"))
    except OSError:
        shipped = []
    raise ModelError(
        f"model {str(path_or_name)!r}: no spec found (looked for {', '.join(map(str, cands))})"
        + (f"; the shipped models: {', '.join(shipped)}" if shipped else "")
    )


def missing_file(path: Path, spec_path: Path, what: str = "model file") -> ModelError:
    """The error for a network file ``path`` that spec ``spec_path`` names and that is not there;
    for a shipped spec, how to get the shipped files back (a person detector: how to go on
    without it)."""
    msg = f"{what} {path} (named by {spec_path}) does not exist"
    try:
        shipped = Path(spec_path).resolve().parent == MODELS_DIR.resolve()
    except OSError:
        shipped = False
    if shipped:
        msg += ("; this install of mocapd lacks its shipped model files: reinstall mocapd (pip install "
                "--force-reinstall mocapd), or in a source checkout make them with python3.11 "
                "tools/export_blazepose.py (models/BLAZEPOSE.md)")
    if what == "person detector":
        msg += '; or run without it: [model] detector = "hog" (mocapd keypoints --detector hog)'
    return ModelError(msg)


def _need(d: dict, key: str, where: str):
    if key not in d:
        raise ModelError(f"{where}: missing key {key!r}")
    return d[key]


# What a spec may say, by section and output kind: each key's check (a value that fails is
# refused when the spec loads, naming the file, the section and the key: before, a wrong type
# such as ``depth_scale = "x"`` passed the load and failed on every frame). Unknown keys are
# refused too (a typo would otherwise be ignored and its default used without a word).
def _check(what: str, ok) -> object:
    """A value check that says what it wants (for the message)."""
    ok.what = what
    return ok


_str = _check("a string", lambda v: isinstance(v, str))
_bool = _check("true or false", lambda v: isinstance(v, bool))
_num = _check("a finite number",
              lambda v: isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v)))
_pos = _check("a number > 0", lambda v: _num(v) and v > 0)
_unit = _check("a number in [0, 1]", lambda v: _num(v) and 0.0 <= v <= 1.0)
_str_list = _check("a list of distinct strings",
                   lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v) and len(set(v)) == len(v))
_dims = _check("a list of integers", lambda v: isinstance(v, list) and all(
    x is None or (isinstance(x, int) and not isinstance(x, bool)) for x in v))


_any = _check("anything", lambda v: True)  # (checked with its own message in load_spec)


def _int_ge(lo: int):
    return _check(f"an integer >= {lo}", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo)


def _one_of(*names):
    return _check("one of " + ", ".join(map(repr, names)), lambda v: v in names)


_DEPTH_OPTS = {"depth_scale": _num, "depth_in_crop_pixels": _bool,
               "depth_unit": _one_of("pixels", "metres", "bone")}
_OUTPUT_OPTS = {
    "heatmaps_2p5d": {"depth": _str, "beta": _pos, "conf": _one_of("peak_sigmoid", "peak_prob", "none"),
                      **_DEPTH_OPTS},
    "regressed": {"count": _any, "fields": _str_list, "activation": _str_list,
                  "origin": _one_of("centre", "corner"), **_DEPTH_OPTS},
    "presence": {"activation": _one_of("sigmoid", "none")},
    "mask": {"activation": _one_of("sigmoid", "none")},
    "world": {},
    "heatmaps": {"refine_kernel": _int_ge(0), "refine_min_conf": _unit},
}
_COMMON_OPTS = {"name": _str, "kind": _str, "shape": _dims, "layout": _one_of("NCHW", "NHWC")}
_SECTIONS = {
    "model": {"name": _str, "file": _str, "family": _str, "keypoints": _str_list},
    "input": {"name": _str, "width": _any, "height": _any, "layout": _any, "colour": _any, "mean": _any,
              "std": _any},
    "roi": {"center": _int_ge(0), "scale_point": _int_ge(0), "enlarge": _pos},
    "detector": {"file": _str, "input": _str, "size": _int_ge(1), "regressors": _str, "scores": _str,
                 "min_score": _unit, "enlarge": _pos},
}
_TOP_KEYS = ("model", "input", "keypoints", "outputs", "halpe", "roi", "detector")


def _check_options(d, checks: dict, where: str) -> None:
    """Every key of table ``d`` known to ``checks`` and its value passing the check."""
    if not isinstance(d, dict):
        raise ModelError(f"{where}: must be a table, got {d!r}")
    for k, v in d.items():
        if k not in checks:
            raise ModelError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(checks))})")
        if not checks[k](v):
            raise ModelError(f"{where}: {k} must be {checks[k].what}, got {v!r}")


def load_spec(path_or_name: str | Path) -> ModelSpec:
    """Parse and check a model spec TOML; errors name the file and the key."""
    path = resolve_model_path(path_or_name)
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ModelError(f"{path}: cannot read model spec: {e}") from e
    unknown = sorted(set(d) - set(_TOP_KEYS))
    if unknown:
        raise ModelError(f"{path}: unknown section or key {unknown[0]!r} (known: {', '.join(_TOP_KEYS)})")
    for sec, checks in _SECTIONS.items():
        if sec in d:
            _check_options(d[sec], checks, f"{path} [{sec}]")
    m = d.get("model", {})
    inp = _need(d, "input", str(path))
    w = f"{path} [input]"
    layout = str(inp.get("layout", "NCHW")).upper()
    colour = str(inp.get("colour", "RGB")).upper()
    if layout not in ("NCHW", "NHWC"):
        raise ModelError(f"{w}: layout must be NCHW or NHWC, got {layout!r}")
    if colour not in ("RGB", "BGR"):
        raise ModelError(f"{w}: colour must be RGB or BGR, got {colour!r}")
    try:
        mean = np.asarray(inp.get("mean", [0.0, 0.0, 0.0]), np.float32).reshape(-1)
        std = np.asarray(inp.get("std", [1.0, 1.0, 1.0]), np.float32).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ModelError(f"{w}: mean and std must be numbers (one, or one per channel): {e}") from e
    if (mean.size not in (1, 3) or std.size not in (1, 3) or np.any(std == 0)
            or not (np.isfinite(mean).all() and np.isfinite(std).all())):  # fmt: skip
        raise ModelError(f"{w}: mean/std must have 1 or 3 values, std non-zero")
    kps = d.get("keypoints") or _need(m, "keypoints", f"{path} [model]")
    if not (_str_list(kps) and kps):
        raise ModelError(f"{path}: keypoints must be a list of distinct names, got {kps!r}")
    kps = tuple(kps)
    kidx = {n: i for i, n in enumerate(kps)}
    outs = []
    outputs = _need(d, "outputs", str(path))
    if not (isinstance(outputs, list) and all(isinstance(o, dict) for o in outputs)):
        raise ModelError(f"{path}: outputs must be [[outputs]] tables")
    for i, o in enumerate(outputs):
        name = _need(o, "name", f"{path} outputs[{i}]")
        kind = _need(o, "kind", f"{path} outputs[{i}]")
        where = f"{path} outputs[{i}] ({name})"
        if kind not in OUTPUT_KINDS:
            raise ModelError(f"{where}: kind must be one of {OUTPUT_KINDS}, got {kind!r}")
        if kind == "heatmaps_2p5d":
            _need(o, "depth", where)
        if "count" in o and not (type(o["count"]) is int and o["count"] >= len(kps)):
            raise ModelError(f"{where}: count must be an integer >= the "
                             f"{len(kps)} keypoints, got {o['count']!r}")
        if kind != "ignore":
            _check_options(o, _COMMON_OPTS | _OUTPUT_OPTS[kind], where)
        if kind == "regressed":
            fields = o.get("fields", ["x", "y", "z", "visibility", "presence"])
            if not {"x", "y"} <= set(fields):
                raise ModelError(f"{where}: fields must include 'x' and 'y', got {fields!r}")
            extra_act = sorted(set(o.get("activation", [])) - set(fields))
            if extra_act:
                raise ModelError(f"{where}: activation names {extra_act}, which are not in fields {fields!r}")
        outs.append(
            OutputSpec(name, kind, {k: v for k, v in o.items() if k not in ("name", "kind")})
        )
    roi = d.get("roi", {})
    if ("center" in roi) != ("scale_point" in roi):
        raise ModelError(f"{path} [roi]: give center and scale_point together (landmark indices)")
    reg = next((o for o in outs if o.kind == "regressed"), None)
    n_points = int(reg.get("count", len(kps))) if reg is not None else len(kps)
    for k in ("center", "scale_point"):
        if k in roi and roi[k] >= n_points:
            raise ModelError(f"{path} [roi]: {k} = {roi[k]} is not a landmark index (the model "
                             f"gives {n_points})")  # fmt: skip
    hm = d.get("halpe", {})
    if not isinstance(hm, dict):
        raise ModelError(f"{path} [halpe]: must be a table, got {hm!r}")
    unknown = set(hm) - set(HALPE_26)
    if unknown:
        raise ModelError(f"{path} [halpe]: not Halpe-26 names: {sorted(unknown)}")
    halpe_map = []
    for hn in HALPE_26:
        v = hm.get(hn)
        if v is None:
            halpe_map.append(())
            continue
        if not (isinstance(v, str) or (isinstance(v, list) and all(isinstance(n, str) for n in v))):
            raise ModelError(f"{path} [halpe] {hn}: give a keypoint name, or two in a list, got {v!r}")
        names = [v] if isinstance(v, str) else list(v)
        for n in names:
            if n not in kidx:
                raise ModelError(f"{path} [halpe] {hn}: {n!r} is not one of the model's keypoints")
        if len(names) not in (1, 2):
            raise ModelError(f"{path} [halpe] {hn}: give one name or two (midpoint)")
        halpe_map.append(tuple(kidx[n] for n in names))
    if not any(halpe_map):  # (no [halpe], or an empty one: every frame a person with no keypoint)
        raise ModelError(f"{path} [halpe]: maps none of the model's keypoints to the Halpe-26 names the "
                         "fit reads (e.g. nose = \"nose\"): every frame would have no keypoint")
    for key in ("width", "height"):
        v = _need(inp, key, w)
        if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            raise ModelError(f"{w}: {key} must be a positive integer (pixels), got {v!r}")
    onnx_path = path.parent / m.get("file", path.with_suffix(".onnx").name)
    return ModelSpec(
        path=path,
        onnx_path=onnx_path,
        name=str(m.get("name", path.stem)),
        family=str(m.get("family", "generic")),
        input_name=str(_need(inp, "name", w)),
        width=int(_need(inp, "width", w)),
        height=int(_need(inp, "height", w)),
        layout=layout,
        colour=colour,
        mean=mean,
        std=std,
        keypoints=kps,
        outputs=tuple(outs),
        halpe_map=tuple(halpe_map),
        extra={
            k: v
            for k, v in d.items()
            if k not in ("model", "input", "keypoints", "outputs", "halpe")
        },
    )


def to_halpe(
    values: np.ndarray, conf: np.ndarray, spec: ModelSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Map per-model-keypoint ``values (K, D)`` and ``conf (K,)`` to Halpe-26 ``(26, D)``, ``(26,)``.

    A midpoint takes the lower of the two confidences; an unmapped keypoint has conf 0 and value 0.
    """
    values = np.asarray(values, np.float64)
    out = np.zeros((N_KP,) + values.shape[1:])
    c = np.zeros(N_KP)
    for i, src in enumerate(spec.halpe_map):
        if not src:
            continue
        out[i] = values[list(src)].mean(axis=0)
        c[i] = min(float(conf[j]) for j in src)
    return out, c


# ----------------------------------------------------------------- session
def available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def _dims_match(actual, expected) -> bool:
    if expected is None:
        return True
    if len(actual) != len(expected):
        return False
    for a, e in zip(actual, expected, strict=False):
        if e in (None, -1) or not isinstance(a, int):
            continue
        if a != e:
            return False
    return True


class OnnxModel:
    """An ONNX Runtime session checked against its spec.

    ``providers``: in order of preference; ones this ONNX Runtime build lacks are
    skipped with a log line ("CUDAExecutionProvider" falls back to CPU when no
    GPU runtime is present). ``intra_op_threads``/``inter_op_threads``: 0 = runtime
    default. ``warmup_runs`` inferences on a zero input run at construction.
    """

    def __init__(
        self,
        spec: ModelSpec | str | Path,
        providers: list[str] | None = None,
        intra_op_threads: int = 1,
        inter_op_threads: int = 1,
        warmup_runs: int = 0,
    ):
        import onnxruntime as ort

        self.spec = spec if isinstance(spec, ModelSpec) else load_spec(spec)
        if not self.spec.onnx_path.is_file():
            raise missing_file(self.spec.onnx_path, self.spec.path)
        have = set(ort.get_available_providers())
        want = list(providers or ["CPUExecutionProvider"])
        use = [p for p in want if p in have]
        for p in want:
            if p not in have:
                log.info("ONNX Runtime provider %s not available here; skipped", p)
        if "CPUExecutionProvider" not in use:
            use.append("CPUExecutionProvider")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(intra_op_threads)
        so.inter_op_num_threads = int(inter_op_threads)
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                str(self.spec.onnx_path), sess_options=so, providers=use
            )
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelError(f"cannot load {self.spec.onnx_path}: {e}") from e
        self.providers = self.session.get_providers()
        self._check_io()
        self.output_names = [o.name for o in self.spec.outputs if o.kind != "ignore"]
        for _ in range(int(warmup_runs)):
            self.run(np.zeros(self.input_shape, np.float32))

    @property
    def input_shape(self) -> tuple[int, int, int, int]:
        s = self.spec
        return (1, 3, s.height, s.width) if s.layout == "NCHW" else (1, s.height, s.width, 3)

    def _check_io(self) -> None:
        s = self.spec
        ins = {i.name: i for i in self.session.get_inputs()}
        if s.input_name not in ins:
            raise ModelError(
                f"{s.onnx_path}: spec {s.path.name} names input {s.input_name!r} but the model's inputs are {sorted(ins)}"
            )
        shape = ins[s.input_name].shape
        if not _dims_match(shape, self.input_shape):
            raise ModelError(
                f"{s.onnx_path}: input {s.input_name!r} has shape {shape}, spec {s.path.name} expects "
                f"{list(self.input_shape)} (layout {s.layout}, {s.width}x{s.height})"
            )
        outs = {o.name: o for o in self.session.get_outputs()}
        for o in s.outputs:
            names = [o.name] + ([o.get("depth")] if o.kind == "heatmaps_2p5d" else [])
            for n in names:
                if n not in outs:
                    raise ModelError(
                        f"{s.onnx_path}: spec {s.path.name} names output {n!r} ({o.kind}) but the model's outputs are "
                        f"{sorted(outs)}"
                    )
            exp = o.get("shape")
            if exp is not None and not _dims_match(outs[o.name].shape, exp):
                raise ModelError(
                    f"{s.onnx_path}: output {o.name!r} ({o.kind}) has shape {outs[o.name].shape}, spec expects {exp}"
                )
        self._all_outputs = [o.name for o in self.session.get_outputs()]

    def preprocess(self, crop_bgr: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 BGR crop of the spec's size → the input tensor."""
        s = self.spec
        if crop_bgr.shape[:2] != (s.height, s.width):
            raise ModelError(
                f"crop is {crop_bgr.shape[1]}x{crop_bgr.shape[0]}, model wants {s.width}x{s.height}"
            )
        img = crop_bgr[..., ::-1] if s.colour == "RGB" else crop_bgr
        x = (img.astype(np.float32) * (1.0 / 255.0) - s.mean) / s.std
        x = x[None]
        if s.layout == "NCHW":
            x = x.transpose(0, 3, 1, 2)
        return np.ascontiguousarray(x, dtype=np.float32)

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Run on one input tensor; returns every graph output by name."""
        try:
            res = self.session.run(None, {self.spec.input_name: x})
        except Exception as e:
            raise ModelError(f"{self.spec.onnx_path}: inference failed: {e}") from e
        return dict(zip(self._all_outputs, res, strict=False))
