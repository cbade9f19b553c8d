"""Perception runtime without real data: spec loading, session checks, the 2.5D
integral-regression decoder on a tiny ONNX model built here, BlazePose → Halpe
mapping, regions and lifting on exact synthetic geometry."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.daemon.config import ModelConfig  # noqa: E402
from mocapd.daemon.errors import ModelError  # noqa: E402
from mocapd.drivers.frame import Frame  # noqa: E402
from mocapd.fitting.decode import decode, integral_2p5d, refine_from_heatmaps  # noqa: E402
from mocapd.fitting.lifting import (  # noqa: E402
    ANTHROPOMETRIC_FRACTIONS,
    REF_BONES,
    iqbal_root_depth,
    lift,
    reference_bone_lengths,
)
from mocapd.fitting.onnx_runtime import OnnxModel, load_spec, to_halpe  # noqa: E402
from mocapd.fitting.perception import PersonKeypointDetector  # noqa: E402
from mocapd.fitting.roi import Roi, roi_from_body, roi_from_points  # noqa: E402
from mocapd.fitting.types import HALPE_INDEX, Keypoints2p5D  # noqa: E402

K_NAMES = ["pelvis", "lsho", "rsho", "lhip", "rhip"]
HM = 8  # heatmap side
IN = 16  # input side


def _tiny_model(
    tmp_path, hm: np.ndarray, dm: np.ndarray, name="tiny", spec_extra="", input_name="image", in_wh=(IN, IN)
):
    """An ONNX model whose outputs are known constants (plus 0 * mean(input), so they depend on it).
    Returns the spec path."""
    k = hm.shape[1]
    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [1, 3, in_wh[1], in_wh[0]])
    out_h = helper.make_tensor_value_info("heatmaps", TensorProto.FLOAT, [1, k, HM, HM])
    out_d = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, k, HM, HM])
    inits = [
        numpy_helper.from_array(hm.astype(np.float32), "C_h"),
        numpy_helper.from_array(dm.astype(np.float32), "C_d"),
        numpy_helper.from_array(np.zeros(1, np.float32), "zero"),
    ]
    nodes = [
        helper.make_node("ReduceMean", [input_name], ["m"], keepdims=1),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["C_h", "m0"], ["heatmaps"]),
        helper.make_node("Add", ["C_d", "m0"], ["depth"]),
    ]
    g = helper.make_graph(nodes, "tiny", [x], [out_h, out_d], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(tmp_path / f"{name}.onnx"))
    spec = tmp_path / f"{name}.toml"
    spec.write_text(
        f"""
