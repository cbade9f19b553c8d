"""The operator's switch between the people in view (``Pipeline.request_person``, the control
socket's ``{"cmd": "person"}``, ``mocapd person``): on a synthetic rig of four calibrated views
and two people, through the pipeline with the real association check and triangulation; the
real footage is in test_multiperson_real.py."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from daemon_fakes import FakeFitter, FakeRig, FakeSink, config, make_components, run_to_end  # noqa: E402

from mocapd.calibration import association  # noqa: E402
from mocapd.calibration.camera import CameraModel  # noqa: E402
from mocapd.calibration.triangulate import triangulate  # noqa: E402
from mocapd.daemon import pipeline as pipeline_mod  # noqa: E402
from mocapd.daemon.errors import MocapError  # noqa: E402
from mocapd.daemon.pipeline import Pipeline  # noqa: E402
from mocapd.fitting.types import HALPE_INDEX, Keypoints2p5D  # noqa: E402

SIZE = (640, 480)
NAMES = ["cam0", "cam1", "cam2", "cam3"]
HIP = HALPE_INDEX["hip"]


def rig() -> dict[str, CameraModel]:
    """Four cameras on a 4 m ring looking at the middle (0, 1, 0)."""
    cams = {}
    for i, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False) + 0.3):
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        c = CameraModel(NAMES[i], K, np.zeros(5), SIZE)
        cams[NAMES[i]] = c.look_at([4.0 * np.cos(a), 1.5, 4.0 * np.sin(a)], [0, 1.0, 0])
    return cams


def body(at, seed) -> np.ndarray:
    """26 body-like points of a standing person (y up, ~1.7 m) with its pelvis at ``at``."""
    rng = np.random.default_rng(seed)
    p = np.zeros((26, 3))
    p[:, 1] = rng.uniform(-0.9, 0.8, 26)
    p[:, 0] = rng.uniform(-0.3, 0.3, 26)
    p[:, 2] = rng.uniform(-0.15, 0.15, 26)
    for n in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
        p[HALPE_INDEX["r_" + n]] = p[HALPE_INDEX["l_" + n]] * [-1, 1, 1]
    p[HALPE_INDEX["l_hip"]], p[HALPE_INDEX["r_hip"]] = [0.12, 0, 0], [-0.12, 0, 0]
    p[HALPE_INDEX["l_shoulder"]], p[HALPE_INDEX["r_shoulder"]] = [0.2, 0.5, 0], [-0.2, 0.5, 0]
    p[HIP] = 0.0
    return p + np.asarray(at, np.float64)


A = body([0.0, 1.0, 0.0], 0)  # in the middle of the rig
B = body([1.3, 1.0, 0.4], 1)  # beside


class World:
    """The people in view and, per camera, whom its detector takes at start (None: nobody);
    ``requests`` {frame seq: action} are made (``pipe.request_person``) while cam0 perceives
    that frame, so the pipeline takes each at that frame's set."""

    def __init__(self, people, start, requests=None):
        self.people, self.start, self.requests = people, start, dict(requests or {})
        self.cams = rig()
        self.pipe: Pipeline | None = None
        self.asks: list[tuple[str, int, str]] = []  # (camera, frame seq, what the coordinator asked)
        self.replies: dict[int, dict] = {}
        self.lock = threading.Lock()

    def make_detector(self, cfg=None, with_mask=False):
        return WorldDetector(self)


class WorldDetector:
    """Follows one person of the world through its camera, with the tracking contract of
    ``PersonKeypointDetector``: the start person until told otherwise; ``redirect(region)``: the
    person whose region is nearest; ``look_elsewhere(region)``: the first person in view other
    than the one nearest the region (kept when there is none); ``restart()``: the start person."""

    def __init__(self, world: World):
        self.world, self.who, self.started = world, None, False
        self._given = None

    def redirect(self, roi):
        self._given = ("redirect", roi)

    def look_elsewhere(self, roi):
        self._given = ("elsewhere", roi)

    def restart(self):
        self._given = ("restart", None)

    def reset(self):
        pass

    def _regions(self, cam):
        return {i: association.region_in_view(cam, p, SIZE) for i, p in enumerate(self.world.people)}

    def process(self, frame):
        w, cam = self.world, self.world.cams[frame.camera]
        if frame.camera == "cam0" and frame.seq in w.requests:
            w.replies[frame.seq] = w.pipe.request_person(w.requests[frame.seq])
        given, self._given = self._given, None
        if not self.started or (given and given[0] == "restart"):
            self.who, self.started = w.start[frame.camera], True
        if given is not None:
            with w.lock:
                w.asks.append((frame.camera, frame.seq, given[0]))
            regions = {i: r for i, r in self._regions(cam).items() if r is not None}
            near = None
            if given[1] is not None and regions:
                near = min(regions, key=lambda i: np.hypot(*(regions[i].center - given[1].center)))
            if given[0] == "redirect":
                self.who = near
            elif given[0] == "elsewhere":
                others = [i for i in regions if i != near]
                if others:
                    self.who = others[0]
        if self.who is None:
            return None
        uv = cam.project(w.people[self.who])
        return Keypoints2p5D(frame.camera, frame.timestamp_ns, uv, np.zeros(26), np.full(26, 0.9), seq=frame.seq)


