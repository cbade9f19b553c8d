"""Tests that a mutation audit of the daemon core found missing (daemon/config.py, mailbox.py,
locks.py, metrics.py, control.py, refine_queue.py, pipeline.py, replay.py): each one fails when
the behaviour it names is broken (a range of the schema, a check across keys, newest-wins, a drop
counter, a NaN guard, a time window), and the expectations come from the documented semantics
(docs/architecture.md, the schema's descriptions, the modules' docstrings) or are computed by
hand, not taken from our own code's output. Nothing here depends on how fast the machine is."""

from __future__ import annotations

import dataclasses
import os
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import (  # noqa: E402
    BASE_UV,
    FakeDetector,
    FakeFitter,
    FakeRig,
    FakeSink,
    calibration_for,
    config,
    fake_lift,
    make_components,
    wait_until,
)

from mocapd.daemon.config import load_config, validate_dict  # noqa: E402
from mocapd.daemon.errors import ConfigError  # noqa: E402
from mocapd.daemon.pipeline import Pipeline  # noqa: E402

CAMERA = '[[cameras]]\nname = "cam0"\nkind = "fake"\n'


# ------------------------------------------------------------------ config
def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text(textwrap.dedent(text))
    return p


def _problems(tmp_path: Path, text: str) -> list[tuple[str, str]]:
    """(dotted key, message) of each problem start-up (``mocapd run``'s load) reports."""
    p = _write(tmp_path, CAMERA + text)
    with pytest.raises(ConfigError) as e:
        load_config(p, check_files=True)
    return [(key, msg) for _f, _line, key, msg in e.value.problems]


def _loads(tmp_path: Path, text: str):
    return load_config(_write(tmp_path, CAMERA + text), check_files=True)


def _channel(unit: str = "us", lo: float = 1000.0, hi: float = 2000.0, neutral: float | None = None,
             extra: str = "") -> str:
    neutral = (lo + hi) / 2 if neutral is None else neutral
    return (f'[[outputs.channels]]\nname = "c1"\nindex = 1\njoint = "l_elbow"\nunit = "{unit}"\n'
            f"neutral = {neutral}\nmin = {lo}\nmax = {hi}\nmax_speed = 100.0\n{extra}")


MAESTRO = '[[outputs]]\nkind = "maestro"\nport = "loop://"\n'


@pytest.mark.parametrize("text,key", [
    ("[[cameras]]\nname = \"cam1\"\nkind = \"fake\"\nfps = 0\n", "cameras[1].fps"),  # no frame ever
    ("[[cameras]]\nname = \"cam1\"\nkind = \"fake\"\nhfov_deg = 180\n", "cameras[1].hfov_deg"),  # no pinhole
    ("[filter]\nmin_tracked_keypoints = 27\n", "filter.min_tracked_keypoints"),  # there are 26 keypoints
    ("[daemon]\nshutdown_timeout_s = 0\n", "daemon.shutdown_timeout_s"),
    ("[metrics]\nport = 65536\n", "metrics.port"),  # TCP ports are 16 bits
    ("[recording]\njpeg_quality = 101\n", "recording.jpeg_quality"),  # JPEG quality is 1..100
    (MAESTRO + "watchdog_s = 2.5\n" + _channel(), "outputs[0].watchdog_s"),  # watchdog <= 2 s
    (MAESTRO + "ramp_s = 0.05\n" + _channel(), "outputs[0].ramp_s"),  # ramp >= 0.1 s
])
def test_a_value_out_of_its_documented_range_is_refused_naming_the_key(tmp_path, text, key):
    assert key in [k for k, _ in _problems(tmp_path, text)]


def test_the_ends_of_the_documented_ranges_load(tmp_path):
    """watchdog <= 2 s, ramp >= 0.1 s (docs/architecture.md, safety); 26 keypoints; a take of
    max_take_s = 0 is never closed before stop; min_parallax_deg = full_parallax_deg = 0
    turns the parallax check off."""
    cfg = _loads(tmp_path, "[filter]\nmin_tracked_keypoints = 26\n[rig]\nmin_parallax_deg = 0\n"
                           "full_parallax_deg = 0\n" + MAESTRO + "watchdog_s = 2.0\nramp_s = 0.1\n" + _channel()
                 + '[[outputs]]\nkind = "amass"\npath = "a.npz"\nmax_take_s = 0\n')
    assert cfg.outputs[0].watchdog_s == 2.0 and cfg.outputs[0].ramp_s == 0.1
    assert cfg.outputs[1].max_take_s == 0 and cfg.rig.min_parallax_deg == cfg.rig.full_parallax_deg == 0
    # equal parallax limits other than 0 are fine too (a hard cut at that angle)
    _loads(tmp_path, "[rig]\nmin_parallax_deg = 5\nfull_parallax_deg = 5\n")


@pytest.mark.parametrize("chan,what", [
    (_channel(lo=1500.0, hi=1500.0), "below max"),  # a channel that cannot move
    (_channel(extra="angle = \"axis\"\naxis = [0.0, 0.0, 0.0]\n"), "axis"),  # no direction
    (_channel(unit="deg", lo=10.0, hi=170.0), "unit"),  # a Maestro takes pulse widths (us)
])
def test_a_channel_that_cannot_work_is_refused_without_the_driver(chan, what):
    """Refused by the schema itself (also where the driver is not built: replay's own
    cameras, validate_dict without the files), naming the output's channel."""
    import tomllib

    with pytest.raises(ConfigError) as e:
        validate_dict(tomllib.loads(CAMERA + MAESTRO + chan), check_files=False)
    assert any(k.startswith("outputs[0]") and what in m for _f, _l, k, m in e.value.problems), e.value.problems


@pytest.mark.parametrize("text,what", [
    ('[[outputs]]\nkind = "maestro"\n' + _channel(), "needs a port"),
    ('[[outputs]]\nkind = "bvh"\n', "needs a path"),
    ('[[outputs]]\nkind = "dbc"\nport = "vcan0"\ninterface = "virtual"\n'
     + _channel(unit="deg", lo=-10.0, hi=10.0, extra='signal = "S0"\n'), "needs dbc"),
])
def test_an_output_without_what_its_kind_needs_is_refused(text, what):
    import tomllib

    with pytest.raises(ConfigError) as e:
        validate_dict(tomllib.loads(CAMERA + text), check_files=False)
    assert any(k == "outputs[0]" and what in m for _f, _l, k, m in e.value.problems), e.value.problems


def test_localhost_and_127_0_0_1_are_one_host_for_the_port_check(tmp_path):
    """Two listeners on one port clash when the hosts are the same: "localhost" is 127.0.0.1."""
    got = _problems(tmp_path, '[[outputs]]\nkind = "websocket"\nhost = "localhost"\ntcp_port = 18002\n'
                              '[[outputs]]\nkind = "websocket"\nname = "b"\nhost = "127.0.0.1"\ntcp_port = 18002\n')
    assert [k for k, _ in got] == ["outputs[1].tcp_port"]


def test_a_websocket_output_at_its_default_port_clashes_with_one_that_names_8479(tmp_path):
    """The websocket output's TCP port is 8479 by default (schema)."""
    got = _problems(tmp_path, '[[outputs]]\nkind = "websocket"\n'
                              '[[outputs]]\nkind = "websocket"\nname = "b"\ntcp_port = 8479\n')
    assert [k for k, _ in got] == ["outputs[1].tcp_port"]