[model]
name = "tiny"
keypoints = {K_NAMES!r}
[input]
name = "image"
width = {in_wh[0]}
height = {in_wh[1]}
layout = "NCHW"
colour = "RGB"
mean = [0.5, 0.5, 0.5]
std = [0.25, 0.25, 0.25]
[[outputs]]
name = "heatmaps"
kind = "heatmaps_2p5d"
depth = "depth"
layout = "NCHW"
conf = "peak_sigmoid"
{spec_extra}
[halpe]
hip = "pelvis"
l_shoulder = "lsho"
r_shoulder = "rsho"
l_hip = "lhip"
r_hip = "rhip"
neck = ["lsho", "rsho"]
""".replace("'", '"')
    )
    return spec


def _peaked(k, peaks, value=60.0):
    hm = np.zeros((1, k, HM, HM))
    for i, (r, c) in enumerate(peaks):
        hm[0, i, r, c] = value
    return hm


# --------------------------------------------------------------- 2.5D decoder
def test_integral_regression_exact_on_tiny_onnx_model(tmp_path):
    k = len(K_NAMES)
    peaks = [(1, 2), (3, 5), (6, 0), (7, 7), (4, 4)]
    hm = _peaked(k, peaks)
    # channel 4: two equal peaks -> soft-argmax lands exactly half-way, depth = their mean
    hm[0, 4, 4, 4] = 0
    hm[0, 4, 2, 1] = 60.0
    hm[0, 4, 6, 5] = 60.0
    dm = np.arange(k * HM * HM, dtype=np.float64).reshape(1, k, HM, HM) / 64.0  # exact in float32
    spec = _tiny_model(tmp_path, hm, dm)
    model = OnnxModel(spec, warmup_runs=1)
    out = model.run(model.preprocess(np.zeros((IN, IN, 3), np.uint8)))
    res = decode(out, model.spec)
    s = IN / HM
    for i, (r, c) in enumerate(peaks[:4]):
        assert res["uv"][i] == pytest.approx([(c + 0.5) * s - 0.5, (r + 0.5) * s - 0.5], abs=1e-9)
        assert res["z"][i] == pytest.approx(dm[0, i, r, c], abs=1e-9)
    assert res["uv"][4] == pytest.approx([(3 + 0.5) * s - 0.5, (4 + 0.5) * s - 0.5], abs=1e-9)
    assert res["z"][4] == pytest.approx(0.5 * (dm[0, 4, 2, 1] + dm[0, 4, 6, 5]), abs=1e-9)
    assert res["conf"] == pytest.approx(1 / (1 + np.exp(-60.0)))


def test_integral_regression_matches_definition_on_random_maps():
    rng = np.random.default_rng(1)
    H = rng.normal(size=(3, 5, 7)) * 2
    D = rng.normal(size=(3, 5, 7))
    uv, z, c = integral_2p5d(H, D, beta=1.5)
    for k in range(3):
        e = np.exp(1.5 * H[k])
        p = e / e.sum()
        u = sum(p[r, cc] * cc for r in range(5) for cc in range(7))
        v = sum(p[r, cc] * r for r in range(5) for cc in range(7))
        assert uv[k] == pytest.approx([u, v], rel=1e-12)
        assert z[k] == pytest.approx((p * D[k]).sum(), rel=1e-12)
        assert c[k] == pytest.approx(1 / (1 + np.exp(-H[k].max())))


def test_a_model_with_a_non_square_input_is_refused_when_it_loads(tmp_path):
    """The person's region is cropped square: a model whose input is not square loaded, and
    then failed on every frame ("crop is 32x32, model wants 32x16")."""
    k = len(K_NAMES)
    spec = _tiny_model(tmp_path, _peaked(k, [(4, 4)] * k), np.zeros((1, k, HM, HM)), in_wh=(32, 16))
    with pytest.raises(ModelError, match=r"tiny\.toml.*32x16.*square"):
        PersonKeypointDetector(ModelConfig(path=str(spec), detector="none", warmup_runs=0), with_mask=False)


def test_heatmap_model_plugs_into_the_detector_without_code(tmp_path):
    """A generic heatmaps_2p5d model: the whole-image region (no detector), keypoints mapped to the image."""
    k = len(K_NAMES)
    peaks = [(4, 4), (2, 3), (2, 5), (5, 3), (5, 5)]
    hm = _peaked(k, peaks)
    dm = np.ones((1, k, HM, HM)) * np.arange(k)[None, :, None, None]
    spec = _tiny_model(tmp_path, hm, dm)
    cfg = ModelConfig(path=str(spec), detector="none", warmup_runs=0)
    det = PersonKeypointDetector(cfg, with_mask=False)
    img = np.zeros((32, 32, 3), np.uint8)  # region = whole image, 32 px -> crop 16 px: factor 2
    kp = det.process(Frame("c0", img, 123, 7))
    assert kp is not None and kp.timestamp_ns == 123 and kp.seq == 7
    sc = IN / HM
    for name, (r, c) in zip(
        ["hip", "l_shoulder", "r_shoulder", "l_hip", "r_hip"], peaks, strict=False
    ):
        i = HALPE_INDEX[name]
        crop_uv = np.array([(c + 0.5) * sc - 0.5, (r + 0.5) * sc - 0.5])
        assert kp.uv_px[i] == pytest.approx((crop_uv + 0.5) * 2 - 0.5, abs=1e-6)
    # relative depth is pelvis-relative
    assert kp.rel_depth[HALPE_INDEX["l_hip"]] == pytest.approx(3.0)
    assert kp.rel_depth[HALPE_INDEX["hip"]] == pytest.approx(0.0)
    assert kp.conf[HALPE_INDEX["nose"]] == 0
    assert kp.conf[HALPE_INDEX["neck"]] > 0.99
    assert {"crop", "inference", "decode"} <= set(kp.timings_ms)


# --------------------------------------------------------------- spec & session errors
def test_mismatching_input_and_output_names_are_clear_model_errors(tmp_path):
    k = len(K_NAMES)
    spec = _tiny_model(tmp_path, _peaked(k, [(0, 0)] * k), np.zeros((1, k, HM, HM)))
    txt = spec.read_text()
    (tmp_path / "bad_in.toml").write_text(txt.replace('name = "image"', 'name = "pixels"'))
    (tmp_path / "bad_in.onnx").write_bytes((tmp_path / "tiny.onnx").read_bytes())
    with pytest.raises(ModelError, match=r"input 'pixels'.*\['image'\]"):
        OnnxModel(tmp_path / "bad_in.toml")
    (tmp_path / "bad_out.toml").write_text(txt.replace('depth = "depth"', 'depth = "depthmaps"'))
    (tmp_path / "bad_out.onnx").write_bytes((tmp_path / "tiny.onnx").read_bytes())
    with pytest.raises(ModelError, match=r"output 'depthmaps'"):
        OnnxModel(tmp_path / "bad_out.toml")
    (tmp_path / "bad_size.toml").write_text(txt.replace(f"width = {IN}", "width = 32"))
    (tmp_path / "bad_size.onnx").write_bytes((tmp_path / "tiny.onnx").read_bytes())
    with pytest.raises(ModelError, match=r"input 'image' has shape"):
        OnnxModel(tmp_path / "bad_size.toml")
    (tmp_path / "bad_map.toml").write_text(txt.replace('hip = "pelvis"', 'hip = "root"'))
    with pytest.raises(ModelError, match=r"\[halpe\] hip: 'root'"):
        load_spec(tmp_path / "bad_map.toml")
    with pytest.raises(ModelError, match="no spec found"):
        load_spec(tmp_path / "nothing_here")


def test_a_spec_that_maps_no_keypoint_to_halpe_is_refused(tmp_path):
    """A spec without [halpe] (cut short, or left out) loaded: `mocapd keypoints` then ran the
    model on every frame, found the person in none and exited 0 with an npz of nothing."""
    k = len(K_NAMES)
    spec = _tiny_model(tmp_path, _peaked(k, [(0, 0)] * k), np.zeros((1, k, HM, HM)))
    txt = spec.read_text()
    (tmp_path / "nomap.toml").write_text(txt[: txt.index("[halpe]")])
    (tmp_path / "nomap.onnx").write_bytes((tmp_path / "tiny.onnx").read_bytes())
    with pytest.raises(ModelError, match=r"nomap\.toml \[halpe\]: maps none of the model's keypoints"):
        load_spec(tmp_path / "nomap.toml")
    (tmp_path / "empty_map.toml").write_text(txt[: txt.index("[halpe]")] + "[halpe]\n")
    with pytest.raises(ModelError, match=r"empty_map\.toml \[halpe\]: maps none"):
        load_spec(tmp_path / "empty_map.toml")
    load_spec(spec)  # (six of the 26 mapped: loads)


def test_providers_fall_back_to_cpu_and_threads_apply(tmp_path):
    k = len(K_NAMES)
    spec = _tiny_model(tmp_path, _peaked(k, [(0, 0)] * k), np.zeros((1, k, HM, HM)))
    m = OnnxModel(
        spec, providers=["CUDAExecutionProvider", "CPUExecutionProvider"], intra_op_threads=2
    )
    assert m.providers[-1] == "CPUExecutionProvider"
    assert m.input_shape == (1, 3, IN, IN)
    x = m.preprocess(np.full((IN, IN, 3), 255, np.uint8))
    assert x.shape == (1, 3, IN, IN) and x.max() == pytest.approx((1 - 0.5) / 0.25)


def test_refine_from_heatmaps_moves_to_local_mean():
    hm = np.full((1, 8, 8), -20.0)
    hm[0, 3, 4] = 20.0
    hm[0, 3, 5] = 20.0
    uv = refine_from_heatmaps(np.array([[17.0, 13.0]]), hm, (32, 32), kernel=3)
    assert uv[0] == pytest.approx([(4.5 + 0.5) * 4 - 0.5, (3 + 0.5) * 4 - 0.5], abs=1e-6)


# --------------------------------------------------------------- BlazePose spec and mapping
def test_blazepose_spec_maps_33_landmarks_to_halpe_26():
    spec = load_spec("blazepose_full")
    assert len(spec.keypoints) == 33 and spec.family == "blazepose"
    vals = np.arange(33, dtype=float)[:, None] * np.array([1.0, 10.0])
    conf = np.linspace(0.2, 1.0, 33)
    h, c = to_halpe(vals, conf, spec)
    kp = {n: i for i, n in enumerate(spec.keypoints)}
    neck, pelvis = HALPE_INDEX["neck"], HALPE_INDEX["hip"]
    assert h[neck] == pytest.approx((vals[kp["left_shoulder"]] + vals[kp["right_shoulder"]]) / 2)
    assert c[neck] == pytest.approx(min(conf[kp["left_shoulder"]], conf[kp["right_shoulder"]]))
    assert h[pelvis] == pytest.approx((vals[kp["left_hip"]] + vals[kp["right_hip"]]) / 2)
    assert c[pelvis] == pytest.approx(min(conf[kp["left_hip"]], conf[kp["right_hip"]]))
    assert h[HALPE_INDEX["l_big_toe"]] == pytest.approx(vals[kp["left_foot_index"]])
    assert h[HALPE_INDEX["r_heel"]] == pytest.approx(vals[kp["right_heel"]])
    for absent in ("head", "l_small_toe", "r_small_toe"):
        assert c[HALPE_INDEX[absent]] == 0
    assert (c > 0).sum() == 23


def test_shipped_blazepose_models_load_and_check_against_spec():
    m = OnnxModel(load_spec("blazepose_full"), warmup_runs=1)
    out = m.run(np.zeros(m.input_shape, np.float32))
    assert out["Identity"].shape == (1, 195) and out["Identity_3"].shape == (1, 64, 64, 39)
    from mocapd.fitting.detector import BlazePoseDetector, ssd_anchors

    assert ssd_anchors().shape == (2254, 2)
    d = BlazePoseDetector(
        m.spec.path.parent / m.spec.extra["detector"]["file"], m.spec.extra["detector"]
    )
    assert d.detect(np.zeros((64, 48, 3), np.uint8)) == []


# --------------------------------------------------------------- regions
def test_roi_crop_maps_back_exactly():
    img = np.zeros((200, 300, 3), np.uint8)
    img[120, 80] = 255
    r = Roi(100.5, 110.5, 64.0, 0.0)  # crop pixel centres land on image pixel centres
    crop = r.crop(img, 64)
    q = np.argwhere(crop[..., 0] == 255)[0][::-1].astype(float)
    assert r.points_to_image(q[None], 64)[0] == pytest.approx([80, 120], abs=1e-9)
    r2 = Roi(150.0, 90.0, 120.0, 0.7)
    p = np.array([[3.0, 4.0], [60.0, 10.0]])
    back = r2.points_to_image(p, 256) @ r2.image_to_crop(256)[:, :2].T + r2.image_to_crop(256)[:, 2]
    assert back == pytest.approx(p, abs=1e-9)


def test_rotation_follows_the_body_up_axis():
    # body lying to the right: hips left, shoulders right -> crop up = image +x
    r = roi_from_points([100, 100], [160, 100], 1.0)
    ex, ey = r.axes()
    assert -ey == pytest.approx([1, 0], abs=1e-12)
    assert r.size == pytest.approx(120)


def test_body_region_does_not_collapse_when_few_keypoints_are_confident():
    uv = np.zeros((26, 2))
    conf = np.zeros(26)
    # only hips and shoulders confident (torso 100 px); limbs unsure
    uv[[5, 6, 11, 12]] = [[90, 100], [110, 100], [92, 200], [108, 200]]
    conf[[5, 6, 11, 12]] = 0.9
    r = roi_from_body(uv, conf)
    bbox_side = 100.0  # the bounding box of the confident points
    assert r.size > 4 * bbox_side  # covers the whole body (about two torso lengths each way)
    assert r.rotation == pytest.approx(0.0, abs=1e-9)


def test_picking_keeps_the_followed_person():
    from mocapd.fitting.detector import Detection

    det = PersonKeypointDetector.__new__(PersonKeypointDetector)
    det.max_jump, det.reacquire_frames, det.missed = 1.0, 30, 1
    det.last_center = np.array([300.0, 900.0])
    det.last_size = 900.0
    near = Detection(0.6, np.zeros(4), Roi(320, 880, 900, 0))
    bystander = Detection(0.95, np.zeros(4), Roi(40, 600, 300, 0))
    far = Detection(0.95, np.zeros(4), Roi(1050, 1900, 900, 0))
    assert det._pick([bystander, near], (1080, 1920)) is near
    # just lost: a person far from the followed one is not taken ...
    assert det._pick([far], (1080, 1920)) is None
    # ... unless the followed person has been gone for a while
    det.missed = 30
    assert det._pick([far], (1080, 1920)) is far
    det.last_center = None
    assert det._pick([bystander, near], (1080, 1920)) is near  # larger person at start


# --------------------------------------------------------------- lifting
def _body_and_camera(stature=1.70, seed=0):
    """A synthetic skeleton whose reference bones have exactly the stature's lengths."""
    rng = np.random.default_rng(seed)
    L = reference_bone_lengths(stature)
    X = np.zeros((26, 3))
    X[11], X[12] = [0.09, 0, 0], [-0.09, 0, 0]
    X[19] = (X[11] + X[12]) / 2
    chains = {5: 11, 6: 12, 13: 11, 14: 12}
    dirs = {5: [0.2, -1, 0.1], 6: [-0.2, -1, -0.1], 13: [0.05, 1, 0.3], 14: [-0.05, 1, -0.2]}
    Lb = {tuple(b): length for b, length in zip(REF_BONES, L, strict=True)}
    for child, par in chains.items():
        d = np.array(dirs[child], float)
        X[child] = X[par] + Lb[tuple(sorted((par, child)))] * d / np.linalg.norm(d)
    for a, b in REF_BONES:
        if not np.any(X[b]):
            d = rng.normal(size=3)
            X[b] = X[a] + Lb[(a, b)] * d / np.linalg.norm(d)
    conf = np.zeros(26)
    conf[[5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 18, 19]] = 0.9
    X[18] = (X[5] + X[6]) / 2
    T = np.array([0.3, -0.1, 4.0])
    cam = CameraModel.from_fov("c", (1080, 1920), 60.0)
    Xc = X - X[19] + T
    uv = cam.project_cam(Xc)
    return cam, Xc, uv, conf