def run(world: World, n_frames: int, **cfg_sections):
    """``world`` replayed losslessly (50 fps) through the pipeline: (results, stats)."""
    frig = FakeRig(fps=50, n_frames=n_frames, file_time=True, size_fn=lambda cam, seq: SIZE)
    comp = make_components(frig, [FakeSink(queue_len=1000)], FakeFitter(), world.cams)
    comp.make_detector, comp.triangulate, comp.association = world.make_detector, triangulate, association
    results = []
    pipe = Pipeline(config(4, calibrated=True, **cfg_sections), comp, lossless=True, on_result=results.append)
    world.pipe = pipe
    st = run_to_end(pipe)
    assert len(results) == n_frames
    return results, st


def pelvis(r) -> np.ndarray:
    return r.kp3d.xyz_m[HIP] if r.kp3d is not None else np.full(3, np.nan)


def near(r, person, tol=0.05) -> bool:
    return bool(np.linalg.norm(pelvis(r) - person[HIP]) < tol)


def test_next_follows_the_other_person_and_reacquire_returns_to_the_start_rule():
    """Views 0 and 1 start on B, 2 and 3 on A: a tie, to A (the middle). "next" at set 10: the
    views on A look for someone else, find B, and from set 11 the rig follows B in all four
    views, the fit restarting on the new body ("reacquired", no jump gate on the 1.4 m).
    "reacquire" at set 25: every view picks by the start rule again, so the rig is on A from
    set 26 (views 0 and 1 left out once, then pointed at A)."""
    world = World([A, B], {"cam0": 1, "cam1": 1, "cam2": 0, "cam3": 0}, {10: "next", 25: "reacquire"})
    res, st = run(world, 40)
    assert all(near(r, A) for r in res[1:11]), [pelvis(r) for r in res[:11]]
    assert all(near(r, B) for r in res[11:26]), [pelvis(r) for r in res[10:26]]
    assert all(near(r, A) for r in res[26:])
    assert res[11].tracking == "reacquired" and res[26].tracking == "reacquired"
    assert all(r.tracking == "tracking" for r in res[12:26] + res[27:])
    # one person in every view, the new one as the old, apart from the set where they pick afresh
    assert all(all(r.keypoints[n] is not None for n in NAMES) for r in res[11:26] + res[27:])
    assert {n for n in NAMES if res[26].keypoints[n] is None} == {"cam0", "cam1"}
    first = world.replies[10]["id"]  # (ids are unique in the process: a reload's pipeline goes on from them)
    assert world.replies == {10: {"id": first, "action": "next"}, 25: {"id": first + 1, "action": "reacquire"}}
    asked = {(c, s, what) for c, s, what in world.asks if s in (11, 26)}
    assert asked == {(c, 11, "elsewhere") for c in NAMES} | {(c, 26, "restart") for c in NAMES}
    p = st["person"]
    assert p["check"] and p["switches"] == 1 and p["requests"] == 2 and p["pending"] is None
    assert p["sets_checked"] == 40  # every set held four calibrated views
    assert p["followed"] == pytest.approx(A[HIP], abs=0.05) and p["views"] == NAMES
    assert p["last"]["id"] == first + 1 and p["last"]["result"] == "reacquired"
    assert "another person than before" in p["last"]["message"]
    assert st["other_person"] == {"cam0": 2, "cam1": 2}  # set 0 and set 26
    assert st["jumps"] == 0


def test_next_with_nobody_else_in_view_keeps_the_person_and_says_so(monkeypatch, caplog):
    """One person: "next" makes the views look for someone else every PERSON_LOOK_EVERY_S
    (0.1 s: 5 sets) for PERSON_SWITCH_S (0.2 s here: 10 sets), none is found, the rig keeps its
    person (every view, every set, no restart of the fit) and says so; before the request the
    check asked nothing of any view."""
    monkeypatch.setattr(pipeline_mod, "PERSON_SWITCH_S", 0.2)
    world = World([A], dict.fromkeys(NAMES, 0), {5: "next"})
    with caplog.at_level("INFO", logger="mocapd.daemon.pipeline"):
        res, st = run(world, 30)
    assert all(near(r, A) for r in res) and all(r.tracking == "tracking" for r in res)
    assert all(all(r.keypoints[n] is not None for n in NAMES) for r in res)
    seqs = sorted({s for _, s, _ in world.asks})
    assert seqs == [6, 11, 16] and {what for *_, what in world.asks} == {"elsewhere"}
    assert len(world.asks) == 12  # every view, each time
    p = st["person"]
    assert p["last"]["result"] == "kept" and p["switches"] == 0 and p["pending"] is None
    assert "no other person seen by two views that agree within 0.2 s" in p["last"]["message"]
    assert any("still following the person at (0.00, 1.00, 0.00) m" in r.getMessage() for r in caplog.records)
    assert st["other_person"] == {}


def test_next_with_nobody_followed_says_there_is_nothing_to_switch_from():
    world = World([A], dict.fromkeys(NAMES), {3: "next"})
    _, st = run(world, 8)
    assert st["person"]["followed"] is None and st["person"]["last"]["result"] == "nobody"
    assert "nobody is followed" in st["person"]["last"]["message"] and world.asks == []


