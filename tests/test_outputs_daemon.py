"""The real sinks behind the daemon's pipeline (fake cameras, detector and fitter from daemon_fakes)."""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeRig, config, make_components, wait_until  # noqa: E402

from mocapd.daemon.pipeline import Pipeline  # noqa: E402
from mocapd.daemon.sinks import SinkFanout, build_sinks  # noqa: E402

CHANNEL = {"name": "pelvis_pitch", "index": 0, "joint": "pelvis", "angle": "euler_x", "unit": "us",
           "gain": 20000.0, "offset": 1500.0, "neutral": 1500.0, "min": 1000.0, "max": 2000.0,
           "max_speed": 4000.0}


def test_pipeline_drives_a_maestro_on_loop_and_estop_stops_it():
    built = []

    def real_build(outputs, d):
        built.extend(build_sinks(outputs, d))
        return built

    comp = dataclasses.replace(make_components(FakeRig(fps=100)), build_sinks=real_build, make_fanout=SinkFanout)
    cfg = config(1, outputs=[{"kind": "maestro", "port": "loop://", "rate_hz": 100, "ramp_s": 0.1,
                              "channels": [CHANNEL]}])
    pipe = Pipeline(cfg, comp)
    frames: list[float] = []
    decoded = [0]  # bytes the reader has taken off the wire and decoded
    stop = threading.Event()

    def reader():  # the Maestro's end of the wire: decode every Set Target (skip Set Speed)
        buf, total = b"", 0
        while not stop.is_set():
            ser = built[0].driver.link.serial if built else None
            try:
                got = ser.read(ser.in_waiting or 1)
            except Exception:  # not open yet / closed
                time.sleep(0.005)
                continue
            buf, total = buf + got, total + len(got)
            while len(buf) >= 4:
                cmd, _ch, lo, hi = buf[:4]
                buf = buf[4:]
                if cmd == 0x84:
                    frames.append(((hi << 7) | lo) / 4.0)
            decoded[0] = total - len(buf)

    def has_all() -> bool:
        """The reader has decoded every byte the sink wrote (counted, not a quiet spell: a
        reader held up on a loaded machine is not done)."""
        return bool(built) and decoded[0] == built[0].driver.link.bytes_sent

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    pipe.start()
    try:
        end = time.monotonic() + 10
        while len(frames) < 40 and time.monotonic() < end:
            time.sleep(0.02)
        assert len(frames) >= 40 and all(1000.0 <= f <= 2000.0 for f in frames)
        # the servo follows the poses: the fake fitter's camera-frame root (about the identity there,
        # a body upside down once turned to y up, as the sink reads a pelvis: its pitch past 180 deg)
        # drives the channel off neutral, to its limit
        assert min(frames) < 1500.0
        n = len(frames)
        pipe.estop()
        assert wait_until(lambda: 0.0 in frames[n:], 5)  # pulses off
        assert wait_until(has_all, 5)  # the reader has what was written
        k, sent = len(frames), built[0].driver.link.bytes_sent
        time.sleep(0.2)  # 20 ticks at 100 Hz
        assert built[0].driver.link.bytes_sent == sent and len(frames) == k  # latched: nothing more on the wire
        st = pipe.stats()["sinks"]["maestro"]
        assert st["estop"] and st["state"] == "estop" and st["errors"] == 0
        pipe.clear_estop()
        assert wait_until(lambda: len(frames) > k + 5, 5)
        assert all(1000.0 <= f <= 2000.0 for f in frames[k:])
        real_close = built[0].driver.close
        built[0].driver.close = lambda: None  # keep loop:// readable until the reader has the last bytes
        pipe.stop(2)
        assert wait_until(has_all, 5)
        assert frames[-1] == 0.0  # a clean stop ends with the pulses off
        real_close()
    finally:
        pipe.stop(2)
        stop.set()
        th.join(2)
