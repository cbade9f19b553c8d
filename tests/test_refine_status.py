"""What `mocapd refine status` and the refine metrics say about jobs that fail or stop
(fake backends: no training)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from mocapd.daemon.refine_queue import RefineQueue, RefineWorker, status_lines

sys.path.insert(0, str(Path(__file__).parent))
from refine_helpers import refine_cfg  # noqa: E402


def _recording(tmp_path: Path, name: str = "take.mcap") -> Path:
    p = tmp_path / name  # submit looks at the first bytes only; the fake backends read nothing
    p.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 16)
    return p


class _Fails:
    def run(self, job, out_dir, progress, should_stop=None):
        raise ValueError("an older failure")


class _Dies:
    def run(self, job, out_dir, progress, should_stop=None):
        raise SystemExit("killed")


def _last_failure_line(q: RefineQueue) -> str:
    return next(x for x in status_lines(q.dir) if x.startswith("refine: last failure"))


def test_a_job_failed_by_the_kill_count_is_the_last_failure(tmp_path):
    """It was failed without a status update: status went on naming an older failure."""
    from mocapd.daemon import refine_queue as rq

    cfg = refine_cfg(tmp_path)
    q = RefineQueue(cfg.queue_dir)
    old = q.submit(_recording(tmp_path))
    RefineWorker(cfg, q, backend=_Fails()).run(once=True)
    assert old.id in _last_failure_line(q)
    killer = q.submit(_recording(tmp_path))
    for _ in range(rq.MAX_ATTEMPTS):
        with pytest.raises(SystemExit):
            RefineWorker(cfg, q, backend=_Dies()).run(once=True)
    RefineWorker(cfg, q, backend=_Dies()).run(once=True)  # gives up on it
    line = _last_failure_line(q)
    assert killer.id in line and f"{rq.MAX_ATTEMPTS} attempts" in line
    assert q.read_status()["last_failure"]["job"] == killer.id


class _Unfinished:
    def run(self, job, out_dir, progress, should_stop=None):
        return {"finished": False, "step": 3}


def test_a_job_that_ends_unfinished_unasked_is_the_last_failure(tmp_path):
    cfg = refine_cfg(tmp_path)
    q = RefineQueue(cfg.queue_dir)
    job = q.submit(_recording(tmp_path))
    RefineWorker(cfg, q, backend=_Unfinished()).run(once=True)
    assert job.id in _last_failure_line(q) and "unfinished at step 3" in _last_failure_line(q)
