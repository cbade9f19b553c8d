"""The process never finalises while the fitting kernels compile in their background thread.

``mocapd run`` (``fitting.compile = "background"``) compiles the kernels in a thread; a daemon
stopped within its first ~30-50 s on a cold numba cache finished its ordered shutdown, then the
interpreter finalised beside that thread's LLVM and the process aborted in LLVM
("UNREACHABLE executed at Value.cpp:1278", SIGABRT, core dump) on about 1 clean stop in 15.
Now: the ``mocapd`` command (:func:`mocapd.daemon.cli.entry`) ends such a process with
``os._exit`` once the shutdown is done and its output flushed, and any other process (a
script, the tests) waits at exit for the compile to finish. Each test runs a fresh process
with a fake "compile" (a sleep) in place of the kernels' warm-up.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

TESTS = Path(__file__).parent


def _python(code: str, tmp_path: Path, timeout: float) -> tuple[subprocess.CompletedProcess, float]:
    env = {**os.environ, "MOCAPD_RUNTIME_DIR": str(tmp_path / "run")}
    t = time.monotonic()
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=tmp_path)  # fmt: skip
    return r, time.monotonic() - t


def test_a_process_that_ends_while_the_kernels_compile_waits_for_the_compile(tmp_path):
    """A script that builds a background fitter and ends at once: the interpreter waits for the
    compile (its thread ends before finalisation begins) and says why it waits."""
    mark = tmp_path / "mark"
    r, _ = _python(f"""
        import sys, time
        from mocapd.fitting.streaming import StreamingFitter
        from mocapd.fitting.toy_body import make_toy_body

        def compile_(self):  # the warm-up: still running when the script ends
            time.sleep(2.0)
            with open({str(mark)!r}, "w") as f:
                f.write("finalizing" if sys.is_finalizing() else "done before finalisation")

        StreamingFitter._warm_up_kernels = compile_
        StreamingFitter(make_toy_body(), compile="background")
        print("built")
    """, tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert mark.exists(), "the interpreter exited with the compile thread still running"
    assert mark.read_text() == "done before finalisation"
    assert "still compiling" in r.stderr, r.stderr