def test_a_fault_in_the_person_check_costs_its_set_alone_and_the_next_it_took_is_still_answered(
        monkeypatch, caplog):
    """The association fails in the set that takes a "next" (set 10): the fault is logged,
    that set still reaches the fit with its views as they were (all on A), and the request,
    taken before the fault, goes on: the views look elsewhere at the next set and the rig
    switches to B, so `mocapd person` gets its answer."""
    world = World([A, B], {"cam0": 1, "cam1": 1, "cam2": 0, "cam3": 0}, {10: "next"})
    real = association.choose_views

    def choose_views(*a, **kw):
        if world.pipe._person_set_ns == 10 * 20_000_000:
            raise RuntimeError("association broke")
        return real(*a, **kw)

    monkeypatch.setattr(association, "choose_views", choose_views)
    monkeypatch.setattr(pipeline_mod, "_errors", {})
    with caplog.at_level("ERROR", logger="mocapd.daemon.pipeline"):
        res, st = run(world, 30)
    faults = [r for r in caplog.records if r.getMessage().startswith("person check failed")]
    assert len(faults) == 1 and "association broke" in faults[0].getMessage()
    assert all(near(r, A) for r in res[1:12]), [pelvis(r) for r in res[:12]]
    assert all(near(r, B) for r in res[13:]), [pelvis(r) for r in res[10:]]
    p = st["person"]
    assert p["last"]["id"] == world.replies[10]["id"] and p["last"]["result"] == "switched", p["last"]
    assert p["pending"] is None and p["switches"] == 1


def test_a_reacquire_taken_in_a_set_whose_person_check_fails_still_starts_the_views_afresh(monkeypatch):
    """As the first test (the rig on B after "next"), the person check failing in the set that
    takes the "reacquire" (set 25): the views still start afresh after that set and the rig
    takes A by the start rule. Before, the fault skipped the views' restart: they stayed on B
    and the request was answered "the same person as before", a reacquire never done."""
    world = World([A, B], {"cam0": 1, "cam1": 1, "cam2": 0, "cam3": 0}, {10: "next", 25: "reacquire"})
    real = association.choose_views

    def choose_views(*a, **kw):
        if world.pipe._person_set_ns == 25 * 20_000_000:
            raise RuntimeError("association broke")
        return real(*a, **kw)

    monkeypatch.setattr(association, "choose_views", choose_views)
    res, st = run(world, 40)
    assert all(near(r, B) for r in res[11:26]), [pelvis(r) for r in res[10:26]]
    assert all(near(r, A) for r in res[27:]), [pelvis(r) for r in res[25:]]
    assert {(c, s, what) for c, s, what in world.asks if s == 26} == {(c, 26, "restart") for c in NAMES}
    p = st["person"]
    assert p["last"]["id"] == world.replies[25]["id"] and p["last"]["result"] == "reacquired", p["last"]
    assert "another person than before" in p["last"]["message"] and p["pending"] is None


def _person_check_rig(people=(A,)):
    """A calibrated 4-view rig seeing ``people``, its detectors prepared, and ``check(ts, seq,
    loop_pass=None)``: one set of every view through the loop note (with a ``loop_pass``, as
    a looped file's frames carry it) and the person check."""
    from mocapd.daemon.pipeline import _View
    from mocapd.drivers.frame import Frame

    world = World(list(people), dict.fromkeys(NAMES, 0))
    comp = make_components(FakeRig(), [FakeSink()], FakeFitter(), world.cams)
    comp.make_detector, comp.association = world.make_detector, association
    pipe = world.pipe = Pipeline(config(4, calibrated=True), comp)
    for w in pipe.workers.values():
        w.prepare()

    def check(ts, seq, loop_pass=None):
        views = {}
        for n in NAMES:
            meta = {} if loop_pass is None else {"loop_pass": loop_pass}
            f = Frame(n, np.zeros((SIZE[1], SIZE[0], 3), np.uint8), ts, seq, meta=meta)
            views[n] = _View(f, pipe.workers[n].detector.process(f), None)
        if loop_pass is not None:
            pipe._note_loop(views)
        return pipe._check_person(views)

    return world, pipe, check


def test_a_next_in_progress_ends_when_the_sets_clock_goes_back():
    """A camera clock that restarts (a reconnect) puts the sets before the request's time: the
    "next" ends there (kept), it does not wait for its old clock's deadline."""
    world, pipe, check = _person_check_rig()  # one frame set through the person check, as the coordinator does

    check(10_000_000_000, 0)
    pipe.request_person("next")
    check(10_020_000_000, 1)
    assert pipe.stats()["person"]["pending"] == "next"
    check(10_040_000_000, 2)
    assert pipe.stats()["person"]["pending"] == "next"  # 2 s to go on its clock
    check(5_000_000, 3)
    p = pipe.stats()["person"]
    assert p["pending"] is None and p["last"]["result"] == "kept"
    assert p["followed"] == pytest.approx(A[HIP], abs=0.01)


@pytest.mark.parametrize("late", ["deadline", "clock_back"])
def test_a_reacquire_that_finds_nobody_is_answered_nobody(late):
    """A reacquire after which no view finds anyone by the start rule: it stays pending while
    PERSON_SWITCH_S of the sets' time runs (or until a set's clock goes back before it), then
    it is answered "nobody", the rig following nobody, so `mocapd person` does not wait in vain."""
    world, pipe, check = _person_check_rig()
    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0)
    world.start = dict.fromkeys(NAMES)  # the start rule finds nobody
    rid = pipe.request_person("reacquire")["id"]
    check(t0 + dt, 1)  # taken: the views start afresh after it
    n = int(pipeline_mod.PERSON_SWITCH_S * 1e9 / dt)
    for i in range(2, n):
        check(t0 + i * dt, i)
        assert pipe.stats()["person"]["pending"] == "reacquire", i
    check(t0 + (n + 2) * dt if late == "deadline" else dt, n)
    p = pipe.stats()["person"]
    assert p["pending"] is None and p["last"]["id"] == rid and p["last"]["result"] == "nobody", p["last"]
    assert "no two views agree on anyone within" in p["last"]["message"] and p["followed"] is None