def test_reference_bones_scale_with_stature():
    a = reference_bone_lengths(1.70)
    assert reference_bone_lengths(1.87) == pytest.approx(a * 1.1)
    assert reference_bone_lengths(1.70, body=None) == pytest.approx(ANTHROPOMETRIC_FRACTIONS * 1.70)
    assert np.all((a > 0.15) & (a < 0.6))


def test_lift_world_landmarks_recovers_exact_camera_space():
    cam, Xc, uv, conf = _body_and_camera()
    world_wrong_scale = (Xc - Xc[19]) * 0.8  # the model's metric is off: bones fix it
    kp = Keypoints2p5D("c", 5, uv, np.zeros(26), conf, world_m=world_wrong_scale)
    k3 = lift(kp, cam, scale_m=1.70)
    ok = conf > 0
    assert k3.frame == "camera:c" and k3.timestamp_ns == 5
    assert k3.xyz_m[ok] == pytest.approx(Xc[ok], abs=1e-9)
    assert "lift" in k3.timings_ms
    # a depth sensor's root depth wins
    k3d = lift(kp, cam, scale_m=1.70, root_depth_m=5.0)
    assert k3d.xyz_m[19, 2] == pytest.approx(5.0)
    depth = np.zeros((1920, 1080), np.float32)
    depth[:] = 4.5
    k3i = lift(kp, cam, scale_m=1.70, depth_m=depth)
    assert k3i.xyz_m[19, 2] == pytest.approx(4.6)


