"""Pipeline metrics: latency windows for summaries and a Prometheus endpoint.

:class:`LatencyWindow` keeps the last N samples of one quantity (p50/p99 for
the demo's summary table and the benches). :class:`PipelineMetrics` holds a
private prometheus-client registry per pipeline: histograms of per-stage and
end-to-end latency, plus a collector that reads the pipeline's counters at
scrape time (per-stage fps, drops, reconnects, tracking ratio, sink stats).
:func:`serve` exposes it over HTTP on 127.0.0.1 by default;
:func:`scrape` and :func:`format_status` are what ``mocapd status`` uses.
"""

from __future__ import annotations

import collections
import threading
import time
import urllib.request
from collections.abc import Callable

import numpy as np
from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.parser import text_string_to_metric_families

from mocapd.daemon.errors import MocapError

LATENCY_BUCKETS_S = (0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0)


class LatencyWindow:
    """The last ``size`` samples (seconds) of one latency, with percentiles."""

    def __init__(self, size: int = 20000):
        self._buf = np.zeros(size, dtype=np.float64)
        self._n = 0
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        with self._lock:
            self._buf[self._n % self._buf.size] = seconds
            self._n += 1

    @property
    def count(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        with self._lock:
            return self._buf[: min(self._n, self._buf.size)].copy()

    def percentiles_ms(self, qs=(50, 99)) -> dict[str, float]:
        v = self.values()
        if v.size == 0:
            return {f"p{q}": float("nan") for q in qs}
        return {f"p{q}": float(np.percentile(v, q) * 1e3) for q in qs}


class RateMeter:
    """Events per second over a sliding window of the last ``window_s``."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._t: collections.deque[float] = collections.deque()
        self._lock = threading.Lock()
        self.total = 0

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._t.append(now)
            self.total += 1
            while self._t and now - self._t[0] > self.window_s:
                self._t.popleft()

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            while self._t and now - self._t[0] > self.window_s:
                self._t.popleft()
            if len(self._t) < 2:
                return 0.0
            span = max(now - self._t[0], 1e-9)
            return (len(self._t) - 1) / span if now - self._t[-1] < self.window_s else 0.0


class PipelineMetrics:
    """Per-pipeline metrics. ``stats_fn`` returns the pipeline's ``stats()`` dict."""

    def __init__(self, stats_fn: Callable[[], dict] | None = None):
        self.registry = CollectorRegistry(auto_describe=True)
        self.stage_latency = Histogram(
            "mocapd_stage_latency_seconds", "time spent in each stage per frame",
            ["stage"], buckets=LATENCY_BUCKETS_S, registry=self.registry,
        )
        self.e2e_latency = Histogram(
            "mocapd_e2e_latency_seconds", "capture to handed-to-sinks latency per pose",
            buckets=LATENCY_BUCKETS_S, registry=self.registry,
        )
        self.windows: dict[str, LatencyWindow] = collections.defaultdict(LatencyWindow)
        self.rates: dict[str, RateMeter] = collections.defaultdict(RateMeter)
        self._stats_fn = stats_fn
        if stats_fn is not None:
            self.registry.register(_StatsCollector(self))

    def stage(self, name: str, seconds: float) -> None:
        self.stage_latency.labels(name).observe(seconds)
        self.windows[name].add(seconds)
        self.rates[name].tick()

    def e2e(self, seconds: float) -> None:
        self.e2e_latency.observe(seconds)
        self.windows["e2e"].add(seconds)
        self.rates["publish"].tick()

    def summary(self) -> dict[str, dict[str, float]]:
        """{name: {p50, p99 (ms), count}} for every latency window."""
        out = {}
        for k, w in list(self.windows.items()):
            d = w.percentiles_ms()
            d["count"] = w.count
            out[k] = d
        return out


class _StatsCollector:
    def __init__(self, m: PipelineMetrics):
        self.m = m

    def describe(self):
        return []

    def collect(self):
        fps = GaugeMetricFamily("mocapd_stage_fps", "frames per second through each stage", labels=["stage"])
        for k, r in list(self.m.rates.items()):
            fps.add_metric([k], r.rate())
        yield fps
        try:
            s = self.m._stats_fn()
        except Exception:  # a scrape must never take the pipeline down
            return
        drops = CounterMetricFamily("mocapd_drops", "values dropped by a latest-value mailbox or queue", labels=["where"])
        for k, v in s.get("drops", {}).items():
            drops.add_metric([k], v)
        yield drops
        rec = CounterMetricFamily("mocapd_camera_reconnects", "camera reconnects", labels=["camera"])
        fails = CounterMetricFamily("mocapd_camera_failures", "camera read/open failures", labels=["camera"])
        frames = CounterMetricFamily("mocapd_camera_frames", "frames delivered by each camera", labels=["camera"])
        up = GaugeMetricFamily("mocapd_camera_up", "1 while the camera delivers frames", labels=["camera"])
        for cam, c in s.get("cameras", {}).items():
            rec.add_metric([cam], c.get("reconnects", 0))
            fails.add_metric([cam], c.get("failures", 0))
            frames.add_metric([cam], c.get("frames", 0))
            up.add_metric([cam], 1.0 if c.get("up") else 0.0)
        yield from (rec, fails, frames, up)
        sv = CounterMetricFamily("mocapd_sets_fused", "frame sets fused, by how many camera views they held",
                                 labels=["views"])
        for n, v in s.get("set_views", {}).items():
            sv.add_metric([str(n)], v)
        yield sv
        tr = s.get("tracking", {})
        yield GaugeMetricFamily("mocapd_tracking_ratio", "fraction of frames with a good pose", value=tr.get("ratio", 0.0))
        st = GaugeMetricFamily("mocapd_tracking_state", "1 for the current tracking state", labels=["state"])
        for name in ("tracking", "lost", "reacquired", "none"):
            st.add_metric([name], 1.0 if (tr.get("state") or "none") == name else 0.0)
        yield st
        yield CounterMetricFamily("mocapd_poses_published", "poses handed to the sinks", value=s.get("published", 0))
        if s.get("fit_path") in ("compiled", "numpy"):
            yield GaugeMetricFamily("mocapd_fit_compiled", "1 when the fit runs on the compiled kernels, 0 while "
                                    "they compile (numpy path)", value=1.0 if s["fit_path"] == "compiled" else 0.0)
        sk = GaugeMetricFamily("mocapd_sink_stat", "numeric statistics of each sink", labels=["sink", "stat"])
        for name, d in s.get("sinks", {}).items():
            for key, val in (d or {}).items():
                if isinstance(val, bool | int | float):
                    sk.add_metric([name, key], float(val))
        yield sk


class MetricsServer:
    """HTTP endpoint for one registry (prometheus-client's WSGI server)."""

    def __init__(self, registry: CollectorRegistry, host: str = "127.0.0.1", port: int = 9478):
        from prometheus_client import start_http_server

        self._server, self._thread = start_http_server(port, addr=host, registry=registry)
        self.host = host
        self.port = int(self._server.server_port)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2)