def test_next_after_a_gap_longer_than_lost_after_s_avoids_the_person_last_followed():
    """A slow rig's sets can come further apart than filter.lost_after_s: the person was no
    longer "followed" at the set that took the request, and "next" said "nobody is followed"
    while `mocapd person` had just named them. It now avoids the person last followed."""
    world, pipe, check = _person_check_rig((A, B))

    t0 = 10_000_000_000
    check(t0, 0)
    assert pipe.stats()["person"]["followed"] == pytest.approx(A[HIP], abs=0.01)
    pipe.request_person("next")
    t1 = t0 + int((pipe.cfg.filter.lost_after_s + 0.2) * 1e9)
    check(t1, 1)  # the request's set: A last seen longer ago than lost_after_s
    assert pipe.stats()["person"]["pending"] == "next"
    check(t1 + 20_000_000, 2)  # the views looked elsewhere: B
    p = pipe.stats()["person"]
    assert p["last"]["result"] == "switched" and p["followed"] == pytest.approx(B[HIP], abs=0.01)


def _see(pipe, who):
    """Each view's detector on ``who[camera]`` (an index into the world's people, None: nobody)
    from its next frame, nothing it was asked before applied."""
    for n, i in who.items():
        d = pipe.workers[n].detector
        d.who, d._given = i, None


def test_the_person_followed_seen_by_one_view_alone_is_kept_in_that_view():
    """The rig follows A; in the next set only cam0 sees A, cam1 sees B, cam2 and cam3 nobody:
    no two views agree on anyone, so the view where A is (cam0) is kept and goes on into the
    fusion, cam1's B is left out and cam1 pointed at A, and the rig still follows A in cam0."""
    world, pipe, check = _person_check_rig((A, B))
    t0 = 10_000_000_000
    check(t0, 0)
    _see(pipe, {"cam0": 0, "cam1": 1, "cam2": None, "cam3": None})
    out = check(t0 + 20_000_000, 1)
    assert out["cam0"].kp is not None and out["cam1"].kp is None
    p = pipe.stats()
    assert p["person"]["views"] == ["cam0"] and p["person"]["followed"] == pytest.approx(A[HIP], abs=0.01)
    assert p["other_person"] == {"cam1": 1}
    given = {n: pipe.workers[n].detector._given for n in NAMES}
    assert given["cam0"] is None and {g[0] for n, g in given.items() if n != "cam0"} == {"redirect"}


def test_during_a_next_a_view_on_someone_else_is_left_to_them_and_one_on_nobody_looks_elsewhere():
    """A "next" in progress: a view that found B while no second view agrees is left out of
    the set but not pointed back at A (it is where the switch may come from), nor are views on
    nobody; at the next look (PERSON_LOOK_EVERY_S) those on nobody look elsewhere with A's."""
    world, pipe, check = _person_check_rig((A, B))
    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0)
    pipe.request_person("next")
    check(t0 + dt, 1)  # taken; every view on A asked to look elsewhere
    assert {pipe.workers[n].detector._given[0] for n in NAMES} == {"elsewhere"}
    # (A in cam2 alone: a second view on A could agree with cam1's B as one person, two views of
    # two people at the same height on this ring)
    _see(pipe, {"cam0": None, "cam1": 1, "cam2": 0, "cam3": None})
    out = check(t0 + 2 * dt, 2)  # not a look set
    assert out["cam1"].kp is None and out["cam2"].kp is not None and pipe.stats()["person"]["pending"] == "next"
    assert all(pipe.workers[n].detector._given is None for n in NAMES)  # cam1 left to B, the others as they are
    assert pipe.stats()["person"]["views"] == ["cam2"]
    _see(pipe, {"cam0": None, "cam1": None, "cam2": 0, "cam3": None})
    check(t0 + dt + int(pipeline_mod.PERSON_LOOK_EVERY_S * 1e9), 3)  # the next look
    assert {n: pipe.workers[n].detector._given[0] for n in NAMES} == dict.fromkeys(NAMES, "elsewhere")
    assert pipe.stats()["person"]["pending"] == "next"


def test_a_request_the_pipeline_cannot_take_is_refused_naming_why():
    comp = make_components(FakeRig(), [FakeSink()], FakeFitter(), rig())
    comp.association = association
    pipe = Pipeline(config(4, calibrated=True), comp)
    with pytest.raises(MocapError, match=r"unknown action 'sideways' \(one of: next, reacquire\)"):
        pipe.request_person("sideways")
    r = pipe.request_person("next")
    assert r["action"] == "next" and pipe.request_person("reacquire") == {"id": r["id"] + 1, "action": "reacquire"}
    # a new pipeline (a reload's) never hands out an id an earlier one gave
    assert Pipeline(config(4, calibrated=True), comp).request_person("next")["id"] > r["id"] + 1
    comp = make_components(FakeRig(), [FakeSink()], FakeFitter())
    comp.association = association
    one = Pipeline(config(1), comp)
    with pytest.raises(MocapError, match="person next: the person check needs a calibrated rig of two or more"):
        one.request_person("next")
    assert one.stats()["person"]["check"] is False and "calibrated rig" in one.stats()["person"]["off"]