def test_lift_relative_depth_pixels_and_iqbal_closed_form():
    cam, Xc, uv, conf = _body_and_camera(seed=3)
    f = cam.K[0, 0]
    Z = Xc[19, 2]
    z_px = f * (Xc[:, 2] / Z - 1.0)  # BlazePose-style z: hip-relative depth in the x scale
    kp = Keypoints2p5D("c", 0, uv, z_px, conf)
    k3 = lift(kp, cam, scale_m=1.70, method="rel_depth", depth_unit="pixels")
    ok = conf > 0
    assert k3.xyz_m[ok] == pytest.approx(Xc[ok], abs=1e-9)
    # scale-normalised metric depth: Iqbal's quadratic gives the root depth exactly
    kpm = Keypoints2p5D("c", 0, uv, Xc[:, 2] - Z, conf)
    k3m = lift(kpm, cam, scale_m=1.70, method="rel_depth", depth_unit="metres")
    assert k3m.xyz_m[ok] == pytest.approx(Xc[ok], abs=1e-9)
    n = cam.undistort_points(uv)
    wb = np.ones(len(REF_BONES))
    assert iqbal_root_depth(n, Xc[:, 2] - Z, reference_bone_lengths(1.70), wb) == pytest.approx(Z)
    # a taller person seen at the same pixels is farther away, in proportion
    k3t = lift(kpm, cam, scale_m=1.70 * 1.2, method="rel_depth", depth_unit="bone")
    assert np.isfinite(k3t.xyz_m).all()