def scrape(url: str, timeout: float = 2.0) -> dict[str, list[tuple[dict, float]]]:
    """Fetch a metrics endpoint: {sample name: [(labels, value), ...]}."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            text = r.read().decode("utf-8")
    except OSError as e:
        raise MocapError(f"cannot reach the daemon's metrics at {url}: {e}") from e
    out: dict[str, list[tuple[dict, float]]] = collections.defaultdict(list)
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[s.name].append((dict(s.labels), float(s.value)))
    return out


def _hist_quantile(samples: list[tuple[dict, float]], q: float, match: dict) -> float:
    """Quantile estimate from cumulative histogram buckets (linear within a bucket)."""
    b = sorted(
        ((float("inf") if lb["le"] == "+Inf" else float(lb["le"]), v) for lb, v in samples
         if all(lb.get(k) == val for k, val in match.items())),
    )
    if not b or b[-1][1] <= 0:
        return float("nan")
    total = b[-1][1]
    target = q * total
    prev_le, prev_c = 0.0, 0.0
    for le, c in b:
        if c >= target:
            if le == float("inf"):
                return prev_le
            frac = (target - prev_c) / (c - prev_c) if c > prev_c else 0.0
            return prev_le + frac * (le - prev_le)
        prev_le, prev_c = le, c
    return prev_le


def format_status(m: dict[str, list[tuple[dict, float]]]) -> str:
    """A short table of a scrape: per-stage fps and latency, cameras, tracking, sinks."""
    lines = []
    fps = {lb["stage"]: v for lb, v in m.get("mocapd_stage_fps", [])}
    stages = sorted({lb["stage"] for lb, _ in m.get("mocapd_stage_latency_seconds_count", [])})
    lines.append(f"{'stage':<14}{'fps':>8}{'p50 ms':>10}{'p99 ms':>10}{'count':>10}")
    cnt = {lb["stage"]: v for lb, v in m.get("mocapd_stage_latency_seconds_count", [])}
    buckets = m.get("mocapd_stage_latency_seconds_bucket", [])
    for st in stages:
        p50 = _hist_quantile(buckets, 0.5, {"stage": st}) * 1e3
        p99 = _hist_quantile(buckets, 0.99, {"stage": st}) * 1e3
        lines.append(f"{st:<14}{fps.get(st, 0.0):>8.1f}{p50:>10.1f}{p99:>10.1f}{int(cnt.get(st, 0)):>10d}")
    e2e = m.get("mocapd_e2e_latency_seconds_bucket", [])
    if e2e:
        n = sum(v for _, v in m.get("mocapd_e2e_latency_seconds_count", []))
        lines.append(f"{'e2e':<14}{fps.get('publish', 0.0):>8.1f}{_hist_quantile(e2e, 0.5, {}) * 1e3:>10.1f}"
                     f"{_hist_quantile(e2e, 0.99, {}) * 1e3:>10.1f}{int(n):>10d}")
    state = next((lb["state"] for lb, v in m.get("mocapd_tracking_state", []) if v == 1.0), "none")
    ratio = next((v for _, v in m.get("mocapd_tracking_ratio", [])), 0.0)
    lines.append(f"tracking: {state} ({ratio * 100:.0f}% of frames)")
    rec = {lb["camera"]: v for lb, v in m.get("mocapd_camera_reconnects_total", [])}
    up = {lb["camera"]: v for lb, v in m.get("mocapd_camera_up", [])}
    for cam in sorted(up):
        lines.append(f"camera {cam}: {'up' if up[cam] else 'DOWN'}, reconnects {int(rec.get(cam, 0))}")
    drops = {lb["where"]: v for lb, v in m.get("mocapd_drops_total", [])}
    if drops:
        lines.append("drops: " + ", ".join(f"{k} {int(v)}" for k, v in sorted(drops.items())))
    sinks: dict[str, dict[str, float]] = collections.defaultdict(dict)
    for lb, v in m.get("mocapd_sink_stat", []):
        sinks[lb["sink"]][lb["stat"]] = v
    for name, d in sorted(sinks.items()):
        lines.append(f"sink {name}: " + ", ".join(f"{k} {v:g}" for k, v in sorted(d.items())))
    return "\n".join(lines)