# ------------------------------------------------------------------ control socket and CLI
class PersonTarget:
    """What the control socket talks to (the service's pipeline proxy), with a person check
    whose requests are decided (``result``, ``message``) once the status was read ``after`` times."""

    estopped = False

    def __init__(self, result="switched", message="now following the person at (1.30, 1.00, 0.40) m",
                 after=2, refuse=None):
        self.result, self.message, self.after, self.refuse = result, message, after, refuse
        self.requests: list[str] = []
        self.reads = 0
        self.sets_per_read = 1  # multi-view sets the person check runs on between two status reads
        self.sets_checked = 0

    def estop(self, latched=True):
        self.estopped = latched

    def request_person(self, action):
        if self.refuse:
            raise MocapError(self.refuse)
        self.requests.append(action)
        self.reads = 0
        return {"id": len(self.requests), "action": action}

    def stats(self):
        self.reads += 1
        n = len(self.requests)
        last = None
        if n and self.reads > self.after:
            last = {"id": n, "action": self.requests[-1], "result": self.result, "message": self.message,
                    "followed": [1.3, 1.0, 0.4]}
        self.sets_checked += self.sets_per_read
        return {"sinks": {}, "person": {
            "check": True, "off": None, "followed": [0.0, 1.0, 0.0], "views": ["cam0", "cam1"],
            "pending": self.requests[-1] if n and last is None else None, "requests": n, "switches": 0,
            "sets_checked": self.sets_checked, "last": last}}


def test_the_control_socket_takes_a_person_request_and_refuses_a_bad_one_naming_it():
    from mocapd.daemon.control import ControlServer

    t = PersonTarget()
    srv = ControlServer(t, "/nonexistent/control.sock")  # (handle only: nothing is bound)
    r = srv.handle('{"cmd": "person", "action": "next"}')
    assert r["ok"] and r["requested"] == {"id": 1, "action": "next"} and t.requests == ["next"]
    assert r["estop"] is False and r["person"]["followed"] == [0.0, 1.0, 0.0]  # whom it follows now
    assert srv.handle('{"cmd": "status"}')["person"]["views"] == ["cam0", "cam1"]
    for line, why in (('{"cmd": "person", "action": "sideways"}', "person: action 'sideways': one of next, reacquire"),
                      ('{"cmd": "person"}', "person: action None: one of next, reacquire"),
                      ("person", "person: action None: one of next, reacquire")):
        r = srv.handle(line)
        assert r == {"ok": False, "error": why}, line
    assert t.requests == ["next"]
    assert "person" in srv.handle('{"cmd": "dance"}')["error"]  # the commands it knows, named
    refused = ControlServer(PersonTarget(refuse="person next: the person check needs a calibrated rig"), "/x")
    assert refused.handle('{"cmd": "person", "action": "next"}') == {
        "ok": False, "error": "person next: the person check needs a calibrated rig"}

    class NoPerson:  # a target without a person check (a fan-out)
        estopped = False

        def stats(self):
            return {}

    r = ControlServer(NoPerson(), "/x").handle('{"cmd": "person", "action": "reacquire"}')
    assert r == {"ok": False, "error": "person: this daemon cannot switch the person it follows"}
    assert "person" not in ControlServer(NoPerson(), "/x").handle("status")


def test_the_service_proxy_refuses_a_person_request_while_the_daemon_starts():
    import types

    from mocapd.daemon.service import _PipelineProxy

    with pytest.raises(MocapError, match="still building its pipeline"):
        _PipelineProxy(types.SimpleNamespace(pipeline=None)).request_person("next")


@pytest.fixture
def served(tmp_path):
    """(start(target) -> socket path): a control socket served for the test."""
    from mocapd.daemon.control import start_control

    servers = []

    def start(target):
        sock = tmp_path / "run" / "control.sock"
        servers.append(start_control(target, sock))
        return str(sock)

    yield start
    for s in servers:
        s.stop()


def test_mocapd_person_next_waits_for_the_outcome_and_says_it(served, capsys):
    from mocapd.daemon.cli import main as cli_main

    t = PersonTarget()
    sock = served(t)
    assert cli_main(["person", "--next", "--socket", sock]) == 0
    assert capsys.readouterr().out == "person next: now following the person at (1.30, 1.00, 0.40) m\n"
    assert t.requests == ["next"] and t.reads > 2  # it read the status until the outcome came
    t.result, t.message = "kept", "no other person seen by two views that agree within 2 s: still following ..."
    assert cli_main(["person", "--next", "--socket", sock]) == 1  # asked, not done
    assert "mocapd person: next: no other person seen" in capsys.readouterr().err
    t.result, t.message = "reacquired", "now following the person at (0.00, 1.00, 0.00) m: a person"
    assert cli_main(["person", "--reacquire", "--socket", sock]) == 0 and t.requests[-1] == "reacquire"
    assert "person reacquire: now following" in capsys.readouterr().out
    # only asking, and only looking
    assert cli_main(["person", "--next", "--wait", "0", "--socket", sock]) == 0
    assert "requested (request 4)" in capsys.readouterr().out
    assert cli_main(["person", "--socket", sock]) == 0
    out = capsys.readouterr().out
    assert out.startswith("following the person at (0.00, 1.00, 0.00) m, seen by cam0, cam1") and len(t.requests) == 4
    t.after = 10**6  # never decided
    assert cli_main(["person", "--next", "--wait", "0.3", "--socket", sock]) == 1
    err = capsys.readouterr().err
    assert "not decided within 0.3 s (are frame sets coming?" in err
    t.sets_per_read = 0  # sets come, but none of two or more views: the request is never taken (a live 4-view
    assert cli_main(["person", "--next", "--wait", "0.3", "--socket", sock]) == 1  # rig on 2 cores)
    assert "no frame set of two or more calibrated views came meanwhile" in capsys.readouterr().err