def test_lift_without_a_reference_bone_is_nan_not_the_camera_centre():
    cam, Xc, uv, conf = _body_and_camera(seed=4)
    f = cam.K[0, 0]
    z_px = f * (Xc[:, 2] / Xc[19, 2] - 1.0)
    head_only = np.zeros(26)
    head_only[[0, 1, 2, 19]] = 0.9  # no shoulder/hip/limb pair: nothing pins the metric scale
    for unit, rd in (("pixels", z_px), ("metres", Xc[:, 2] - Xc[19, 2])):
        k3 = lift(Keypoints2p5D("c", 0, uv, rd, head_only), cam, method="rel_depth", depth_unit=unit)
        assert np.isnan(k3.xyz_m).all(), unit
        # a sensor's root depth still places it
        k3d = lift(Keypoints2p5D("c", 0, uv, rd, head_only), cam, root_depth_m=Xc[19, 2],
                   method="rel_depth", depth_unit=unit)
        assert k3d.xyz_m[19] == pytest.approx(Xc[19], abs=1e-9), unit


def test_detector_reports_the_depth_unit_for_lifting(tmp_path):
    k = len(K_NAMES)
    spec = _tiny_model(
        tmp_path,
        _peaked(k, [(0, 0)] * k),
        np.zeros((1, k, HM, HM)),
        spec_extra='depth_unit = "bone"',
    )
    det = PersonKeypointDetector(
        ModelConfig(path=str(spec), detector="none", warmup_runs=0), with_mask=False
    )
    assert det.depth_unit == "bone"
    bp = PersonKeypointDetector(ModelConfig(warmup_runs=0), with_mask=False)
    assert bp.depth_unit == "pixels"


