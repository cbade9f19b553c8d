"""Fakes for the daemon tests: cameras, detector, lifting, fitter, sinks.

They keep the contracts of the real parts (docs/architecture.md): a camera
raises DeviceNotAvailable while unplugged and DeviceIOError when a read
fails, a sink's ``submit`` never blocks and drops the oldest value of its
small queue, the detector returns None when nobody is in view.
"""

from __future__ import annotations

import collections
import json
import threading
import time

import numpy as np

from mocapd.calibration.camera import CameraModel
from mocapd.daemon.errors import DeviceIOError, DeviceNotAvailable
from mocapd.daemon.pipeline import Components
from mocapd.drivers.frame import Frame
from mocapd.fitting.types import BodyPose, Keypoints2p5D, Keypoints3D
from tests.camera_fakes import wait_until  # noqa: F401 - re-exported for the daemon tests

W, H = 64, 48
BASE_UV = np.stack([np.linspace(10, 50, 26), np.linspace(5, 40, 26)], axis=1)


class FakeRig:
    """Shared state of fake cameras: which are unplugged, per-frame meta flags."""

    def __init__(self, fps: float = 200.0, n_frames: int | None = None, file_time: bool = False, meta_fn=None,
                 timeline: dict[str, float] | None = None, size_fn=None, image_fn=None):
        self.fps = fps
        self.n_frames = n_frames
        self.file_time = file_time  # timestamps from the frame index (like a video file)
        self.meta_fn = meta_fn or (lambda cam, seq: {})
        # (camera, seq) -> (w, h) of that frame: a mode switch, one odd-sized frame
        self.size_fn = size_fn or (lambda cam, seq: (W, H))
        # (camera, seq, (w, h)) -> that frame's picture (H, W, 3) uint8 (default: one grey level)
        self.image_fn = image_fn or (lambda cam, seq, wh: np.full((wh[1], wh[0], 3), seq % 256, np.uint8))
        self.unplugged: set[str] = set()
        # like files played in real time: each camera on its own timeline that starts
        # this many seconds late, frames paced and carrying meta["pts_ns"]
        self.timeline = timeline
        self.opens = collections.Counter()
        self.lock = threading.Lock()
        self.t0_ns = time.monotonic_ns()

    def open_camera(self, cfg, model=None):
        return FakeCamera(self, cfg.name, model, cfg.hfov_deg)