def test_disabled_file_outputs_may_share_a_path(tmp_path):
    """Only two *enabled* file outputs on one path would fight over one take."""
    text = '[[outputs]]\nkind = "bvh"\nname = "{n}"\npath = "take.bvh"\nenabled = {e}\n'
    _loads(tmp_path, text.format(n="a", e="false") + text.format(n="b", e="true"))
    got = _problems(tmp_path, text.format(n="a", e="true") + text.format(n="b", e="true"))
    assert [k for k, _ in got] == ["outputs[1].path"]


# ------------------------------------------------------------------ mailboxes
def _in_thread(fn):
    """Run ``fn`` on a daemon thread; returns (thread, result list: [value] or [exception])."""
    out: list = []

    def run():
        try:
            out.append(fn())
        except BaseException as e:  # noqa: BLE001 - handed to the test
            out.append(e)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def test_a_lossless_put_on_a_full_slot_gives_up_after_its_timeout_and_keeps_the_unread_value():
    from mocapd.daemon.mailbox import KeyedMailbox, Mailbox

    mb = Mailbox("x", lossless=True)
    kb = KeyedMailbox("k", lossless=True)
    assert mb.put(1) and kb.put("a", 1)
    try:
        t1, r1 = _in_thread(lambda: mb.put(2, timeout=0.05))
        t2, r2 = _in_thread(lambda: kb.put("a", 2, timeout=0.05))
        t1.join(10)
        t2.join(10)
        assert r1 == [False] and r2 == [False]  # (a put that waits for ever never answers)
        assert mb.get(0) == 1 and kb.get_all(0) == {"a": 1} and mb.drops == 0 and kb.drops == {}
    finally:
        mb.close()
        kb.close()


def test_a_value_put_before_close_is_still_delivered_and_only_then_drained():
    """close(): ``get`` drains then returns empty; ``drained`` = closed *and* empty, so a stage
    that stops on it never loses the last frame of a file."""
    from mocapd.daemon.mailbox import Mailbox

    mb = Mailbox("x")
    mb.put(7)
    mb.close()
    assert not mb.drained
    assert mb.get(0) == 7
    assert mb.drained and mb.get(0) is None


def test_a_lossless_put_waiting_for_room_raises_closed_when_the_mailbox_closes():
    from mocapd.daemon.mailbox import Closed, Mailbox

    mb = Mailbox("x", lossless=True)
    mb.put(1)
    t, r = _in_thread(lambda: mb.put(2))
    try:
        assert not wait_until(lambda: not t.is_alive(), 0.1)  # waiting for room
    finally:
        mb.close()
    t.join(10)
    assert len(r) == 1 and isinstance(r[0], Closed)
    assert mb.get(0) == 1 and mb.get(0) is None  # the waiting value was not slipped in


# ------------------------------------------------------------------ locks
def test_an_exclusive_lock_refuses_a_second_holder_at_once_and_is_free_after_the_block(tmp_path):
    from mocapd.daemon.locks import exclusive_lock

    path = tmp_path / "worker.lock"

    class Busy(Exception):
        pass

    with exclusive_lock(path, Busy):
        t, r = _in_thread(lambda: exclusive_lock(path, Busy).__enter__())
        t.join(10)
        assert not t.is_alive() and len(r) == 1 and isinstance(r[0], Busy)  # at once, not waiting
    with exclusive_lock(path, Busy):  # released: the next holder gets it
        pass


# ------------------------------------------------------------------ metrics
def _samples(registry) -> dict[tuple, float]:
    """{(sample name, sorted labels): value} of one scrape of ``registry``."""
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(generate_latest(registry).decode()) for s in fam.samples}


def test_a_latency_window_keeps_the_last_samples_and_their_percentiles():
    from mocapd.daemon.metrics import LatencyWindow

    w = LatencyWindow(size=4)
    for k in range(1, 7):
        w.add(0.001 * k)
    assert w.count == 6 and sorted(w.values() * 1e3) == pytest.approx([3, 4, 5, 6])
    # linear percentiles of 3, 4, 5, 6 ms: p50 between 4 and 5, p99 at 2.97 of 3 steps
    assert w.percentiles_ms() == pytest.approx({"p50": 4.5, "p99": 5.97})


def test_a_rate_meter_counts_intervals_per_second():
    from mocapd.daemon.metrics import RateMeter

    r = RateMeter(window_s=2.0)
    for i in range(11):  # 11 events 0.1 s apart: 10 intervals in 1 s
        r.tick(now=10.0 + 0.1 * i)
    assert r.rate(now=11.0) == pytest.approx(10.0) and r.total == 11
    assert r.rate(now=13.5) == 0.0  # all older than the window


def test_counters_and_histograms_add_up_over_two_reloads():
    """Each reload hands the new pipeline's metrics the old one's (carry_over): after two
    reloads the counters are the sums of all three pipelines, and the histograms kept the
    first pipeline's observations."""
    from mocapd.daemon.metrics import PipelineMetrics

    def stats(published, frames):
        return lambda: {"published": published, "cameras": {"cam0": {"frames": frames}}}

    m1 = PipelineMetrics(stats(5, 50))
    m1.e2e(0.01)
    m2 = PipelineMetrics(stats(3, 30))
    m2.carry_over(m1)
    m3 = PipelineMetrics(stats(2, 20))
    m3.carry_over(m2)
    m3.e2e(0.01)
    s = _samples(m3.registry)
    assert s[("mocapd_poses_published_total", ())] == 10
    assert s[("mocapd_camera_frames_total", (("camera", "cam0"),))] == 100
    assert s[("mocapd_e2e_latency_seconds_count", ())] == 2


def test_the_scrape_exports_swaps_per_camera_and_group_and_the_jumps():
    """An operator sees which view swaps which limbs (``stats()["swaps"]``, keyed
    "camera:group") and how many 3D keypoints the jump gate held out, carried over a reload."""
    from mocapd.daemon.metrics import PipelineMetrics

    m1 = PipelineMetrics(lambda: {"swaps": {"cam02:legs": 21, "cam02:arms": 24}, "jumps": 5})
    m2 = PipelineMetrics(lambda: {"swaps": {"cam02:legs": 1, "rig:a:face": 2}, "jumps": 1})
    m2.carry_over(m1)
    s = _samples(m2.registry)
    assert s[("mocapd_swaps_total", (("camera", "cam02"), ("group", "legs")))] == 22
    assert s[("mocapd_swaps_total", (("camera", "cam02"), ("group", "arms")))] == 24
    assert s[("mocapd_swaps_total", (("camera", "rig:a"), ("group", "face")))] == 2
    assert s[("mocapd_jumps_total", ())] == 6
    # and `mocapd status` says so (nothing when there were none)
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import format_status, parse_exposition

    def table(reg):
        return format_status(parse_exposition(generate_latest(reg).decode()))

    out = table(m2.registry)
    assert "swaps undone: cam02 arms 24, cam02 legs 22, rig:a face 2" in out and "jumps held out: 6 keypoints" in out
    quiet = table(PipelineMetrics(lambda: {}).registry)
    assert "swaps" not in quiet and "jumps" not in quiet


