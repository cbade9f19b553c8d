#!/usr/bin/env python3
"""Export MediaPipe's BlazePose GHUM (full) landmark model and its person
detector from the ``mediapipe==0.10.14`` wheel (Apache-2.0) to ONNX.

Reproducible: pinned wheel, pinned converter versions, a throwaway venv
(``tools/.venv-export``, gitignored) and SHA-256s of every input and output
written to ``models/BLAZEPOSE.md`` (and ``tools/.venv-export/blazepose_export.json``).

    python3.11 tools/export_blazepose.py            # makes the venv, converts
    python3.11 tools/export_blazepose.py --no-venv  # run inside an env that has TF + tf2onnx

Detector: a plain ``tf2onnx --tflite`` run of ``pose_detection.tflite`` fails
with a reshape error: its weights are *sparse* fp16 tensors (``DENSIFY`` →
``DEQUANTIZE`` ops) and tf2onnx reads the sparse buffer as dense.  Fix used
here (:func:`densify_fp16`): the TFLite interpreter (XNNPACK off, all tensors
kept) computes the dense values, which become plain constants in a rewritten
flatbuffer; that converts cleanly.  Every ONNX file is checked against the
original TFLite model on a random input, names are made deterministic, and
the fp16-exact weights are stored as fp16 (``Cast`` folded by ONNX Runtime at
load), so two runs give byte-identical files of ~6 MB.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / "tools" / ".venv-export"
WHEEL = ("mediapipe", "0.10.14")
MEMBERS = {
    "landmark": "mediapipe/modules/pose_landmark/pose_landmark_full.tflite",
    "detector": "mediapipe/modules/pose_detection/pose_detection.tflite",
}
OUT_NAMES = {"landmark": "blazepose_full.onnx", "detector": "blazepose_detector.onnx"}
PINS = [
    "tensorflow-cpu==2.21.0",
    "tf2onnx==1.17.0",
    "onnx==1.23.2",
    "onnxruntime==1.32.0",
    "flatbuffers==26.12.11",
]
OPSET = 17


def sha256(p: Path) -> str:
    with open(p, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def find_wheel() -> Path:
    for d in (Path("/tmp/wheels"),):
        for p in sorted(d.glob("mediapipe-0.10.14-*.whl")):
            return p
    sys.path.insert(0, str(ROOT.parent))
    from mocapd.daemon.datasets import fetch_wheel  # noqa: E402

    return fetch_wheel(*WHEEL)


def ensure_venv() -> Path:
    py = VENV / "bin" / "python"
    stamp = VENV / ".pins"
    if py.exists() and stamp.exists() and stamp.read_text() == "\n".join(PINS):
        return py
    subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--upgrade", "pip"], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "-q", *PINS], check=True)
    stamp.write_text("\n".join(PINS))
    return py


# ---------------------------------------------------------------- densify (runs inside the venv)
def densify_fp16(src: Path, dst: Path) -> int:
    """Rewrite a TFLite flatbuffer so every weight is a plain dense fp32 constant.

    The detector stores its weights as *sparse* fp16 tensors that go through
    ``DENSIFY`` then ``DEQUANTIZE`` ops at run time; tf2onnx reads the sparse
    buffer as if it were dense and fails to reshape it.  The TFLite interpreter
    (XNNPACK off, all tensors preserved) computes the dense fp32 values; they
    become the constant buffers of the ``DEQUANTIZE`` outputs, the sparse
    inputs get their dense fp16 values, and both ops are dropped.
    """
    import flatbuffers
    import numpy as np
    import tensorflow as tf
    from tensorflow.lite.python import schema_py_generated as schema  # type: ignore

    interp = tf.lite.Interpreter(
        model_path=str(src),
        experimental_op_resolver_type=tf.lite.experimental.OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES,
        experimental_preserve_all_tensors=True,
    )
    interp.allocate_tensors()
    inp = interp.get_input_details()[0]
    interp.set_tensor(inp["index"], np.zeros(inp["shape"], inp["dtype"]))
    interp.invoke()

    model = schema.ModelT.InitFromObj(schema.Model.GetRootAsModel(src.read_bytes(), 0))
    code = {
        i: max(oc.builtinCode, oc.deprecatedBuiltinCode) for i, oc in enumerate(model.operatorCodes)
    }
    DENSIFY, DEQUANTIZE = schema.BuiltinOperator.DENSIFY, schema.BuiltinOperator.DEQUANTIZE
    sg = model.subgraphs[0]

    def set_const(ti: int, arr: np.ndarray) -> None:
        nb = schema.BufferT()
        nb.data = np.frombuffer(np.ascontiguousarray(arr).tobytes(), dtype=np.uint8)
        model.buffers.append(nb)
        t = sg.tensors[ti]
        t.buffer = len(model.buffers) - 1
        t.sparsity = None

    keep, n = [], 0
    for op in sg.operators:
        c = code[op.opcodeIndex]
        if c == DENSIFY:
            set_const(op.inputs[0], interp.get_tensor(op.outputs[0]))
            set_const(op.outputs[0], interp.get_tensor(op.outputs[0]))
            continue
        if c == DEQUANTIZE and sg.tensors[op.inputs[0]].type == schema.TensorType.FLOAT16:
            set_const(op.outputs[0], interp.get_tensor(op.outputs[0]).astype(np.float32))
            n += 1
            continue
        keep.append(op)
    sg.operators = keep
    b = flatbuffers.Builder(1 << 20)
    b.Finish(model.Pack(b), file_identifier=b"TFL3")
    dst.write_bytes(bytes(b.Output()))
    return n


def convert(tflite: Path, onnx_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "tf2onnx.convert",
            "--tflite",
            str(tflite),
            "--output",
            str(onnx_path),
            "--opset",
            str(OPSET),
        ],
        check=True,
    )


def canonicalise(onnx_path: Path) -> None:
    """Deterministic names: tf2onnx numbers its generated tensors and nodes in an order
    that varies from run to run (the graph itself does not). Every internal tensor is
    renamed ``t<i>`` in order of first use, nodes ``<op>_<i>``, initializers sorted."""
    import onnx

    m = onnx.load(str(onnx_path))
    g = m.graph
    keep = {i.name for i in g.input} | {o.name for o in g.output}
    names: dict[str, str] = {}

    def nm(x: str) -> str:
        if not x or x in keep:
            return x
        if x not in names:
            names[x] = f"t{len(names)}"
        return names[x]

    for i, node in enumerate(g.node):
        node.name = f"{node.op_type}_{i}"
        for j, x in enumerate(node.input):
            node.input[j] = nm(x)
        for j, x in enumerate(node.output):
            node.output[j] = nm(x)
    inits = sorted(
        g.initializer,
        key=lambda t: int(names.get(t.name, "t999999")[1:]) if t.name in names else 10**9,
    )
    for t in inits:
        t.name = nm(t.name)
    del g.initializer[:]
    g.initializer.extend(inits)
    del g.value_info[:]
    onnx.save(m, str(onnx_path))


def store_fp16(onnx_path: Path) -> dict:
    """Halve the file: fp32 initializers whose values are exactly fp16 (the TFLite
    weights were fp16) are stored as fp16 and cast back by a ``Cast`` node, which
    ONNX Runtime folds at load time — inference stays fp32 and bit-identical."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.load(str(onnx_path))
    g = m.graph
    g.doc_string = f"converted from {onnx_path.stem} (see models/BLAZEPOSE.md)"
    new_inits, casts, done, kept = [], [], 0, 0
    for init in g.initializer:
        a = numpy_helper.to_array(init)
        if (
            a.dtype == np.float32
            and a.size >= 64
            and np.array_equal(a.astype(np.float16).astype(np.float32), a)
        ):
            h = numpy_helper.from_array(a.astype(np.float16), init.name + "__fp16")
            new_inits.append(h)
            casts.append(
                helper.make_node(
                    "Cast",
                    [h.name],
                    [init.name],
                    to=onnx.TensorProto.FLOAT,
                    name=init.name + "__cast",
                )
            )
            done += 1
        else:
            new_inits.append(init)
            kept += a.dtype == np.float32 and a.size >= 64
    del g.initializer[:]
    g.initializer.extend(new_inits)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    onnx.checker.check_model(m)
    onnx.save(m, str(onnx_path))
    return {"fp16_stored": done, "fp32_kept": int(kept)}