def test_mocapd_person_says_no_daemon_and_a_refusal_as_mocapd_estop_does(served, tmp_path, capsys):
    from mocapd.daemon.cli import main as cli_main

    assert cli_main(["person", "--next", "--socket", str(tmp_path / "nothing" / "control.sock")]) == 1
    assert "mocapd person: no running mocapd at" in capsys.readouterr().err
    sock = served(PersonTarget(refuse="person next: the person check needs a calibrated rig of two or more cameras"))
    assert cli_main(["person", "--next", "--socket", sock]) == 1
    assert "mocapd person: daemon refused: person next: the person check needs a calibrated rig" in \
        capsys.readouterr().err
    assert cli_main(["person", "--next", "--wait", "-1", "--socket", sock]) == 2
    assert "--wait -1.0: seconds, 0 or more" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one action at a time (argparse)
        cli_main(["person", "--next", "--reacquire"])


def test_mocapd_person_says_a_reply_without_a_request_id_instead_of_a_traceback(monkeypatch, capsys):
    """A reply that took no request (a daemon of another version): said, exit 1 (a KeyError before)."""
    from mocapd.daemon import control
    from mocapd.daemon.cli import main as cli_main

    monkeypatch.setattr(control, "send_command", lambda cmd, sock=None, **kw: {"ok": True, "estop": False})
    assert cli_main(["person", "--next"]) == 1
    assert "mocapd person: the daemon took no next request (its reply has no request id" in capsys.readouterr().err


def test_a_looped_file_starting_again_restarts_the_tracking_once_and_the_person_check():
    """A looped clip's wrap is a cut, not a move: the body is where the file's first frames
    have it. Live, each wrap of a 100-frame clip had its keypoints held out by the jump gate
    (548 in 50 s on two views, tracking 95 %; after: 9-18, 100 %). The sources wrap together; a
    camera whose first frames of the pass came late shows it a set later: one restart."""
    from mocapd.daemon.pipeline import _View
    from mocapd.drivers.frame import Frame

    world = World([A], dict.fromkeys(NAMES, 0))
    comp = make_components(FakeRig(), [FakeSink()], FakeFitter(), world.cams)
    comp.make_detector, comp.association = world.make_detector, association
    pipe = world.pipe = Pipeline(config(4, calibrated=True), comp)

    def views(ts, passes):
        return {n: _View(Frame(n, np.zeros((4, 4, 3), np.uint8), ts, 0, meta={"loop_pass": p}), None, None)
                for n, p in zip(NAMES, passes, strict=True)}

    pipe._rig_person = (0, A[HIP], A)
    pipe._note_loop(views(1, [0, 0, 0, 0]))
    assert pipe._person_epoch == 0 and pipe._rig_person is not None
    pipe._note_loop(views(2, [1, 0, 1, 1]))  # cam1's first frame of the new pass came late
    assert pipe._person_epoch == 1 and pipe._rig_person is None and pipe.stats()["loop_restarts"] == 1
    pipe._note_loop(views(3, [1, 1, 1, 1]))
    assert pipe._person_epoch == 1
    pipe._note_loop(views(4, [2, 2, 2, 2]))
    assert pipe._person_epoch == 2 and pipe.stats()["loop_restarts"] == 2


# ------------------------------------------------------------------ over a reload
def _pipeline(world: World, n_frames: int, n_cams: int = 4) -> Pipeline:
    frig = FakeRig(fps=50, n_frames=n_frames, file_time=True, size_fn=lambda cam, seq: SIZE)
    comp = make_components(frig, [FakeSink(queue_len=1000)], FakeFitter(), world.cams)
    comp.make_detector, comp.triangulate, comp.association = world.make_detector, triangulate, association
    return Pipeline(config(n_cams, calibrated=n_cams > 1), comp, lossless=True)


def _play(pipe: Pipeline) -> dict:
    pipe.start()
    try:
        assert pipe.wait_done(30)
    finally:
        pipe.stop(2)
    return pipe.stats()["person"]


def test_a_request_not_yet_taken_is_taken_by_the_pipeline_a_reload_starts():
    """A reload replaces the pipeline between a request and the set that would take it: the
    new pipeline takes it under its id (``mocapd person`` waits for that id), and the request
    count, switches, sets checked and last outcome go on from the old one."""
    world = World([A, B], {"cam0": 1, "cam1": 1, "cam2": 0, "cam3": 0})
    old = world.pipe = _pipeline(world, 10)
    st = _play(old)
    assert st["sets_checked"] == 10 and st["requests"] == 0
    rid = old.request_person("reacquire")["id"]  # (after its last set: nothing takes it there)
    new = _pipeline(world, 10)
    new.carry_person_over(old)
    assert new.stats()["person"]["pending"] == "reacquire" and old.stats()["person"]["pending"] is None
    world.pipe = new
    p = _play(new)
    assert p["last"]["id"] == rid and p["last"]["result"] == "reacquired", p["last"]
    assert p["requests"] == 1 and p["pending"] is None and p["sets_checked"] == 20