def test_the_scrape_exports_the_sets_each_cameras_view_was_aligned_to_the_sets_time():
    """Cameras without hardware sync: the sets each view was interpolated to its set's time in
    (``stats()["aligned"]``), per camera, carried over a reload, and a `mocapd status` line
    while any is non-zero."""
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    m1 = PipelineMetrics(lambda: {"aligned": {"cam02": 30}})
    m2 = PipelineMetrics(lambda: {"aligned": {"cam02": 5, "cam04": 12, "cam01": 0}})
    m2.carry_over(m1)
    s = _samples(m2.registry)
    assert s[("mocapd_views_aligned_total", (("camera", "cam02"),))] == 35
    assert s[("mocapd_views_aligned_total", (("camera", "cam04"),))] == 12

    def table(reg):
        return format_status(parse_exposition(generate_latest(reg).decode()))

    assert "views aligned to their set's time: cam02 35, cam04 12\n" in table(m2.registry) + "\n"
    assert "aligned" not in table(PipelineMetrics(lambda: {"aligned": {"cam01": 0}}).registry)


def test_the_scrape_exports_the_sets_whose_one_view_was_placed_on_its_rays():
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    m1 = PipelineMetrics(lambda: {"one_view": {"cam01": 7}})
    m2 = PipelineMetrics(lambda: {"one_view": {"cam01": 3, "cam02": 0}})
    m2.carry_over(m1)
    s = _samples(m2.registry)
    assert s[("mocapd_one_view_sets_total", (("camera", "cam01"),))] == 10
    text = format_status(parse_exposition(generate_latest(m2.registry).decode()))
    assert "one view on its rays (sets): cam01 10\n" in text + "\n"
    assert "rays" not in format_status(parse_exposition(generate_latest(
        PipelineMetrics(lambda: {"one_view": {"cam01": 0}}).registry).decode()))


def test_the_scrape_exports_the_sets_each_camera_followed_another_person():
    """Several people in view: the sets each view was left out of for following someone else
    than the rig's person (``stats()["other_person"]``), per camera, carried over a reload, and
    a line of `mocapd status` while any is non-zero."""
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    m1 = PipelineMetrics(lambda: {"other_person": {"cam01": 3, "cam03": 0}})
    m2 = PipelineMetrics(lambda: {"other_person": {"cam01": 1, "cam03": 9, "cam04": 0}})
    m2.carry_over(m1)
    s = _samples(m2.registry)
    assert s[("mocapd_other_person_total", (("camera", "cam01"),))] == 4
    assert s[("mocapd_other_person_total", (("camera", "cam03"),))] == 9
    assert s[("mocapd_other_person_total", (("camera", "cam04"),))] == 0

    def table(reg):
        return format_status(parse_exposition(generate_latest(reg).decode()))

    assert ("other person (sets left out; with one person in view the camera moved since its calibration: "
            "calibrate it again): cam01 4, cam03 9\n") in table(m2.registry) + "\n"
    assert "other person" not in table(PipelineMetrics(lambda: {"other_person": {"cam01": 0}}).registry)
    assert "other person" not in table(PipelineMetrics(lambda: {}).registry)


def test_the_scrape_exports_each_camera_counter_under_its_own_name_and_the_state_none():
    from mocapd.daemon.metrics import PipelineMetrics

    st = {"cameras": {"cam0": {"reconnects": 2, "failures": 7, "frames": 100, "up": False}},
          "tracking": {"state": None, "ratio": 0.0}}
    s = _samples(PipelineMetrics(lambda: st).registry)
    cam = (("camera", "cam0"),)
    assert s[("mocapd_camera_reconnects_total", cam)] == 2 and s[("mocapd_camera_failures_total", cam)] == 7
    assert s[("mocapd_camera_frames_total", cam)] == 100 and s[("mocapd_camera_up", cam)] == 0
    # before anyone is tracked the state is "none" (format_status and dashboards read it)
    assert s[("mocapd_tracking_state", (("state", "none"),))] == 1
    assert s[("mocapd_tracking_state", (("state", "tracking"),))] == 0


def test_status_estimates_percentiles_within_a_histogram_bucket():
    """``mocapd status`` reads quantiles from the cumulative buckets, linear within a bucket:
    10 fits of 15 ms all fall in the 10..20 ms bucket, so p50 = 10 + 0.5 * 10 = 15 ms and
    p99 = 10 + 0.99 * 10 = 19.9 ms."""
    from mocapd.daemon.metrics import MetricsServer, PipelineMetrics, format_status, scrape

    m = PipelineMetrics(lambda: {})
    for _ in range(10):
        m.stage("fitting", 0.015)
    srv = MetricsServer(m.registry, "127.0.0.1", 0)
    try:
        table = format_status(scrape(srv.url))
    finally:
        srv.close()
    (row,) = [ln.split() for ln in table.splitlines() if ln.startswith("fitting")]
    assert [float(v) for v in row[2:4]] == [15.0, 19.9] and row[4] == "10"


# ------------------------------------------------------------------ pipeline
MS = 1_000_000


def _replay(cfg, comp, n_timeout: float = 20.0) -> list:
    """A lossless (replay --fast) run of ``cfg`` to the end of its fake files; the results."""
    out: list = []
    pipe = Pipeline(cfg, comp, lossless=True, on_result=out.append)
    pipe.start()
    try:
        assert pipe.wait_done(n_timeout)
    finally:
        pipe.stop(3)
    return out


class _Confident(FakeDetector):
    """The fake person with only its first ``n`` keypoints confident (0.9), the rest 0."""

    n = 26

    def process(self, frame):
        kp = super().process(frame)
        conf = np.where(np.arange(26) < self.n, 0.9, 0.0)
        return dataclasses.replace(kp, conf=conf)


def test_a_keypoint_at_exactly_min_conf_is_kept_and_a_non_finite_world_point_is_not():
    """model.min_keypoint_conf: keypoints *below* it are dropped; a keypoint with any
    non-finite number (also in ``world_m``) gets confidence 0 and finite numbers."""
    from mocapd.daemon.pipeline import sanitize_keypoints
    from mocapd.fitting.types import Keypoints2p5D

    conf = np.full(26, 0.5)
    conf[0] = 0.3
    conf[1] = 0.29
    world = np.ones((26, 3))
    world[2, 1] = np.nan
    kp = sanitize_keypoints(Keypoints2p5D("c", 0, BASE_UV, np.zeros(26), conf, world_m=world), 0.3)
    assert kp.conf[0] == 0.3 and kp.conf[1] == 0.0 and kp.conf[2] == 0.0 and kp.conf[3] == 0.5
    assert np.isfinite(kp.world_m).all()