def test_keypoints_verb_adapts_the_calibration_to_the_frame_size(tmp_path):
    import argparse

    from mocapd.calibration.formats import save_calibration
    from mocapd.daemon.errors import ConfigError
    from mocapd.fitting.cli_keypoints import _camera_model

    cam = CameraModel.from_fov("cam01", (1920, 1080), 70.0)
    save_calibration({"cam01": cam}, tmp_path / "calib.toml")
    args = argparse.Namespace(camera_calib=str(tmp_path / "calib.toml"), camera=None, hfov=70.0)
    half = _camera_model(args, "cam01", (960, 540))  # the same camera, video at half resolution
    assert half.size_wh == (960, 540)
    np.testing.assert_allclose(half.K[:2], cam.K[:2] * 0.5, atol=0.5)
    with pytest.raises(ConfigError, match="calib.toml.*1920x1080.*640x640"):
        _camera_model(args, "cam01", (640, 640))


@pytest.mark.parametrize("option,value,rule", [
    ("--hfov", "0", "a number between 1 and 179"),  # K = inf: all-NaN kp3d with found = True
    ("--hfov", "nan", "a number between 1 and 179"),
    ("--hfov", "200", "a number between 1 and 179"),  # a negative focal length
    ("--hfov", "-30", "a number between 1 and 179"),
    ("--stature", "0", "a number between 0.5 and 2.5"),  # was a pydantic traceback
    ("--threads", "-1", "an integer >= 0"),  # was a pydantic traceback
    ("--fps", "0", "a number > 0"),  # ZeroDivisionError
    ("--fps", "-5", "a number > 0"),  # negative timestamps
    ("--max-frames", "-1", "an integer >= 0"),  # read no frames
])
def test_keypoints_verb_refuses_bad_option_values(tmp_path, capsys, option, value, rule):
    from mocapd.daemon.cli import main

    (tmp_path / "imgs").mkdir()
    with pytest.raises(SystemExit) as e:
        main(["keypoints", str(tmp_path / "imgs"), "--out", str(tmp_path / "k.npz"), option, value])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and err == f"mocapd keypoints: error: argument {option}: must be {rule}" + (
        "" if "between" not in rule else " (exclusive)") + f", got {value!r}"
    assert not (tmp_path / "k.npz").exists()


