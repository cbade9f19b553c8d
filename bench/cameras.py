"""Camera sources and the MCAP recorder: how fast, how big, how much a crash loses.

    python bench/cameras.py          (or: mocapd bench cameras)

Prints one table: synthetic render time per frame (toy and open body), video
decode rate on the Pose2Sim demo (when cached), recorder cost per frame and
bytes per frame, reader rate, and the data lost when a recorder is killed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mocapd.daemon.config import CameraConfig, RecordingConfig
from mocapd.drivers.cameras import open_camera
from mocapd.drivers.recording import McapRecorder, read_recording


def timed_reads(cfg, n, **kw):
    with open_camera(cfg, **kw) as cam:
        cam.read(5.0)
        t = time.perf_counter()
        frames = [cam.read(5.0) for _ in range(n)]
        return (time.perf_counter() - t) / n * 1e3, frames


def main(argv=None) -> int:
    import argparse

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)  # --help, nothing else
    rows = []
    for body in ("toy", "open"):
        for w, h in ((320, 240), (640, 480)):
            cfg = CameraConfig(name="s", kind="synthetic", path=body, width=w, height=h, realtime=False)
            try:
                ms, frames = timed_reads(cfg, 20)
            except Exception as e:  # noqa: BLE001 - the open body may not be built
                rows.append((f"synthetic {body} {w}x{h}", "n/a", str(e)[:60]))
                continue
            rows.append((f"synthetic {body} {w}x{h}", f"{ms:.1f} ms/frame", frames[0].meta["gt"]["body"]))

    demo = Path(os.environ.get("MOCAPD_CACHE", Path.home() / ".cache" / "mocapd")) / \
        "pose2sim-0.10.49/Pose2Sim/Demo_SinglePerson/videos/cam01.mp4"
    frames = None
    if demo.exists():
        ms, frames = timed_reads(CameraConfig(name="v", kind="video", path=str(demo), realtime=False), 30)
        rows.append(("video decode 1080x1920 (Pose2Sim)", f"{ms:.1f} ms/frame", f"{1e3 / ms:.0f} fps"))
    if frames is None:
        _, frames = timed_reads(CameraConfig(name="v", kind="fake", width=1280, height=720, realtime=False), 30)

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "b.mcap"
        w, h = frames[0].size_wh
        with McapRecorder(path, RecordingConfig()) as rec:
            t = time.perf_counter()
            for f in frames:
                rec.write_frame(f)
            ms = (time.perf_counter() - t) / len(frames) * 1e3
        size = path.stat().st_size / len(frames)
        rows.append((f"recorder write_frame {w}x{h} JPEG q85", f"{ms:.1f} ms/frame", f"{size / 1e3:.0f} kB/frame"))
        t = time.perf_counter()
        r = read_recording(path)
        ms = (time.perf_counter() - t) / len(frames) * 1e3
        rows.append(("read_recording (decode JPEG)", f"{ms:.1f} ms/frame", f"complete={r.complete}"))

        child = (
            "import sys\n"
            "from mocapd.daemon.config import CameraConfig, RecordingConfig\n"
            "from mocapd.drivers.cameras import open_camera\n"
            "from mocapd.drivers.recording import McapRecorder\n"
            "cam = open_camera(CameraConfig(name='k', kind='fake', width=640, height=480, fps=30)).open()\n"
            "rec = McapRecorder(sys.argv[1], RecordingConfig())\n"
            "while True:\n"
            "    f = cam.read(1.0); rec.write_frame(f); print(f.timestamp_ns, flush=True)\n")
        losses = []
        for k in range(5):
            p = Path(d) / f"k{k}.mcap"
            proc = subprocess.Popen([sys.executable, "-c", child, str(p)], stdout=subprocess.PIPE, text=True)
            written = [int(proc.stdout.readline()) for _ in range(45 + 7 * k)]
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            proc.stdout.close()
            got = read_recording(p).frames.get("k", [])
            last = got[-1].timestamp_ns if got else written[0]
            losses.append((written[-1] - last) / 1e9)
        rows.append(("SIGKILL mid-recording (5 runs, 30 fps)", f"lost max {max(losses):.2f} s",
                     f"mean {np.mean(losses):.2f} s (chunk_seconds 0.5)"))

    wid = max(len(r[0]) for r in rows)
    print(f"{'what':<{wid}}  {'result':<18}  notes")
    for a, b, c in rows:
        print(f"{a:<{wid}}  {b:<18}  {c}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
