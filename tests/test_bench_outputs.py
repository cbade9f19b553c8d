"""bench/outputs.py: every sink at once; its latency column is publish to receipt. And
bench/dxl_silent.py still runs on the tests' fake Dynamixel chain."""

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


def test_the_dxl_silent_bench_runs_on_the_fake_chain_the_tests_share():
    """bench/dxl_silent.py drives the wire-speed fake chain of tests/outputs_common.py (which
    moved there from a test module): a short case of each chain kind still runs, reports the
    silent servo and enables it again once its power is back."""
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "dxl_silent.py"), "--seconds", "2", "--silent", "6",
                        "--phases", "1"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [row for line in r.stdout.splitlines() if (row := line.split())[1:2] in (["answers"], ["stops"])]
    assert [row[:2] for row in rows] == [["6", "answers"], ["6", "stops"]], r.stdout
    assert all(row[6] != "-" and row[9] != "-" for row in rows), r.stdout  # reported; enabled again