def test_keypoints_verb_names_an_option_its_model_config_refuses(tmp_path, capsys):
    """--threads beyond ModelConfig's 1024 was a pydantic ValidationError traceback."""
    from mocapd.daemon.cli import main

    (tmp_path / "imgs").mkdir()
    assert main(["keypoints", str(tmp_path / "imgs"), "--out", str(tmp_path / "k.npz"), "--threads",
                 "99999999999999999999"]) == 2
    err = capsys.readouterr().err
    assert "mocapd keypoints: error: --threads 99999999999999999999: Input should be less than or equal to 1024" \
        in err and "Traceback" not in err
    assert not (tmp_path / "k.npz").exists()


def test_unloadable_detector_model_is_a_model_error(tmp_path):
    from mocapd.fitting.detector import BlazePoseDetector

    bad = tmp_path / "det.onnx"
    bad.write_bytes(b"not an onnx model")
    with pytest.raises(ModelError, match="det.onnx"):
        BlazePoseDetector(bad, {})


def test_a_detection_past_the_tilt_limit_is_turned_upright():
    from mocapd.fitting.perception import _upright
    from mocapd.fitting.roi import Roi

    r = _upright(Roi(10.0, 20.0, 300.0, np.radians(172.0)), 120.0)
    assert (r.cx, r.cy, r.size) == (10.0, 20.0, 300.0)
    assert np.isclose(np.degrees(r.rotation), -8.0)
    assert np.isclose(np.degrees(_upright(Roi(0, 0, 1, np.radians(-150.0)), 120.0).rotation), 30.0)
    # a wrapped angle: 350 deg is 10 deg from upright, kept
    assert _upright(Roi(0, 0, 1, np.radians(350.0)), 120.0).rotation == np.radians(350.0)
    # lying (90 deg) is kept; 180 turns the guard off
    assert _upright(Roi(0, 0, 1, np.radians(95.0)), 120.0).rotation == np.radians(95.0)
    assert _upright(Roi(0, 0, 1, np.pi), 180.0).rotation == np.pi


