"""Outputs benchmark: every sink at once, over real OS transports, fed at the pose rate.

Poses come from a replay's POSES.npz (``mocapd replay ... --out-poses P.npz``:
rows without a pose are sent as the last good pose with tracking "lost", as the
pipeline does) or, without ``--poses``, from a smooth random walk. Joints come
from the shipped open body model (the procedural toy body if it is not built).

Sinks: a 24-channel Maestro (compact) and a 6-servo Dynamixel arm on
pseudo-terminals (real tty devices opened by pyserial; a reader thread on the
other end decodes every frame and checks it against the limits), VMC to a
python-osc UDP receiver, the WebSocket stream to a client, BVH and AMASS
files. Prints per sink: rate, drops, errors, and for VMC / WebSocket the
latency from publish to receipt (p50 / p99).

    .venv/bin/python bench/outputs.py [--poses POSES.npz] [--seconds 5] [--rate 60]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def body_model():
    from mocapd.daemon.errors import ModelError
    from mocapd.fitting import load_body_model

    try:
        return load_body_model("open"), "open"
    except ModelError:
        from mocapd.fitting.toy_body import make_toy_body

        return make_toy_body(), "toy"


def pose_rows(path: str | None, n: int, rng):
    """(poses (T,72), trans (T,3), scale (T,), betas (10,), ok (T,) bool)."""
    if path:
        z = np.load(path)
        poses, trans, scale = z["poses"], z["trans"], z["scale"]
        ok = np.isfinite(poses).all(1) & np.isfinite(trans).all(1)
        return poses, trans, scale, z["betas"], ok
    steps = rng.normal(scale=0.02, size=(n, 72))
    poses = np.cumsum(steps, axis=0)
    poses = 0.6 * np.tanh(poses / 0.6)
    trans = np.tile([0.0, 0.9, 2.5], (n, 1))
    return poses, trans, np.ones(n), np.zeros(10), np.ones(n, bool)


def rig_channels(kind: str, n: int):
    from mocapd.daemon.config import ChannelConfig
    from mocapd.fitting.types import SMPL_JOINTS

    out = []
    for i in range(n):
        j = SMPL_JOINTS[1 + i % 23]
        if kind == "maestro":
            out.append(ChannelConfig(name=f"{j}_{i}", index=i, joint=j, angle="euler_" + "xyz"[i % 3], unit="us",
                                     offset=1500, neutral=1500, min=900, max=2100, max_speed=1500))
        else:
            out.append(ChannelConfig(name=f"{j}_{i}", index=i + 1, joint=j, angle="euler_" + "xyz"[i % 3],
                                     unit="deg", offset=180, neutral=180, min=90, max=270, max_speed=180))
    return out


class PtyReader(threading.Thread):
    """The device end of a pseudo-terminal: reads and decodes what the sink sends."""

    def __init__(self, fd: int, decode, lo: float, hi: float) -> None:
        super().__init__(daemon=True)
        self.fd, self.decode, self.lo, self.hi = fd, decode, lo, hi
        self.buf = bytearray()
        self.frames = self.bad = self.nbytes = self.off = 0
        self.stop = threading.Event()

    def run(self) -> None:
        import select

        while not self.stop.is_set():
            r, _, _ = select.select([self.fd], [], [], 0.1)
            if not r:
                continue
            try:
                data = os.read(self.fd, 65536)
            except OSError:
                break
            self.nbytes += len(data)
            self.buf += data
            for vals in self.decode(self.buf):
                if all(v == 0 for v in vals):  # Maestro target 0 = pulses off (the stop's safe-off)
                    self.off += 1
                    continue
                self.frames += 1
                if not all(self.lo - 0.5 <= v <= self.hi + 0.5 for v in vals):
                    self.bad += 1


def decode_maestro(buf: bytearray):
    while len(buf) >= 4:
        if buf[0] != 0x84:
            del buf[0]
            continue
        lo, hi = buf[2], buf[3]
        del buf[:4]
        yield [((hi << 7) | lo) / 4.0]


def decode_dynamixel(buf: bytearray):
    while len(buf) >= 10:
        i = buf.find(b"\xff\xff\xfd\x00")
        if i < 0:
            del buf[:-3]
            return
        del buf[:i]
        if len(buf) < 7:
            return
        n = int.from_bytes(buf[5:7], "little")
        if len(buf) < 7 + n:
            return
        body = bytes(buf[7:5 + n]).replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")
        del buf[:7 + n]
        if body[0] == 0x83 and body[1:3] == bytes([116, 0]):
            d = body[5:]
            yield [int.from_bytes(d[k + 1:k + 5], "little", signed=True) * 360 / 4096 for k in range(0, len(d), 5)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", help="POSES.npz of a replay (default: a random walk)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=60.0, help="poses per second published")
    a = ap.parse_args()

    from pythonosc import dispatcher, osc_server
    from websockets.sync.client import connect

    from mocapd.daemon.config import OutputConfig
    from mocapd.daemon.sinks import SinkFanout, build_sinks
    from mocapd.fitting.types import BodyPose

    rng = np.random.default_rng(0)
    body, body_name = body_model()
    n = int(a.seconds * a.rate)
    poses, trans, scale, betas, ok = pose_rows(a.poses, n, rng)
    T = len(poses)
    J = body.joints(np.nan_to_num(poses), betas=betas, trans=np.nan_to_num(trans), scale=np.nan_to_num(scale, nan=1.0))
    K = body.keypoints(np.nan_to_num(poses), betas=betas, trans=np.nan_to_num(trans),
                       scale=np.nan_to_num(scale, nan=1.0))

    tmp = Path(tempfile.mkdtemp(prefix="mocapd-bench-outputs-"))
    m_master, m_slave = os.openpty()
    d_master, d_slave = os.openpty()
    maestro_ch, dxl_ch = rig_channels("maestro", 24), rig_channels("dynamixel", 6)
    readers = [PtyReader(m_master, decode_maestro, 900, 2100), PtyReader(d_master, decode_dynamixel, 90, 270)]
    for r in readers:
        r.start()

    vmc_lat: list[float] = []
    first_s: list[float] = []  # the first pose's capture time: /VMC/Ext/T counts from the sink's first pose
    disp = dispatcher.Dispatcher()
    disp.map("/VMC/Ext/T", lambda _a, t: vmc_lat.append(time.monotonic() - first_s[0] - t) if first_s else None)
    osc = osc_server.ThreadingOSCUDPServer(("127.0.0.1", 0), disp)
    threading.Thread(target=osc.serve_forever, daemon=True).start()

    outputs = [
        OutputConfig(kind="maestro", name="maestro24", port=os.ttyname(m_slave), baudrate=115200, channels=maestro_ch),
        # no servo answers on the pty: its status reads would be a device fault (no reply, reconnect)
        OutputConfig(kind="dynamixel", name="dxl6", port=os.ttyname(d_slave), baudrate=1_000_000, channels=dxl_ch,
                     status_period_s=0.0),
        OutputConfig(kind="vmc", udp_port=osc.server_address[1]),
        OutputConfig(kind="websocket", tcp_port=0),
        OutputConfig(kind="bvh", path=str(tmp / "bench.bvh")),
        OutputConfig(kind="amass", path=str(tmp / "bench.npz")),
    ]
    sinks = build_sinks(outputs)
    fan = SinkFanout(sinks)
    fan.start()
    ws_sink = next(s for s in sinks if s.kind == "websocket")
    ws_sink.wait_ready()
    ws_lat: list[float] = []
    ws_stop = threading.Event()

    def ws_client():
        with connect(f"ws://127.0.0.1:{ws_sink.port}/", max_size=None) as ws:
            while not ws_stop.is_set():
                try:
                    m = json.loads(ws.recv(timeout=0.2))
                except TimeoutError:
                    continue
                if m["type"] == "pose":
                    ws_lat.append(time.monotonic() - m["timestamp_ns"] * 1e-9)

    wt = threading.Thread(target=ws_client, daemon=True)
    wt.start()
    time.sleep(0.3)

    last = None
    t0 = time.monotonic()
    published = 0
    while time.monotonic() - t0 < a.seconds:
        k = published % T
        now_ns = time.monotonic_ns()
        if ok[k]:
            if not first_s:  # the first pose published (rows without a pose are sent only after one)
                first_s.append(now_ns * 1e-9)
            last = BodyPose(timestamp_ns=now_ns, pose_aa=poses[k].reshape(24, 3), betas=betas, trans_m=trans[k],
                            scale=float(scale[k]), joints_m=J[k], keypoints_m=K[k], seq=published)
            fan.publish(last)
        elif last is not None:
            fan.publish(BodyPose(timestamp_ns=now_ns, pose_aa=last.pose_aa, betas=betas, trans_m=last.trans_m,
                                 scale=last.scale, joints_m=last.joints_m, keypoints_m=last.keypoints_m,
                                 tracking="lost", seq=published))
        published += 1
        time.sleep(max(0.0, t0 + published / a.rate - time.monotonic()))
    stats = fan.stats()
    ws_stop.set()
    wt.join(2)
    fan.stop(2.0)
    time.sleep(0.2)
    for r in readers:
        r.stop.set()
    osc.shutdown()

    print(f"body model: {body_name}; poses: {a.poses or 'random walk'} ({int(ok.sum())}/{T} with a pose); "
          f"published {published} at {a.rate:g} Hz for {a.seconds:g} s")
    print(f"{'sink':<10} {'rate Hz':>8} {'drops':>6} {'errors':>6}  notes")
    for name, st in stats.items():
        note = ""
        if name == "maestro24":
            r = readers[0]
            note = (f"{r.frames // 24} frames decoded on the pty, {r.bad} out of limits, {r.nbytes} bytes, "
                    f"{r.off // 24} pulses-off frame at stop")
        elif name == "dxl6":
            r = readers[1]
            note = f"{r.frames} Sync Writes decoded on the pty, {r.bad} out of limits"
        elif name == "vmc" and vmc_lat:
            note = f"latency p50 {1e3 * np.median(vmc_lat):.2f} ms, p99 {1e3 * np.percentile(vmc_lat, 99):.2f} ms"
        elif name == "websocket" and ws_lat:
            note = f"latency p50 {1e3 * np.median(ws_lat):.2f} ms, p99 {1e3 * np.percentile(ws_lat, 99):.2f} ms"
        elif name in ("bvh", "amass"):
            note = f"{st.get('frames')} frames -> {st.get('path')}"
        print(f"{name:<10} {st['rate_hz']:>8.1f} {st['drops']:>6} {st['errors']:>6}  {note}")
    bad = sum(r.bad for r in readers) + sum(st["errors"] for st in stats.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
