"""bench/outputs.py: every sink at once; its latency column is publish to receipt."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_vmc_latency_is_from_publish_to_receipt():
    """/VMC/Ext/T counts from the sink's first pose (not the monotonic clock, since the change
    for float32's precision), and the bench took it for a monotonic time: "latency p50
    57647202 ms", the machine's uptime. And it exited 1: its Dynamixel on a pty answers no
    status read, a device fault counted in errors, so `make bench` stopped at it."""
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "outputs.py"), "--seconds", "1.5"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.strip()}
    for sink in ("vmc", "websocket"):
        m = re.search(r"latency p50 ([0-9.]+) ms, p99 ([0-9.]+) ms", rows[sink])
        assert m, rows[sink]
        p50, p99 = map(float, m.groups())
        assert 0 <= p50 <= p99 < 1000, rows[sink]