def test_lift_relative_depth_pixels_with_non_square_pixels():
    """BlazePose's z is in the image's x scale: the metric offset is z_px Z / fx. The mean of
    fx and fy was used, so a camera with fy != fx (a resize of one side, an anamorphic lens)
    got every depth offset, and the root depth the bones gave, off by (fx + fy) / 2 fx."""
    cam0, Xc, _, conf = _body_and_camera(seed=3)
    K = cam0.K.copy()
    K[1, 1] *= 1.3
    cam = cam0.with_intrinsics(K=K)
    uv = cam.project_cam(Xc)
    Z = Xc[19, 2]
    z_px = K[0, 0] * (Xc[:, 2] / Z - 1.0)
    k3 = lift(Keypoints2p5D("c", 0, uv, z_px, conf), cam, scale_m=1.70, method="rel_depth", depth_unit="pixels")
    ok = conf > 0
    assert k3.xyz_m[ok] == pytest.approx(Xc[ok], abs=1e-9)


# --------------------------------------------------------------- missing model files
def _copy_of_the_shipped_spec(folder, landmark=True, detector=True):
    """The shipped BlazePose spec in ``folder`` with links to those of its networks asked for."""
    from mocapd.fitting.onnx_runtime import MODELS_DIR

    folder.mkdir(exist_ok=True)
    (folder / "blazepose_full.toml").write_text((MODELS_DIR / "blazepose_full.toml").read_text())
    for f, want in (("blazepose_full.onnx", landmark), ("blazepose_detector.onnx", detector)):
        if want:
            (folder / f).symlink_to(MODELS_DIR / f)
    return folder / "blazepose_full.toml"


def test_a_model_name_that_is_not_shipped_names_the_shipped_ones():
    """--model blazepose_ful (a typo): the error names the shipped models, not only the two
    paths looked at."""
    with pytest.raises(ModelError, match=r"no spec found .*; the shipped models: blazepose_full"):
        load_spec("blazepose_ful")


def test_a_spec_whose_detector_file_is_missing_is_refused_saying_how_to_go_on(tmp_path, caplog):
    """The spec names its person detector and the file is not there: an error naming the file
    and the way without it (detector "hog"), not a warning that the model "ships no BlazePose
    detector" and every start and loss on OpenCV's HOG, a far weaker detector."""
    spec = _copy_of_the_shipped_spec(tmp_path / "m", detector=False)
    with pytest.raises(ModelError) as e:
        PersonKeypointDetector(ModelConfig(path=str(spec)), with_mask=False)
    msg = str(e.value)
    assert str(tmp_path / "m" / "blazepose_detector.onnx") in msg and "does not exist" in msg
    assert 'detector = "hog"' in msg and "--detector hog" in msg
    # asked for without it: no detector file needed
    PersonKeypointDetector(ModelConfig(path=str(spec), detector="hog"), with_mask=False)


@pytest.mark.parametrize("missing", ["landmark", "detector"])
def test_a_shipped_model_file_missing_from_the_install_says_how_to_get_it(tmp_path, monkeypatch, missing):
    """A fresh install without the shipped networks (a partial copy, a checkout without the
    files): the error says to reinstall, or to export them from a source checkout."""
    from mocapd.daemon.config import load_config
    from mocapd.daemon.errors import ConfigError
    from mocapd.fitting import onnx_runtime

    spec = _copy_of_the_shipped_spec(tmp_path / "models", landmark=missing != "landmark",
                                     detector=missing != "detector")  # fmt: skip
    monkeypatch.setattr(onnx_runtime, "MODELS_DIR", spec.parent)
    with pytest.raises(ModelError) as e:
        PersonKeypointDetector(ModelConfig(), with_mask=False)
    for msg in (str(e.value),):
        assert "does not exist" in msg and "reinstall mocapd" in msg and "tools/export_blazepose.py" in msg
    (tmp_path / "c.toml").write_text("[model]\npath = \"blazepose_full\"\n")
    with pytest.raises(ConfigError) as e:  # check-config and start-up refuse it, naming the key
        load_config(tmp_path / "c.toml")
    ((_f, _line, key, msg),) = e.value.problems
    assert key == "model.path" and "reinstall mocapd" in msg