def test_the_recorder_queue_holds_32_frames_and_small_records_apart():
    """docs/architecture.md: the recorder holds 32 frames and 2048 small records; live, what
    does not fit is dropped and counted, and frames never crowd out keypoints and poses."""
    from mocapd.daemon.pipeline import _RecorderThread

    class Stuck:
        def __init__(self):
            self.inside, self.go, self.calls, self.closed = threading.Event(), threading.Event(), [], False

        def write_frame(self, i):
            self.calls.append(("frame", i))
            self.inside.set()
            self.go.wait(10)

        def write_pose(self, i):
            self.calls.append(("pose", i))

        def close(self):
            self.closed = True

    rec = Stuck()
    rt = _RecorderThread(rec, lossless=False)
    try:
        rt.put("write_frame", 0)
        assert rec.inside.wait(10)  # the recorder thread is writing frame 0: the queue is empty
        for i in range(1, 41):
            rt.put("write_frame", i)  # 32 wait in the queue, 8 are dropped
        for i in range(100):
            rt.put("write_pose", i)  # room of their own
        assert rt.drops == 8
    finally:
        rec.go.set()
        assert rt.close(10)
    assert [i for k, i in rec.calls if k == "frame"] == list(range(33))
    assert [i for k, i in rec.calls if k == "pose"] == list(range(100)) and rec.closed


@pytest.mark.parametrize("n_confident", [8, 7])
def test_exactly_min_tracked_keypoints_is_a_person_and_one_fewer_is_none(n_confident):
    """filter.min_tracked_keypoints (8): *fewer* confident keypoints count as no pose (and no
    3D keypoints go on); exactly 8 is a pose."""
    det = type("Det", (_Confident,), {"n": n_confident})
    comp = make_components(FakeRig(fps=50, n_frames=10, file_time=True), [FakeSink(queue_len=100)])
    comp.make_detector = det
    res = _replay(config(1, filter={"min_tracked_keypoints": 8}), comp)
    assert len(res) == 10
    if n_confident == 8:
        assert all(r.pose is not None and r.kp3d is not None for r in res)
    else:
        assert all(r.pose is None and r.kp3d is None for r in res)


def test_a_non_finite_pose_from_the_fitter_is_never_published():
    class NaNFitter(FakeFitter):
        def fit(self, kp, cameras=None):
            p = super().fit(kp, cameras)
            return dataclasses.replace(p, trans_m=np.full(3, np.nan)) if kp.seq % 2 else p

    sink = FakeSink(queue_len=100)
    res = _replay(config(1), make_components(FakeRig(fps=50, n_frames=10, file_time=True), [sink], NaNFitter()))
    assert len(res) == 10
    assert [r.pose is not None for r in res] == [r.seq % 2 == 0 for r in res]
    assert sink.submitted == 5 and all(np.isfinite(p.trans_m).all() for p in sink.received)


def test_non_finite_3d_keypoints_never_reach_the_fitter():
    """A lifting that cannot fix the depth (NaN at confident keypoints) gives no 3D keypoints
    for that set: nothing non-finite is fitted."""
    def lift(kp, camera, **kw):
        k3 = fake_lift(kp, camera, **kw)
        return dataclasses.replace(k3, xyz_m=np.full_like(k3.xyz_m, np.nan)) if kp.seq % 2 else k3

    fitter = FakeFitter()
    comp = dataclasses.replace(make_components(FakeRig(fps=50, n_frames=10, file_time=True),
                                               [FakeSink(queue_len=100)], fitter), lift=lift)
    res = _replay(config(1), comp)
    assert [r.kp3d is None for r in res] == [r.seq % 2 == 0 for r in res]  # (frames from 0, sets from 1)
    assert len(fitter.fits) == 5 and all(np.isfinite(r.kp3d.xyz_m).all() for r in res if r.kp3d is not None)