def test_a_next_in_progress_at_a_reload_is_decided_by_the_new_pipeline():
    """Taken but not decided (PERSON_SWITCH_S not over: nobody else in view): the new pipeline
    decides it, under its id."""
    world = World([A], dict.fromkeys(NAMES, 0), {7: "next"})
    old = world.pipe = _pipeline(world, 10)
    st = _play(old)
    assert st["pending"] == "next" and st["last"] is None
    rid = world.replies[7]["id"]
    world.requests = {}
    new = _pipeline(world, 200)  # (4 s of sets: past PERSON_SWITCH_S)
    new.carry_person_over(old)
    world.pipe = new
    p = _play(new)
    assert p["last"]["id"] == rid and p["last"]["action"] == "next" and p["last"]["result"] in ("kept", "nobody")
    assert p["pending"] is None and p["requests"] == 1


def test_a_reload_to_a_config_without_a_person_check_answers_the_request_naming_why():
    world = World([A], dict.fromkeys(NAMES, 0))
    old = world.pipe = _pipeline(world, 3)
    _play(old)
    rid = old.request_person("next")["id"]
    one = _pipeline(world, 3, n_cams=1)
    one.carry_person_over(old)
    last = one.stats()["person"]["last"]
    assert last["id"] == rid and last["result"] == "nobody"
    assert "reloaded before it was decided" in last["message"] and "calibrated rig" in last["message"]


def test_a_next_in_progress_when_a_looped_file_starts_again_does_not_take_the_same_person_for_another():
    """Live, `mocapd person --next` on the looping single-person demo said "switched" to a
    person at the clip's start: the loop's wrap moved the one person in view further from where
    the "next" had last seen them than its avoid radius, so they were taken for someone else.
    A wrap is the same file's body: the "next" goes on from the person the start rule finds
    there, and with nobody else in view it ends "kept"."""
    A2 = body([1.0, 1.0, 0.3], 0)  # the clip's start: the same person a metre away
    world, pipe, check = _person_check_rig()

    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0, 0)
    pipe.request_person("next")
    check(t0 + dt, 1, 0)
    assert pipe.stats()["person"]["pending"] == "next"
    world.people = [A2]  # the file starts again
    for i in range(2, 200):  # 4 s of sets: past PERSON_SWITCH_S
        check(t0 + i * dt, i, 1)
    p = pipe.stats()["person"]
    assert p["last"]["result"] == "kept", p["last"]
    assert p["switches"] == 0 and p["followed"] == pytest.approx(A2[HIP], abs=0.01)


def test_a_next_taken_at_a_looped_files_wrap_avoids_the_person_the_start_rule_finds_there():
    """Live on the looping demo, a `mocapd person --next` that came in the set of a wrap said
    "nobody is followed: nothing to switch from": the wrap had forgotten the person for that
    set. It now waits for the start rule to find them at the file's start and avoids them
    (one person: "kept")."""
    A2 = body([1.0, 1.0, 0.3], 0)
    world, pipe, check = _person_check_rig()

    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0, 0)
    check(t0 + dt, 1, 0)
    world.people = [A2]
    pipe.request_person("next")  # taken at the wrap's set
    for i in range(2, 200):
        check(t0 + i * dt, i, 1)
    p = pipe.stats()["person"]
    assert p["last"]["result"] == "kept", p["last"]
    assert "still following the person at (1.00, 1.00, 0.30) m" in p["last"]["message"]


def test_a_next_on_sets_further_apart_than_lost_after_s_does_not_take_the_person_moved_for_another():
    """Live on a loaded machine the rig's sets came 0.27-0.53 s apart, and `mocapd person
    --next` on the single-person demo said "switched" to the one person, 0.44 m on from where
    the last set had seen them: past filter.lost_after_s the avoided person's radius fell back
    to 0.3 m, where a set that near gives it max_speed_mps x the time since (at most
    lost_after_s of it, as for the person followed)."""
    world, pipe, check = _person_check_rig()

    t0, dt = 10_000_000_000, int((pipe.cfg.filter.lost_after_s + 0.05) * 1e9)
    check(t0, 0)
    pipe.request_person("next")
    for i in range(1, 6):  # 2.75 s of sets 0.55 s apart, the person walking 0.45 m between them
        world.people = [A + [0.45 * i, 0.0, 0.0]]
        check(t0 + i * dt, i)
    p = pipe.stats()["person"]
    assert p["last"]["result"] == "kept", p["last"]
    assert p["switches"] == 0


def test_a_next_whose_person_the_looped_files_start_does_not_show_ends_nobody_not_kept():
    """A wrap during a "next" and nobody two views agree on after it: the outcome said "kept"
    ("still following" nobody); it is "nobody", as the message says."""
    world, pipe, check = _person_check_rig()

    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0, 0)
    pipe.request_person("next")
    check(t0 + dt, 1, 0)
    world.people = []  # the file's start shows nobody
    for w in pipe.workers.values():
        w.detector.who = None
    for i in range(2, 150):
        check(t0 + i * dt, i, 1)
    p = pipe.stats()["person"]
    assert p["last"]["result"] == "nobody" and "nobody followed" in p["last"]["message"], p["last"]
    assert p["followed"] is None