def check(tflite: Path, onnx_path: Path) -> dict:
    """Max abs difference between TFLite and ONNX Runtime outputs on one random input."""
    import numpy as np
    import onnxruntime as ort
    import tensorflow as tf

    interp = tf.lite.Interpreter(model_path=str(tflite))
    interp.allocate_tensors()
    inp = interp.get_input_details()[0]
    x = np.random.default_rng(0).random(inp["shape"], dtype=np.float32)
    interp.set_tensor(inp["index"], x)
    interp.invoke()
    ref = {d["name"]: interp.get_tensor(d["index"]) for d in interp.get_output_details()}
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    iname = sess.get_inputs()[0].name
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {iname: x}), strict=False))
    diffs = {}
    for name, r in ref.items():
        cand = [g for g in got.values() if g.shape == r.shape]
        if not cand:
            diffs[name] = None
            continue
        diffs[name] = float(min(np.abs(g - r).max() for g in cand))
    io = {
        "inputs": [(i.name, i.shape) for i in sess.get_inputs()],
        "outputs": [(o.name, o.shape) for o in sess.get_outputs()],
    }
    return {"max_abs_diff": diffs, "io": io}


def notice(rec: dict, licence: str) -> str:
    rows = []
    for _key, e in rec["models"].items():
        if "onnx" in e:
            rows.append(
                f"| `{e['onnx']}` | `{e['member']}` | `{e['tflite_sha256']}` | `{e['onnx_sha256']}` | {e['onnx_bytes']} |"
            )
        else:
            rows.append(
                f"| (failed: {e.get('error', '?')}) | `{e['member']}` | `{e['tflite_sha256']}` | | |"
            )
    conv = ", ".join(f"{k} {v}" for k, v in rec["converter"].items())
    diffs = "\n".join(
        f"- {k}: max |ONNX − TFLite| per output on a random input: "
        + ", ".join(
            f"{n} {v:.2g}"
            for n, v in e.get("check_vs_tflite", {}).get("max_abs_diff", {}).items()
            if v is not None
        )
        for k, e in rec["models"].items()
    )
    return f"""# BlazePose GHUM (full) and the BlazePose person detector, as ONNX

Written by `tools/export_blazepose.py` (do not edit by hand; run the tool again).

## Provenance

- Source: the `mediapipe==0.10.14` wheel from PyPI, `{rec["wheel"]}`
  (SHA-256 `{rec["wheel_sha256"]}`).
- Converted with {conv}; ONNX opset {rec["opset"]}; `PYTHONHASHSEED=0` for byte-identical output.
- The detector's weights are sparse fp16 tensors (`DENSIFY` → `DEQUANTIZE`), which a plain
  `tf2onnx --tflite` run cannot read; the tool densifies them first through the TFLite
  interpreter (XNNPACK off) and rewrites the flatbuffer with plain fp32 constants.
- The fp32 initializers, all exactly representable in fp16 (the TFLite weights are fp16),
  are stored as fp16 with a `Cast` that ONNX Runtime folds at load: half the size, same numbers.

| ONNX | wheel member | TFLite SHA-256 | ONNX SHA-256 | bytes |
| --- | --- | --- | --- | --- |
{chr(10).join(rows)}

Checks against the TFLite interpreter:
{diffs}

Model cards: BlazePose GHUM 3D (Google, MediaPipe). The models are used as published,
converted to another format only.

## Licence

The MediaPipe models are distributed by Google LLC under the Apache License 2.0, reproduced
below from the wheel's `mediapipe-0.10.14.dist-info/LICENSE`. Modification notice (Apache-2.0 §4b):
the files here were converted from TFLite to ONNX by mocapd's `tools/export_blazepose.py`.

```
{licence.rstrip()}
```
"""