def test_a_frame_not_newer_than_the_last_one_is_dropped():
    """A driver must never go back in time: a frame stamped before (or at) the last one of its
    camera is dropped, so every stage sees increasing timestamps."""
    stamps = {0: 0, 1: 20, 2: 40, 3: 30, 4: 40, 5: 100}  # ms: back once, then equal once

    class Rig(FakeRig):
        def open_camera(self, cfg, model=None):
            cam = super().open_camera(cfg, model)
            read = cam.read

            def jittery(timeout):
                f = read(timeout)
                return None if f is None else dataclasses.replace(f, timestamp_ns=stamps[f.seq] * MS)

            cam.read = jittery
            return cam

    res = _replay(config(1), make_components(Rig(fps=50, n_frames=6, file_time=True), [FakeSink(queue_len=100)]))
    assert [r.timestamp_ns // MS for r in res] == [0, 20, 40, 100]


def test_the_fit_mailbox_drops_are_reported_as_fit_drops():
    """A fitter slower than the cameras: stale sets are dropped before the fit, and
    ``stats()["drops"]["fit"]`` (mocapd_drops_total{where="fit"}) says so."""
    pipe = Pipeline(config(1), make_components(FakeRig(fps=100), [FakeSink()], FakeFitter(delay_s=0.05)))
    pipe.start()
    try:
        assert wait_until(lambda: pipe.stats()["drops"]["fit"] > 0, 20)
    finally:
        pipe.stop(3)


def _swap_spy():
    calls = []

    def swaps(cams, uv, conf, groups, prior=None):
        calls.append(prior)
        return uv, conf, np.zeros((len(cams), len(groups)), bool)

    return calls, swaps


def test_two_views_are_checked_for_left_right_swaps_with_the_previous_set_as_prior():
    """With two views only where the body just was can name the view whose labels are wrong
    (docs): every set is checked, from the second on with the previous set's keypoints."""
    calls, swaps = _swap_spy()
    fitter = FakeFitter()
    comp = make_components(FakeRig(fps=50, n_frames=10, file_time=True), [FakeSink(queue_len=100)], fitter,
                           calibration_for(["cam0", "cam1"]))
    comp.correct_swaps = swaps
    res = _replay(config(2, calibrated=True, filter={"max_jump_m": 0}), comp)
    assert len(res) == 10 and all(f == ("world", ("cam0", "cam1")) for f in fitter.fits)
    assert len(calls) == 10 and calls[0] is None
    assert all(p is not None and p.shape == (26, 3) and np.isfinite(p).all() for p in calls[1:])


@pytest.mark.parametrize("fps,prior_on_second", [(10.0, True), (5.0, False)])
def test_the_swap_prior_is_the_previous_set_when_at_most_100_ms_old(fps, prior_on_second):
    """SWAP_PRIOR_MAX_NS: the previous frame set's fused keypoints are passed to correct_swaps
    when they are at most 100 ms old: at 10 fps (exactly 100 ms apart) they are, at 5 fps not."""
    calls, swaps = _swap_spy()
    names = ["cam0", "cam1", "cam2"]
    comp = make_components(FakeRig(fps=fps, n_frames=3, file_time=True), [FakeSink(queue_len=100)], FakeFitter(),
                           calibration_for(names))
    comp.correct_swaps = swaps
    _replay(config(3, calibrated=True, filter={"max_jump_m": 0}), comp)
    assert len(calls) == 3 and calls[0] is None
    assert all((p is not None) == prior_on_second for p in calls[1:])
    if prior_on_second:
        assert calls[1].shape == (26, 3) and np.isfinite(calls[1]).all()


def test_a_set_lifted_from_one_view_is_no_swap_prior():
    """Only triangulated sets (two or more views) become the prior, not one view lifted:
    at 10 fps, set 2 has one view (lifted), so set 3's prior would be set 1's, 200 ms old:
    none."""
    calls, swaps = _swap_spy()
    names = ["cam0", "cam1", "cam2"]
    rig = FakeRig(fps=10.0, n_frames=3, file_time=True,
                  meta_fn=lambda cam, seq: {"none": seq == 1 and cam != "cam0"})
    comp = make_components(rig, [FakeSink(queue_len=100)], FakeFitter(), calibration_for(names))
    comp.correct_swaps = swaps
    res = _replay(config(3, calibrated=True, filter={"max_jump_m": 0}), comp)
    assert [r.kp3d.cameras for r in res] == [tuple(names), ("cam0",), tuple(names)]
    assert calls == [None, None]


def test_without_triangulation_the_view_with_most_confident_keypoints_is_lifted():
    class Det(_Confident):
        def process(self, frame):
            self.n = 10 if frame.camera == "cam0" else 26
            return super().process(frame)

    fitter = FakeFitter()
    comp = make_components(FakeRig(fps=50, n_frames=5, file_time=True), [FakeSink(queue_len=100)], fitter)
    comp.make_detector = Det
    _replay(config(2), comp)
    assert len(fitter.fits) == 5 and all(f == ("camera:cam1", ("cam1",)) for f in fitter.fits)


def test_a_lossless_camera_never_runs_more_than_200_ms_ahead_of_the_others():
    """replay --fast with several files: a source that could read faster waits for the others
    (Pipeline.SKEW_LIMIT_NS), so its frames do not pile up in the grouper; at 100 fps with the
    other camera held at its first frame (t = 0), the first may read its frames up to t = 200 ms
    and the one after (21 + 1), never more."""
    hold = threading.Event()

    class Rig(FakeRig):
        def open_camera(self, cfg, model=None):
            cam = super().open_camera(cfg, model)
            read = cam.read

            def slow(timeout):
                if cfg.name == "cam1" and cam.seq == 1:
                    hold.wait(20)
                return read(timeout)

            cam.read = slow
            return cam

    comp = make_components(Rig(fps=100, n_frames=60, file_time=True), [FakeSink(queue_len=100)], FakeFitter(),
                           calibration_for(["cam0", "cam1"]))
    out: list = []
    pipe = Pipeline(config(2, calibrated=True), comp, lossless=True, on_result=out.append)
    pipe.start()
    try:
        assert not wait_until(lambda: pipe.workers["cam0"].frames > 22, 1.0)
        assert pipe.workers["cam0"].frames >= 1
        hold.set()
        assert pipe.wait_done(20)
    finally:
        hold.set()
        pipe.stop(3)
    assert len(out) == 60


def test_a_keypoint_held_out_by_the_jump_gate_is_counted():
    """filter.max_jump_m (0.3 m) / max_speed_mps (6 m/s): at 50 fps a keypoint 1 m away from
    where it was one frame before (max(0.3, 6 x 0.02) = 0.3 m allowed) is held out of that
    frame (confidence 0) and counted in stats()["jumps"]; back where it was, it is accepted."""
    def lift(kp, camera, **kw):
        k3 = fake_lift(kp, camera, **kw)
        if kp.seq == 3:
            xyz = k3.xyz_m.copy()
            xyz[0, 0] += 1.0
            k3 = dataclasses.replace(k3, xyz_m=xyz)
        return k3

    out: list = []
    comp = dataclasses.replace(make_components(FakeRig(fps=50, n_frames=8, file_time=True),
                                               [FakeSink(queue_len=100)]), lift=lift)
    pipe = Pipeline(config(1, filter={"enabled": False}), comp, lossless=True, on_result=out.append)
    pipe.start()
    try:
        assert pipe.wait_done(20)
    finally:
        pipe.stop(3)
    assert pipe.stats()["jumps"] == 1
    assert [r.kp3d.conf[0] == 0 for r in out] == [r.seq == 4 for r in out]  # (frame 3 is set 4)


class _Fanout:
    """A fan-out whose sinks keep the e-stop latched (an e-stop input still active)."""

    def __init__(self, sinks):
        self.stops = 0

    def start(self):
        pass

    def publish(self, pose):
        pass

    def estop(self, latched=True, reason="estop"):
        pass

    def clear_estop(self):
        return False

    def stop(self, timeout=2.0):
        self.stops += 1


def test_a_clear_the_sinks_refuse_leaves_the_pipeline_latched_and_a_second_stop_does_nothing():
    comp = make_components(FakeRig(fps=50, n_frames=3, file_time=True))
    comp.make_fanout = _Fanout
    pipe = Pipeline(config(1), comp)
    pipe.start()
    try:
        pipe.estop()
        assert pipe.clear_estop() is False and pipe.estopped
    finally:
        assert pipe.stop(3)
    assert pipe.stop(3) and pipe._fanout.stops == 1  # the sinks went to their safe state once


# ------------------------------------------------------------------ control socket
@pytest.mark.parametrize("env,want", [
    ({"MOCAPD_RUNTIME_DIR": "/a", "RUNTIME_DIRECTORY": "/b", "XDG_RUNTIME_DIR": "/c"}, "/a"),
    ({"RUNTIME_DIRECTORY": "/b:/b2", "XDG_RUNTIME_DIR": "/c"}, "/b"),  # systemd lists several
    ({"XDG_RUNTIME_DIR": "/c"}, "/c/mocapd"),
    ({}, f"/tmp/mocapd-{os.getuid()}"),
])
def test_the_runtime_folder_follows_the_documented_order(monkeypatch, env, want):
    from mocapd.daemon.control import runtime_dir, socket_path

    for var in ("MOCAPD_RUNTIME_DIR", "RUNTIME_DIRECTORY", "XDG_RUNTIME_DIR"):
        monkeypatch.delenv(var, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert runtime_dir() == Path(want) and socket_path() == Path(want) / "control.sock"


# ------------------------------------------------------------------ replay
def _row(seq: int, t_ms: int):
    from mocapd.daemon.pipeline import FrameResult

    return FrameResult(seq, t_ms * MS, {}, None, None, None, {}, None)


def test_the_pose_files_frame_rate_is_the_streams_even_with_a_dropped_frame():
    """mocap_framerate of POSES.npz: frames 40 ms apart are 25 fps, also when a realtime replay
    dropped one of them (one 80 ms step); rows without a pose carry the 10 zero betas."""
    from mocapd.daemon.replay import results_to_arrays

    assert float(results_to_arrays([_row(i + 1, 40 * i) for i in range(5)], ["cam0"])["mocap_framerate"]) == 25.0
    a = results_to_arrays([_row(i + 1, t) for i, t in enumerate((0, 40, 80, 160, 200))], ["cam0"])
    assert float(a["mocap_framerate"]) == 25.0
    assert a["betas"].shape == (10,) and not a["betas"].any()
    assert list(a["tracking"]) == ["none"] * 5 and np.isnan(a["poses"]).all()


def test_replay_names_must_be_unique_and_outputs_must_not_be_inputs(tmp_path):
    from mocapd.daemon.replay import check_output_path, replay_config

    vids = [tmp_path / "a.mp4", tmp_path / "b.mp4"]
    for v in vids:
        v.write_bytes(b"")
    with pytest.raises(ConfigError, match="--names"):
        replay_config(vids, names=["x", "x"])
    with pytest.raises(ConfigError, match="one of the inputs"):
        check_output_path(tmp_path / "a.mp4", "--out-poses", [str(v) for v in vids])


def test_a_replay_records_only_where_asked_and_plays_without_the_configs_rig(tmp_path):
    """replay_config: the base config's [recording] never records a replay (--out-recording
    does), and the rig calibration is replay's to choose (--calib, the MCAP's, the config's)."""
    from mocapd.daemon.replay import replay_config

    (tmp_path / "a.mp4").write_bytes(b"")
    (tmp_path / "calib.toml").write_text("")
    base = validate_dict({"recording": {"enabled": True, "dir": str(tmp_path)}, "rig": {"calibration": "calib.toml"},
                          "metrics": {"enabled": False}, "preview": {"enabled": False}}, check_files=False)
    cfg = replay_config([tmp_path / "a.mp4"], base)
    assert not cfg.recording.enabled and cfg.rig.calibration is None
    assert [(c.name, c.kind, c.realtime) for c in cfg.cameras] == [("a", "video", False)]
    assert replay_config([tmp_path / "a.mp4"], base, realtime=True).cameras[0].realtime


def test_a_recording_replays_fast_unless_asked_for_realtime(tmp_path, monkeypatch):
    from mocapd.daemon import replay

    monkeypatch.setattr(replay, "mcap_cameras", lambda p: ["cam0", "cam1"])  # (its /<camera>/image topics)
    (tmp_path / "r.mcap").write_bytes(b"")
    for realtime in (False, True):
        cams = replay.replay_config([tmp_path / "r.mcap"], realtime=realtime).cameras
        assert [(c.name, c.kind, c.topic, c.realtime) for c in cams] == [
            ("cam0", "mcap", "/cam0/image", realtime), ("cam1", "mcap", "/cam1/image", realtime)]


def test_the_replay_summary_names_the_swaps_undone_and_the_jumps_held_out():
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def rows(stats):
        return dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0", "cam1"], 3.0, stats, {})))

    got = rows({"swaps": {"cam1:legs": 21, "cam1:arms": 4, "cam0:face": 0}, "jumps": 7,
                "other_person": {"cam1": 21, "cam0": 0}, "aligned": {"cam1": 40, "cam0": 0},
                "one_view": {"cam0": 9, "cam1": 0}})
    assert got["swaps undone"] == "cam1 arms 4, cam1 legs 21" and got["jumps held out"] == "7 keypoint(s)"
    # (a camera knocked by less than a picture cut is left out the same way: the row says so)
    assert got["other person"] == ("cam1 21 set(s) left out (not on the person the other views agree on: following "
                                   "someone else, or the camera moved since its calibration: with one person in "
                                   "view, calibrate it again)")
    assert got["views aligned"] == "cam1 40 set(s) interpolated to the set's time"
    assert got["one view on its rays"] == "cam0 9 set(s) placed at the last triangulated set's depth"
    quiet = rows({"swaps": {"cam0:face": 0}, "jumps": 0, "other_person": {"cam0": 0}, "aligned": {"cam0": 0}})
    assert not {"swaps undone", "jumps held out", "other person", "views aligned", "one view on its rays"} & set(quiet)


def test_the_replay_summary_names_a_camera_still_held_out_after_a_cut():
    """The demo's cam02 re-aimed at frame 50 (turned 10 degrees, zoomed, shifted): held out of
    the fusion for its last 50 sets, yet the summary said only "picture cuts cam02 1", not that
    it never came back nor what to do; `mocapd status` said both."""
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def rows(stats):
        return dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0", "cam1"], 3.0, stats, {})))

    held = {"cam02": {"reason": "a cut", "sets": 50, "picture_similarity": 0.41, "disagreement_px": None,
                      "judged_sets": 0, "of": 10, "held_s": 0.83}}
    got = rows({"cameras": {"cam02": {"cuts": 1}}, "held_out": held, "held_rejoins": 0})
    assert got["picture cuts"] == "cam02 1"
    assert got["held out at the end"] == ("cam02 50 set(s) out of the fusion after a cut in its pictures, not back: "
                                          "the camera may have moved since its calibration; if it did, calibrate "
                                          "it again (mocapd calibrate extrinsics)")
    assert "held out, rejoined" not in got
    back = rows({"cameras": {"cam02": {"cuts": 1}}, "held_out": {}, "held_rejoins": 1})
    assert "held out at the end" not in back and back["held out, rejoined"].startswith("1 time(s)")


def test_the_replay_summary_names_a_sinks_last_error():
    """A sink that failed (the demo's WebSocket port held by a running daemon: it never served)
    showed only "errors 5" in the summary; the reason was in a log line scrolled away."""
    from mocapd.daemon.replay import ReplayRun, summary_rows

    err = "websocket 127.0.0.1:8479: [Errno 98] address already in use"
    sinks = {"websocket": {"submitted": 10, "drops": 6, "errors": 5, "clients": 0, "last_error": err},
             "vmc": {"submitted": 10, "drops": 0, "errors": 0, "last_error": ""}}
    got = dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0"], 3.0, {"sinks": sinks}, {})))
    assert got["sink websocket"] == f"submitted 10, drops 6, errors 5, clients 0; last error: {err}"
    assert got["sink vmc"] == "submitted 10, drops 0, errors 0"
    # what a device reported of a part of the rig the link went on without (no error of the sink's)
    hw = "Dynamixel id 2: hardware error (overheating)"
    sinks = {"arm": {"submitted": 10, "errors": 0, "device_faults": 2, "device_fault": hw},
             "head": {"submitted": 10, "errors": 0, "device_faults": 1, "device_fault": ""},
             "legs": {"submitted": 10, "errors": 0, "device_faults": 0, "device_fault": ""}}
    got = dict(summary_rows(ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam0"], 3.0, {"sinks": sinks}, {})))
    assert got["sink arm"] == f"submitted 10, errors 0; device faults 2, at the end: {hw}"
    assert got["sink head"] == "submitted 10, errors 0; device faults 1, none at the end"
    assert got["sink legs"] == "submitted 10, errors 0"


def test_a_realtime_replay_below_0_9_of_the_recorded_speed_says_it_fell_behind():
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def rows(rec_s, span_s):
        run = ReplayRun([_row(i + 1, 0) for i in range(10)], ["cam0"], 3.0, {}, {},
                        extra={"lossless": False, "result_span_s": span_s, "recorded_span_s": rec_s, "startup_s": 0.5})
        return dict(summary_rows(run))["playback"]

    assert "behind the recorded timing" in rows(1.6, 2.0)  # 0.80x
    assert "behind" not in rows(1.9, 2.0)  # 0.95x
    assert "rough" not in rows(1.9, 2.0)


def test_a_realtime_replay_with_few_frame_sets_calls_its_playback_speed_rough():
    """Two sets of a 20-frame take said "5.08x the recorded speed": the first set's start-up
    lag was most of the span between them. Under 10 sets the figure is said to be rough."""
    from mocapd.daemon.replay import ReplayRun, summary_rows

    def row(n):
        run = ReplayRun([_row(i + 1, 0) for i in range(n)], ["cam0"], 3.0, {}, {},
                        extra={"lossless": False, "result_span_s": 0.05, "recorded_span_s": 0.27, "startup_s": 0.5})
        return dict(summary_rows(run))["playback"]

    assert row(2).endswith("; from 2 frame sets only: a rough figure")
    assert "rough" not in row(10)


def test_replay_refuses_fewer_than_one_frame_before_it_starts():
    from mocapd.daemon.replay import run_replay

    opened = []
    comp = make_components(FakeRig(n_frames=5, file_time=True))
    comp.open_camera = lambda *a, **k: opened.append(a)
    with pytest.raises(ConfigError, match="at least 1"):
        run_replay(config(1), max_frames=0, components=comp)
    assert opened == []


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to make a link another user owns")
def test_a_runtime_folder_behind_another_users_symbolic_link_is_refused(tmp_path):
    """Whoever owns the link can point it elsewhere at any time: the folder is not to be
    trusted even when what it points to now is ours and 0700."""
    from mocapd.daemon.control import UnsafeRuntimeDir, check_runtime_dir

    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    link = tmp_path / "run"
    link.symlink_to(real)
    check_runtime_dir(real)
    check_runtime_dir(link)  # our own link is fine
    os.lchown(link, 65534, 65534)
    with pytest.raises(UnsafeRuntimeDir, match="symbolic link owned by"):
        check_runtime_dir(link)


# ------------------------------------------------------------------ refine queue
def test_a_job_run_by_a_live_worker_of_another_user_is_running_not_stopped(monkeypatch, tmp_path):
    """os.kill(pid, 0) on another user's live process fails with EPERM: that worker is alive,
    so its job is "running" (not "stopped", which tells the user the next worker resumes it)."""
    from mocapd.daemon import refine_queue as rq

    def kill(pid, sig):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rq.os, "kill", kill)
    job = rq.Job("j1", "/x.mcap", "running", 0.0, {}, tmp_path / "running" / "j1.json")
    assert rq.job_state({"state": "running", "job": "j1", "pid": 4242}, job) == "running"


def test_the_worker_never_lowers_a_niceness_that_is_already_higher():
    """lower_priority(nice) raises the niceness to *at least* ``nice``: a worker started at 15
    stays at 15 (root could otherwise raise its priority above the one it was given)."""
    import subprocess

    code = ("import os\nfrom mocapd.daemon.refine_queue import lower_priority\n"
            "os.nice(15 - os.nice(0))\nprint(lower_priority(10), os.nice(0))\n"
            "print(lower_priority(18), os.nice(0))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == ["15", "15", "18", "18"]


def _mcap_stub(path: Path) -> Path:
    from mocapd.drivers.recording import MAGIC

    path.write_bytes(MAGIC)  # what submit tells a recording by
    return path


def test_a_job_input_is_stored_absolute(tmp_path, monkeypatch):
    """RefineQueue.submit: "The input path is stored absolute" (the worker runs elsewhere)."""
    from mocapd.daemon.refine_queue import RefineQueue

    monkeypatch.chdir(tmp_path)
    _mcap_stub(tmp_path / "take.mcap")
    job = RefineQueue(tmp_path / "q").submit("take.mcap")
    assert job.input == str(tmp_path / "take.mcap")
    assert RefineQueue(tmp_path / "q").jobs("pending")[0].input == str(tmp_path / "take.mcap")


def test_ctrl_c_during_a_job_is_not_counted_as_a_worker_death(tmp_path):
    """A job the worker *died* on MAX_ATTEMPTS times is failed; a Ctrl-C is not the job's
    fault: after more Ctrl-Cs than that the job still runs (and finishes)."""
    from mocapd.daemon.config import RefineConfig
    from mocapd.daemon.refine_queue import MAX_ATTEMPTS, RefineQueue, RefineWorker

    class Backend:
        interrupt = True

        def run(self, job, out_dir, progress, should_stop=None):
            if self.interrupt:
                raise KeyboardInterrupt
            return {"finished": True, "report": {}, "files": []}

    q = RefineQueue(tmp_path / "q")
    q.submit(_mcap_stub(tmp_path / "take.mcap"))
    job = q.claim()
    backend = Backend()
    w = RefineWorker(RefineConfig(), q, backend)
    for _ in range(MAX_ATTEMPTS + 1):
        with pytest.raises(KeyboardInterrupt):
            w.run_one(job)
    backend.interrupt = False
    assert w.run_one(job).state == "done"


def test_a_worker_on_another_host_is_not_declared_dead(tmp_path):
    """A queue on a shared file system: a pid from another host says nothing about this one's
    processes, so the status must not say the worker died (nor its job "stopped")."""
    from mocapd.daemon.refine_queue import Job, RefineQueue, job_state, status_lines

    q = RefineQueue(tmp_path / "q")
    q.write_status(state="running", job="j1", pid=2**22 + 12345, host="elsewhere.invalid", step=3, total=10)
    st = q.read_status()
    assert "not running" not in status_lines(tmp_path / "q")[0]
    assert job_state(st, Job("j1", "/x.mcap", "running", 0.0, {}, tmp_path)) == "running"


def test_a_calibration_with_other_camera_names_is_matched_by_order():
    """Pose2Sim names its cameras cam01, cam02 ...: when none of the configured names is in the
    calibration but it has as many cameras, they are matched in order (so the rig still
    triangulates)."""
    calib = calibration_for(["cam01", "cam02"])
    pipe = Pipeline(config(2, calibrated=True), make_components(FakeRig(), calibration=calib))
    assert list(pipe.calibration) == ["cam0", "cam1"] and pipe.multiview
    p = np.array([[0.1, 0.2, 3.0]])
    for mine, theirs in (("cam0", "cam01"), ("cam1", "cam02")):
        np.testing.assert_allclose(pipe.calibration[mine].cam_to_world(p), calib[theirs].cam_to_world(p))


def _replay_args(*argv):
    import argparse

    from mocapd.daemon.replay import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_replay_refuses_an_output_file_that_another_writer_writes_before_it_starts(tmp_path, monkeypatch):
    """--out-poses / --out-recording must not be one file, nor the file of an enabled bvh or
    amass output of the config (the last writer would replace the other's take)."""
    from mocapd.daemon import replay

    monkeypatch.chdir(tmp_path)
    (tmp_path / "a.mp4").write_bytes(b"")
    (tmp_path / "c.toml").write_text('[[outputs]]\nkind = "bvh"\npath = "take.bvh"\n')
    monkeypatch.setattr(replay, "run_replay", lambda *a, **k: pytest.fail("the replay started"))
    with pytest.raises(ConfigError, match="same file"):
        replay.main(_replay_args("a.mp4", "--out-poses", "p.npz", "--out-recording", "p.npz"))
    with pytest.raises(ConfigError, match=r"outputs\[0\]"):
        replay.main(_replay_args("a.mp4", "-c", "c.toml", "--out-poses", "take.bvh"))


def test_a_realtime_max_frames_cuts_the_sinks_at_the_nth_collected_set():
    """--realtime --max-frames 3: the live pipeline drops sets (numbers with gaps); the run
    ends with the 3rd result collected, and the sinks and recording get nothing of a later set."""
    from mocapd.daemon.replay import _SetBudget

    b = _SetBudget(3, lossless=False)
    assert b.admit(100)  # not known yet which set is the last
    assert [b.take(s) for s in (2, 5, 9)] == [True, True, True] and b.full
    assert not b.take(11) and not b.admit(10) and b.admit(9)


def test_replay_outputs_must_not_be_its_config_or_calibration(tmp_path, capsys):
    """--out-poses / --out-recording naming the -c config or the --calib file overwrote it
    (only the recordings and videos counted as inputs)."""
    from mocapd.daemon.cli import main as cli_main

    (tmp_path / "a.mp4").write_bytes(b"")
    cfg, calib = tmp_path / "c.toml", tmp_path / "calib.toml"
    cfg.write_text("[fitting]\niters = 1\n")
    calib.write_text("")
    for flag, target in (("--out-poses", cfg), ("--out-poses", calib), ("--out-recording", cfg)):
        outs = ["--out-poses", str(target)] if flag == "--out-poses" else ["--out-poses", str(tmp_path / "p.npz"),
                                                                           flag, str(target)]
        assert cli_main(["replay", str(tmp_path / "a.mp4"), "-c", str(cfg), "--calib", str(calib), *outs]) == 2
        assert f"{flag} {target}: is one of the inputs" in capsys.readouterr().err
    assert cfg.read_text() == "[fitting]\niters = 1\n" and calib.read_text() == ""


def test_the_replay_summary_counts_the_frames_a_time_offset_put_before_the_rigs_start():
    from mocapd.daemon.replay import ReplayRun, summary_rows

    run = ReplayRun([_row(i + 1, 0) for i in range(3)], ["cam01", "cam03"], 3.0, {}, {},
                    extra={"before_start": {"cam03": 3}})
    got = dict(summary_rows(run))
    assert got["cam03 before start"].startswith("3 frame(s) before the rig's time 0 skipped")
    assert "cam01 before start" not in got


def test_the_scrape_exports_each_cameras_person_detector_runs_and_losses():
    """A view's person detector runs (each costs about a tracked frame) and the times it lost its
    person, per camera, from the camera's stats, carried over a reload, on `mocapd status`'s
    camera line while any is non-zero."""
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    def stats(det, lost):
        return {"cameras": {"cam01": {"up": True, "person_detections": det, "person_losses": lost},
                            "cam02": {"up": True}}}

    m1 = PipelineMetrics(lambda: stats(4, 1))
    m2 = PipelineMetrics(lambda: stats(9, 2))
    m2.carry_over(m1)
    s = _samples(m2.registry)
    assert s[("mocapd_person_detections_total", (("camera", "cam01"),))] == 13
    assert s[("mocapd_person_losses_total", (("camera", "cam01"),))] == 3
    lines = format_status(parse_exposition(generate_latest(m2.registry).decode())).splitlines()
    assert "camera cam01: up, reconnects 0, person lost 3, detector runs 13" in lines
    assert "camera cam02: up, reconnects 0" in lines


def test_mocapd_status_says_why_a_camera_or_a_sink_is_down():
    """"camera cam0: DOWN" and "sink arm: connected 0, errors 22" said nothing of why: the
    reason was only in the log (a webcam's first open warning; its repeats at debug). The
    camera's last open/read fault (else its driver's) and the sink's last error are exported
    while it is down, and `mocapd status` prints them."""
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    stats = {"cameras": {"cam0": {"up": False, "down_reason": "cannot open: /dev/video0: no such device"},
                         "cam1": {"up": False}, "cam2": {"up": True, "down_reason": None}},
             "sinks": {"arm": {"connected": False, "errors": 3, "last_error": "DeviceNotAvailable: /dev/ttyACM0: "
                               "Permission denied"},
                       "head": {"connected": True, "errors": 1, "last_error": "DeviceIOError: old"},
                       "vmc": {"errors": 0, "last_error": ""}}}
    text = generate_latest(PipelineMetrics(lambda: stats).registry).decode()
    lines = format_status(parse_exposition(text)).splitlines()
    assert "camera cam0: DOWN (cannot open: /dev/video0: no such device), reconnects 0" in lines
    assert "camera cam1: DOWN, reconnects 0" in lines and "camera cam2: up, reconnects 0" in lines
    arm = next(x for x in lines if x.startswith("sink arm:"))
    assert arm.endswith("; not connected: DeviceNotAvailable: /dev/ttyACM0: Permission denied"), arm
    assert "not connected" not in next(x for x in lines if x.startswith("sink head:"))


def test_a_cameras_stats_say_why_it_is_down():
    """_CameraWorker.stats()["down_reason"]: its own fault first, else its driver's last error;
    None while up."""
    from types import SimpleNamespace

    from mocapd.daemon.pipeline import _CameraWorker

    w = _CameraWorker.__new__(_CameraWorker)
    w.failures = w.reconnects = w.frames = w.out_of_order = w.reanchors = w.uncalibrated = w.cuts = 0
    w.up, w.ended, w.error, w.read_fault, w.fault, w.name = False, False, None, None, "read failed: gone", "cam0"
    w.pipe = SimpleNamespace(_sync_box=SimpleNamespace(drops={}))
    w.detector = None
    w.src = SimpleNamespace(stats={"failures": 1, "reconnects": 0, "last_error": "VIDIOC_DQBUF: No such device"})
    assert w.stats()["down_reason"] == "read failed: gone"
    w.fault = None
    assert w.stats()["down_reason"] == "VIDIOC_DQBUF: No such device"
    w.up = True
    assert w.stats()["down_reason"] is None


def test_a_cameras_stats_count_its_person_detectors_runs_and_losses():
    """_CameraWorker.stats() reads the detector's own counters; a detector without them counts 0."""
    from types import SimpleNamespace

    from mocapd.daemon.pipeline import _CameraWorker

    w = _CameraWorker.__new__(_CameraWorker)
    w.failures = w.reconnects = w.frames = w.out_of_order = w.reanchors = w.uncalibrated = w.cuts = 0
    w.up, w.ended, w.error, w.name, w.src = True, False, None, "cam01", None
    w.pipe = SimpleNamespace(_sync_box=SimpleNamespace(drops={}))
    w.detector = SimpleNamespace(detections=5, losses=2)
    assert (w.stats()["person_detections"], w.stats()["person_losses"]) == (5, 2)
    w.detector = object()
    assert (w.stats()["person_detections"], w.stats()["person_losses"]) == (0, 0)


def test_mocapd_status_says_when_the_emergency_stop_is_latched_and_why():
    from prometheus_client import generate_latest

    from mocapd.daemon.metrics import PipelineMetrics, format_status, parse_exposition

    def table(stats):
        return format_status(parse_exposition(generate_latest(PipelineMetrics(lambda: stats).registry).decode()))

    out = table({"estop": True, "estop_reason": "estop input /run/estop"})
    assert "E-STOP LATCHED (estop input /run/estop): the hardware sinks hold their safe state" in out
    s = _samples(PipelineMetrics(lambda: {"estop": True, "estop_reason": "estop"}).registry)
    assert s[("mocapd_estop_latched", (("reason", "estop"),))] == 1.0
    assert "E-STOP" not in table({"estop": False, "estop_reason": ""})
    assert "E-STOP" not in table({})