def test_a_later_request_drops_a_next_in_progress_saying_so_and_is_decided_itself(caplog):
    """A "next" still looking (nobody else in view) when a "reacquire" comes: the log says the
    "next" is dropped for it, only the reacquire is pending, and it is decided at the set after."""
    world, pipe, check = _person_check_rig()
    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0)
    first = pipe.request_person("next")["id"]
    check(t0 + dt, 1)
    assert pipe.stats()["person"]["pending"] == "next"
    second = pipe.request_person("reacquire")["id"]
    with caplog.at_level("INFO", logger="mocapd.daemon.pipeline"):
        check(t0 + 2 * dt, 2)
    assert f"person: request {first} dropped for request {second} (reacquire)" in caplog.text
    assert pipe.stats()["person"]["pending"] == "reacquire"
    check(t0 + 3 * dt, 3)
    p = pipe.stats()["person"]
    assert p["pending"] is None and p["last"]["id"] == second and p["last"]["result"] == "reacquired"
    assert "the same person as before" in p["last"]["message"]


def test_a_reacquire_in_progress_when_a_looped_file_starts_again_compares_with_nobody():
    """A wrap between a reacquire's set and the set that decides it: the body is the file's,
    where its first frames have it (here a metre away), not another person: the outcome says
    "a person", not "another person than before", and the fit restarts once, for the wrap."""
    A2 = body([1.0, 1.0, 0.3], 0)
    world, pipe, check = _person_check_rig()
    t0, dt = 10_000_000_000, 20_000_000
    check(t0, 0, 0)
    pipe.request_person("reacquire")
    check(t0 + dt, 1, 0)
    epoch = pipe._person_epoch
    world.people = [A2]  # the file starts again
    check(t0 + 2 * dt, 2, 1)
    p = pipe.stats()["person"]
    assert p["pending"] is None and p["last"]["result"] == "reacquired", p["last"]
    assert p["last"]["message"].endswith(": a person") and p["followed"] == pytest.approx(A2[HIP], abs=0.01)
    assert pipe._person_epoch == epoch + 1


def test_mocapd_person_describes_each_state_the_daemon_reports():
    from mocapd.daemon.cli_person import describe

    assert describe({"check": False, "off": "one camera: no person check"}) == \
        "no person check: one camera: no person check"
    assert describe({"check": False}) == "no person check: off"
    assert describe({"check": True, "followed": None, "pending": "next",
                     "last": {"id": 3, "action": "reacquire", "message": "nobody in view"}}) == \
        ("following nobody (no two views agree on anyone); a 'next' request in progress; "
         "last request (3, reacquire): nobody in view")
    assert describe({"check": True, "followed": [1, 2, 0.5], "views": []}) == \
        "following the person at (1.00, 2.00, 0.50) m, seen by no view now"


def _scripted(monkeypatch, replies):
    """The daemon's replies in turn (an exception: raised), to both the request and each status read."""
    from mocapd.daemon import cli_person, control

    replies = list(replies)

    def send(cmd, sock=None, **kw):
        r = replies.pop(0)
        if isinstance(r, Exception):
            raise r
        return r

    monkeypatch.setattr(control, "send_command", send)
    monkeypatch.setattr(cli_person, "send_command", send)
    monkeypatch.setattr(cli_person, "POLL_S", 0.0)


def test_mocapd_person_says_a_daemon_still_starting_and_gives_its_reply_as_json(monkeypatch, capsys):
    from mocapd.daemon.cli import main as cli_main

    _scripted(monkeypatch, [{"ok": True, "person": None}] * 2)
    assert cli_main(["person"]) == 0
    assert capsys.readouterr().out == "no person reported (the daemon may still be starting)\n"
    assert cli_main(["person", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"ok": True, "person": None}
    last = {"id": 7, "action": "next", "result": "switched", "message": "now following the person at (1, 0, 0) m"}
    _scripted(monkeypatch, [{"ok": True, "requested": {"id": 7}, "person": {}},
                            {"ok": True, "person": {"last": last}}])
    assert cli_main(["person", "--next", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["person"]["last"] == last  # (the outcome, not only the request)


def test_mocapd_person_says_when_the_daemon_goes_or_a_later_request_replaces_its_own(monkeypatch, capsys):
    from mocapd.daemon.cli import main as cli_main
    from mocapd.daemon.errors import DeviceNotAvailable

    asked = {"ok": True, "requested": {"id": 4}, "person": {"sets_checked": 10}}
    _scripted(monkeypatch, [asked, DeviceNotAvailable("no running mocapd at /run/x.sock")])
    assert cli_main(["person", "--next"]) == 1
    assert capsys.readouterr().err == "mocapd person: request 4 (next) sent, then: no running mocapd at /run/x.sock\n"
    later = {"id": 5, "action": "reacquire", "result": "reacquired", "message": "now following the person at ..."}
    _scripted(monkeypatch, [asked, {"ok": True, "person": {"last": later}}])
    assert cli_main(["person", "--next"]) == 1
    assert capsys.readouterr().err == ("mocapd person: request 4 (next) was replaced by a later one (request 5, "
                                       "reacquire): now following the person at ...\n")