def inner(args) -> int:
    import importlib.metadata as md

    whl = find_wheel()
    work = ROOT / "tools" / ".venv-export" / "work"
    work.mkdir(parents=True, exist_ok=True)
    out_dir = ROOT / "models"
    record = {
        "wheel": whl.name,
        "wheel_sha256": sha256(whl),
        "converter": {
            k: md.version(k)
            for k in ("tensorflow-cpu", "tf2onnx", "onnx", "onnxruntime", "flatbuffers")
        },
        "opset": OPSET,
        "models": {},
    }
    with zipfile.ZipFile(whl) as z:
        for key, member in MEMBERS.items():
            src = work / Path(member).name
            src.write_bytes(z.read(member))
            entry = {"member": member, "tflite_sha256": sha256(src)}
            onnx_path = out_dir / OUT_NAMES[key]
            conv_src = src
            if key == "detector":
                dense = work / "pose_detection_dense.tflite"
                entry["densified_fp16_constants"] = densify_fp16(src, dense)
                conv_src = dense
            try:
                convert(conv_src, onnx_path)
            except subprocess.CalledProcessError as e:
                entry["error"] = f"tf2onnx failed: {e}"
                record["models"][key] = entry
                print(f"[export] {key}: conversion FAILED", file=sys.stderr)
                continue
            entry["check_before_fp16_storage"] = check(src, onnx_path)["max_abs_diff"]
            canonicalise(onnx_path)
            entry["storage"] = store_fp16(onnx_path)
            entry["onnx"] = f"models/{onnx_path.name}"
            entry["onnx_sha256"] = sha256(onnx_path)
            entry["onnx_bytes"] = onnx_path.stat().st_size
            entry["check_vs_tflite"] = check(src, onnx_path)
            record["models"][key] = entry
            print(
                f"[export] {key}: {onnx_path} {entry['onnx_bytes']} B  {entry['check_vs_tflite']['max_abs_diff']}"
            )
    (VENV / "blazepose_export.json").write_text(json.dumps(record, indent=1, default=str) + "\n")
    with zipfile.ZipFile(whl) as z:
        licence = z.read("mediapipe-0.10.14.dist-info/LICENSE").decode()
    (out_dir / "BLAZEPOSE.md").write_text(notice(record, licence))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--no-venv", action="store_true", help="run in the current interpreter (has TF + tf2onnx)"
    )
    args = ap.parse_args()
    if args.no_venv or os.environ.get("_MOCAPD_EXPORT_INNER"):
        return inner(args)
    py = ensure_venv()
    # PYTHONHASHSEED: tf2onnx's optimisers iterate sets; a fixed seed gives byte-identical files
    env = dict(
        os.environ,
        _MOCAPD_EXPORT_INNER="1",
        CUDA_VISIBLE_DEVICES="",
        PYTHONHASHSEED="0",
        TF_ENABLE_ONEDNN_OPTS="0",
    )
    return subprocess.run([str(py), str(Path(__file__).resolve())], env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