class FakeCamera:
    def __init__(self, rig: FakeRig, name: str, model, hfov_deg: float = 60.0):
        self.rig, self.name, self.camera_model = rig, name, model
        self.hfov_deg = hfov_deg
        self.seq = 0
        self.is_open = False
        self.eof = False
        self._t0 = None
        self.stats = {"reconnects": 0, "failures": 0}

    def open(self):
        if self.name in self.rig.unplugged:
            raise DeviceNotAvailable(f"{self.name}: no such device")
        self.rig.opens[self.name] += 1
        self.is_open = True
        if not self.rig.file_time:  # live cameras tick together on the rig's clock (synchronised)
            period = 1e9 / self.rig.fps
            self.seq = max(self.seq, int((time.monotonic_ns() - self.rig.t0_ns) / period) + 1)
        return self

    def read(self, timeout: float):
        if self.name in self.rig.unplugged:
            self.is_open = False
            raise DeviceIOError(f"{self.name}: device vanished")
        if self.rig.n_frames is not None and self.seq >= self.rig.n_frames:
            self.eof = True
            return None
        period = 1e9 / self.rig.fps
        if self.rig.timeline is not None:
            if self._t0 is None:
                time.sleep(self.rig.timeline.get(self.name, 0.0))
                self._t0 = time.monotonic_ns()
            pts = int(self.seq * period)
            delay = (self._t0 + pts - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(min(delay, timeout))
            w, h = self.rig.size_fn(self.name, self.seq)
            f = Frame(self.name, self.rig.image_fn(self.name, self.seq, (w, h)), self._t0 + pts, seq=self.seq,
                      camera_model=self._model((w, h)), meta={"pts_ns": pts, **self.rig.meta_fn(self.name, self.seq)})
            self.seq += 1
            return f
        if self.rig.file_time:
            ts = int(self.seq * period)
        else:
            ts = self.rig.t0_ns + int(self.seq * period)
            delay = (ts - time.monotonic_ns()) / 1e9
            if delay > timeout:
                time.sleep(timeout)
                return None
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:  # fell behind (slow reader): skip to now, like a sensor
                self.seq = int((time.monotonic_ns() - self.rig.t0_ns) / period)
                ts = self.rig.t0_ns + int(self.seq * period)
        w, h = self.rig.size_fn(self.name, self.seq)
        img = self.rig.image_fn(self.name, self.seq, (w, h))
        f = Frame(self.name, img, ts, seq=self.seq, camera_model=self._model((w, h)),
                  meta=self.rig.meta_fn(self.name, self.seq))
        self.seq += 1
        return f

    def _model(self, size_wh):
        # as CameraSource._deliver: every frame carries the model the camera was opened with,
        # else the field of view's, made at the first frame's size and kept (a frame of another
        # size is the pipeline's to give its own model, Pipeline._emit)
        if self.camera_model is None:
            self.camera_model = CameraModel.from_fov(self.name, size_wh, self.hfov_deg)
        return self.camera_model

    def close(self):
        self.is_open = False


class GapRig(FakeRig):
    """A FakeRig whose cameras skip frames 20..49 (0.6 s at 50 fps: a camera that went away
    and came back)."""

    def open_camera(self, cfg, model=None):
        cam = FakeCamera(self, cfg.name, model, cfg.hfov_deg)
        read = cam.read

        def jumping(timeout):
            if cam.seq == 20:
                cam.seq = 50
            return read(timeout)

        cam.read = jumping
        return cam


class StampRig(FakeRig):
    """A FakeRig whose frames carry ``stamp(camera, seq, timestamp_ns) -> timestamp_ns``: a
    driver's bad stamp, a clock that jumps (``stamp`` may keep state: a live camera skips
    seq numbers when its reader falls behind)."""

    def __init__(self, stamp, **kw):
        super().__init__(**kw)
        self.stamp = stamp

    def open_camera(self, cfg, model=None):
        import dataclasses

        cam = FakeCamera(self, cfg.name, model, cfg.hfov_deg)
        read = cam.read

        def stamped(timeout):
            f = read(timeout)
            return f if f is None else dataclasses.replace(f, timestamp_ns=self.stamp(f.camera, f.seq, f.timestamp_ns))

        cam.read = stamped
        return cam


class FakeDetector:
    """uv = a fixed pattern moved by the frame's seq; ``meta`` flags: nan, none."""

    def __init__(self, cfg=None, with_mask: bool = False):
        self.calls = 0
        self.with_mask = with_mask

    def process(self, frame: Frame):
        self.calls += 1
        if frame.meta.get("none"):
            return None
        uv = BASE_UV + 0.01 * frame.seq
        if frame.meta.get("nan"):
            uv = np.full_like(uv, np.nan)
        mask = None
        if self.with_mask:  # the person's box, as a soft mask of the frame's size
            h, w = frame.image_bgr.shape[:2]
            mask = np.zeros((h, w), np.float32)
            x0, y0 = np.clip(np.floor(np.nanmin(BASE_UV, 0)).astype(int), 0, [w - 1, h - 1])
            x1, y1 = np.clip(np.ceil(np.nanmax(BASE_UV, 0)).astype(int), 0, [w - 1, h - 1])
            mask[y0:y1 + 1, x0:x1 + 1] = 1.0
        return Keypoints2p5D(frame.camera, frame.timestamp_ns, uv, np.zeros(26), np.full(26, 0.9), seq=frame.seq,
                             mask=mask)

    def reset(self):
        pass


def fake_lift(kp, camera, scale_m=None, root_depth_m=None, depth_m=None, depth_unit="pixels"):
    n = camera.undistort_points(kp.uv_px)
    xyz = np.concatenate([n * 3.0, np.full((26, 1), 3.0)], axis=1)
    return Keypoints3D(kp.timestamp_ns, xyz, kp.conf, frame=f"camera:{kp.camera}")


def fake_triangulate(cams, uv, conf, min_views=2, **kw):
    xyz = np.zeros((uv.shape[1], 3))
    for c, u in zip(cams, uv, strict=True):
        n = c.undistort_points(u)
        xyz += c.cam_to_world(np.concatenate([n * 3.0, np.full((len(n), 1), 3.0)], axis=1))
    used = conf > 0
    return xyz / len(cams), conf.min(axis=0), used


class FakeFitter:
    def __init__(self, cfg=None, delay_s: float = 0.0):
        self.delay_s = delay_s
        self.release = threading.Event()  # set: a fit in its delay ends now (a test's clean-up)
        self.entered = threading.Event()  # set at the start of the first fit
        self.body = None
        self.resets = 0
        self.fits = []

    def fit(self, kp: Keypoints3D, cameras=None) -> BodyPose:
        self.entered.set()
        if self.delay_s:
            self.release.wait(self.delay_s)
        self.fits.append((kp.frame, kp.cameras))
        good = kp.conf > 0
        trans = kp.xyz_m[good].mean(axis=0)
        aa = np.zeros((24, 3))
        aa[0, 0] = 0.001 * kp.seq
        return BodyPose(kp.timestamp_ns, aa, np.zeros(10), trans, 1.0, np.tile(trans, (24, 1)), kp.xyz_m,
                        frame=kp.frame)

    def reset(self):
        self.resets += 1


class FakeSink:
    """A sink with the contract's shape: own thread, bounded drop-oldest queue."""

    def __init__(self, name="list", queue_len=4, stall: threading.Event | None = None, work_s=0.0):
        self.name = name
        self.q: collections.deque = collections.deque(maxlen=queue_len)
        self.cv = threading.Condition()
        self.stall = stall
        self.work_s = work_s
        self.received: list[BodyPose] = []
        self.submitted = 0
        self.drops = 0
        self.stopped = False
        self.safe_state = False
        self.estopped = False
        self._t = None

    def active_estop_input(self):  # as Sink's: a sink without an e-stop input has none
        return None

    def start(self):
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def submit(self, pose):
        with self.cv:
            if len(self.q) == self.q.maxlen:
                self.drops += 1
            self.q.append(pose)
            self.submitted += 1
            self.cv.notify()

    def _run(self):
        while True:
            with self.cv:
                self.cv.wait_for(lambda: self.q or self.stopped)
                if self.stopped:
                    return
                pose = self.q.popleft()
            if self.stall is not None:
                self.stall.wait()
            if self.work_s:
                time.sleep(self.work_s)
            self.received.append(pose)

    def stop(self, timeout=1.0):
        with self.cv:
            self.stopped = True
            self.cv.notify_all()
        if self.stall is not None:
            self.stall.set()
        self._t.join(timeout)
        self.safe_state = True

    def stats(self):
        return {"submitted": self.submitted, "drops": self.drops, "sent": len(self.received)}


class FakeFanout:
    def __init__(self, sinks):
        self.sinks = list(sinks)
        self.estops = []

    def start(self):
        for s in self.sinks:
            s.start()

    def publish(self, pose):
        for s in self.sinks:
            s.submit(pose)

    def stop(self, timeout=2.0):
        for s in self.sinks:
            s.stop(timeout)

    def estop(self, latched=True, reason="estop"):
        self.estops.append(latched)
        for s in self.sinks:
            s.estopped = True


class FakeGrouper:
    """Groups frames of the named cameras whose timestamps lie within tolerance."""

    def __init__(self, names, tolerance_ms, max_wait_ms):
        self.names = list(names)
        self.tol = int(tolerance_ms * 1e6)
        self.wait = int(max_wait_ms * 1e6)
        self.open: list[dict] = []  # [{ts, frames}]

    def push(self, frame, now_ns=None):
        for s in self.open:
            if abs(frame.timestamp_ns - s["ts"]) <= self.tol and frame.camera not in s["frames"]:
                s["frames"][frame.camera] = frame
                return
        self.open.append({"ts": frame.timestamp_ns, "frames": {frame.camera: frame}})
        self.open.sort(key=lambda s: s["ts"])

    def poll(self, now_ns):
        import types

        out, keep = [], []
        for s in self.open:
            if len(s["frames"]) == len(self.names) or now_ns - s["ts"] > self.wait:
                out.append(types.SimpleNamespace(timestamp_ns=s["ts"],
                                                 frames={n: s["frames"].get(n) for n in self.names}))
            else:
                keep.append(s)
        self.open = keep
        return out


def calibration_for(names):
    cams = {}
    for i, n in enumerate(names):
        c = CameraModel.from_fov(n, (W, H), 60.0)
        ang = 0.3 * i
        R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
        cams[n] = c.with_pose(R, np.array([0.1 * i, 0, 0]))
    return cams


def make_components(rig: FakeRig, sinks=None, fitter: FakeFitter | None = None, calibration=None,
                    recorder=None) -> Components:
    sinks = [FakeSink()] if sinks is None else sinks
    fitter = fitter or FakeFitter()
    return Components(
        open_camera=rig.open_camera,
        make_detector=FakeDetector,
        lift=fake_lift,
        triangulate=fake_triangulate,
        make_fitter=lambda cfg: fitter,
        build_sinks=lambda outputs, d: sinks,
        make_fanout=FakeFanout,
        make_grouper=FakeGrouper,
        make_recorder=recorder,
        load_calibration=(lambda p: calibration) if calibration is not None else None,
    )


def config(n_cams=1, calibrated=False, tmp=None, **sections):
    from mocapd.daemon.config import validate_dict

    d = {"cameras": [{"name": f"cam{i}", "kind": "fake", "read_timeout_s": 0.2, "reconnect_max_s": 0.2}
                     for i in range(n_cams)],
         "metrics": {"enabled": False}, "preview": {"enabled": False}}
    if calibrated:
        d["rig"] = {"calibration": "calib.toml"}
    for k, v in sections.items():
        d[k] = v
    src = str(tmp / "mocapd.toml") if tmp else "<test>"
    return validate_dict(d, src)


def run_to_end(pipe, wait_s: float = 30.0) -> dict:
    """Start a lossless ``pipe``, assert that its fake files end within ``wait_s``, stop it
    (also when they do not); -> its stats."""
    pipe.start()
    try:
        assert pipe.wait_done(wait_s)
    finally:
        pipe.stop(2)
    return pipe.stats()


def read_json(ws, stop: threading.Event, on_message) -> None:
    """Each JSON message a ``websockets`` sync client receives, handed to ``on_message``, until
    ``stop`` is set or the connection closes (a test's reader thread)."""
    while not stop.is_set():
        try:
            m = json.loads(ws.recv(timeout=0.2))
        except TimeoutError:
            continue
        except Exception:  # noqa: BLE001 - closed
            return
        on_message(m)
