"""Soak benchmark: ``mocapd run`` for a while with every output and client at once, sampled.

The daemon runs as its own process on the Pose2Sim demo clip (one view, looped at its
recorded 60 fps) with the MCAP recording (frames too), VMC to a UDP receiver here, the
WebSocket stream, the preview page, AMASS and BVH files, and six hardware outputs
(Maestro, Dynamixel and SSC-32 on pyserial ``loop://`` ports; ODrive, CubeMars and a DBC
message on python-can ``virtual`` buses, one channel each). Meanwhile this script:

- keeps one WebSocket client that reads every pose, one that connects and never reads
  (replaced every 60 s), and connects/disconnects another every ~2 s (every third one
  drops its TCP connection without a closing handshake);
- keeps one preview page client (``/ws``) that reads and one that never reads, and fetches
  the page now and then;
- scrapes ``/metrics`` every 5 s, asks the control socket for ``status`` every 3 s and
  sends ``estop`` + ``clear`` every 20 s;
- sends SIGHUP (a reload of the same config) every ``--reload-s`` seconds;
- samples the daemon's RSS (VmRSS), open fds and threads every ``--sample-s`` seconds.

It prints start / end / peak of each, the growth per hour extrapolated from a straight
line fitted to the second half of the samples (the first half is warm-up: model, numba
kernels, buffers), and the frames and poses the daemon processed.

    .venv/bin/python bench/soak.py [--seconds 120] [--reload-s 30] [--csv samples.csv]

Every listener is on a free port chosen per run (the metrics on port 0, found in the daemon's
``metrics.url``), so two soaks can run on one machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mocapd.configs import CONFIG_DIR
from mocapd.daemon.control import METRICS_URL_NAME

EXAMPLES = CONFIG_DIR / "examples"  # the DBC output drives the shipped example's pan_tilt_head.dbc



class Ports(NamedTuple):
    """The soak's listeners: free ports chosen per run (two soaks on one machine clashed on
    fixed ones); the metrics take any free port, read from the daemon's ``metrics.url``."""

    ws: int
    preview: int
    vmc: int


def free_ports() -> tuple[Ports, socket.socket]:
    """Two free TCP ports (WebSocket output, preview; free now, bound by the daemon moments
    later) and the soak's VMC receiver, bound here (its port is the VMC output's target)."""
    tcp = [socket.socket() for _ in range(2)]
    try:
        for t in tcp:  # (both held at once: two different ports)
            t.bind(("127.0.0.1", 0))
        ws, preview = (t.getsockname()[1] for t in tcp)
    finally:
        for t in tcp:
            t.close()
    vmc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vmc.bind(("127.0.0.1", 0))
    return Ports(ws, preview, vmc.getsockname()[1]), vmc


def _channel(joint: str, index: int, unit: str, neutral: float, lo: float, hi: float, extra: str = "") -> str:
    return (f'\n[[outputs.channels]]\nname = "{joint}"\nindex = {index}\njoint = "{joint}"\nangle = "euler_x"\n'
            f'unit = "{unit}"\noffset = {neutral}\nneutral = {neutral}\nmin = {lo}\nmax = {hi}\n'
            f"max_speed = 1000.0\n{extra}")


def write_config(d: Path, video: Path, tag: str, ports: Ports) -> Path:
    """The soak's config in ``d`` (listeners on ``ports``, metrics on any free port; CAN
    channels named after ``tag``)."""
    servo = lambda j, i: _channel(j, i, "us", 1500.0, 1000.0, 2000.0)  # noqa: E731
    parts = [f'''[[cameras]]
name = "cam01"
kind = "video"
path = "{video}"
realtime = true
loop = true

[recording]
enabled = true
dir = "{d / 'recordings'}"
jpeg_quality = 50

[metrics]
port = 0

[preview]
port = {ports.preview}

[[outputs]]
kind = "vmc"
udp_port = {ports.vmc}

[[outputs]]
kind = "websocket"
tcp_port = {ports.ws}

[[outputs]]
kind = "amass"
path = "{d / 'out' / 'take.npz'}"

[[outputs]]
kind = "bvh"
path = "{d / 'out' / 'take.bvh'}"

[[outputs]]
kind = "maestro"
port = "loop://"
protocol = "mini_multi"
rate_hz = 50.0
''', servo("l_elbow", 0), servo("r_elbow", 1), '''
[[outputs]]
kind = "dynamixel"
port = "loop://"
baudrate = 1000000
rate_hz = 50.0
''', _channel("l_knee", 1, "deg", 180.0, 90.0, 270.0), '''
[[outputs]]
kind = "ssc32"
port = "loop://"
baudrate = 115200
rate_hz = 30.0
''', servo("l_shoulder", 0), f'''
[[outputs]]
kind = "odrive"
interface = "virtual"
port = "{tag}-odrive"
''', _channel("r_knee", 3, "turns", 0.0, -1.0, 1.0), f'''
[[outputs]]
kind = "cubemars"
interface = "virtual"
port = "{tag}-cubemars"
''', _channel("l_knee", 1, "rad", 0.0, -1.0, 1.0), f'''
[[outputs]]
kind = "dbc"
interface = "virtual"
port = "{tag}-dbc"
dbc = "{EXAMPLES / 'pan_tilt_head.dbc'}"
message = "HeadCmd"
static_signals = {{ Enable = 1.0 }}
''', _channel("l_knee", 0, "deg", 0.0, -90.0, 90.0, 'signal = "Pan"\n')]
    d.mkdir(parents=True, exist_ok=True)
    p = d / "soak.toml"
    p.write_text("".join(parts))
    return p


# ------------------------------------------------------------------ the daemon's process
def sample(pid: int) -> tuple[float, int, int] | None:
    """(RSS MiB, open fds, threads) of a process, None once it is gone."""
    try:
        st = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    f = dict(line.split(":", 1) for line in st.splitlines() if ":" in line)
    return int(f["VmRSS"].split()[0]) / 1024.0, fds, int(f["Threads"])


def scrape(url: str) -> dict[str, float]:
    """A few numbers of the daemon's /metrics (``url``: http://host:port/metrics, as its
    ``metrics.url`` says): frames, poses, the deepest sink queue, drops."""
    from mocapd.daemon.metrics import scrape as _scrape

    m = _scrape(url, timeout=3.0)
    out = {"frames": sum(v for _, v in m.get("mocapd_camera_frames_total", [])),
           "poses": sum(v for _, v in m.get("mocapd_poses_published_total", [])),
           "drops": sum(v for _, v in m.get("mocapd_drops_total", []))}
    q = [v for lb, v in m.get("mocapd_sink_stat", []) if lb.get("stat") == "queue"]
    out["max_queue"] = max(q, default=0.0)
    out["ws_clients"] = sum(v for lb, v in m.get("mocapd_sink_stat", []) if lb.get("stat") == "clients")
    return out


def control(path: Path, cmd: str) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(3.0)
        s.connect(str(path))
        s.sendall((json.dumps({"cmd": cmd}) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf or b"{}")


# ------------------------------------------------------------------ clients
class Clients:
    """Every client of the soak on one asyncio loop in a thread (counts in ``n``)."""

    def __init__(self, ports: Ports, vmc: socket.socket) -> None:
        self.ports, self._vmc_sock = ports, vmc
        self.n = {"ws_poses": 0, "ws_connects": 0, "ws_aborts": 0, "stalled": 0, "preview_msgs": 0,
                  "page_gets": 0, "vmc_packets": 0, "errors": 0}
        self.stop = threading.Event()
        self._t = threading.Thread(target=lambda: asyncio.run(self._main()), name="clients", daemon=True)

    def start(self) -> None:
        self._t.start()

    def join(self, timeout: float) -> None:
        self.stop.set()
        self._t.join(timeout)

    async def _forever(self, fn, pause: float) -> None:
        while not self.stop.is_set():
            try:
                await fn()
            except Exception:  # noqa: BLE001 - the daemon is reloading, or the client was cut off
                self.n["errors"] += 1
            await asyncio.sleep(pause)

    async def _reader(self) -> None:
        from websockets.asyncio.client import connect

        async with connect(f"ws://127.0.0.1:{self.ports.ws}/", open_timeout=5) as ws:
            while not self.stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                self.n["ws_poses"] += '"pose"' in m[:20]

    async def _stalled(self, url: str, key: str) -> None:
        from websockets.asyncio.client import connect

        ws = await connect(url, open_timeout=5, max_queue=4)
        self.n[key] += 1
        try:
            for _ in range(600):  # never reads; replaced after 60 s
                if self.stop.is_set():
                    break
                await asyncio.sleep(0.1)
        finally:
            ws.transport.abort()

    async def _churn(self) -> None:
        from websockets.asyncio.client import connect

        ws = await connect(f"ws://127.0.0.1:{self.ports.ws}/", open_timeout=5)
        self.n["ws_connects"] += 1
        for _ in range(3):
            await asyncio.wait_for(ws.recv(), 2.0)
        if self.n["ws_connects"] % 3 == 0:
            ws.transport.abort()  # gone without a closing handshake
            self.n["ws_aborts"] += 1
        else:
            await ws.close()

    async def _preview(self) -> None:
        from websockets.asyncio.client import connect

        async with connect(f"ws://127.0.0.1:{self.ports.preview}/ws", open_timeout=5, max_size=None) as ws:
            while not self.stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                self.n["preview_msgs"] += 1

    async def _page(self) -> None:
        def get():
            with urllib.request.urlopen(f"http://127.0.0.1:{self.ports.preview}/", timeout=3) as r:
                r.read()

        await asyncio.to_thread(get)
        self.n["page_gets"] += 1

    async def _vmc(self) -> None:
        s = self._vmc_sock  # (bound since the config was written: the daemon's target)
        s.setblocking(False)
        loop = asyncio.get_running_loop()
        while not self.stop.is_set():
            try:
                await asyncio.wait_for(loop.sock_recv(s, 65536), 1.0)
                self.n["vmc_packets"] += 1
            except TimeoutError:
                pass

    async def _main(self) -> None:
        await asyncio.gather(
            self._forever(self._reader, 1.0),
            self._forever(lambda: self._stalled(f"ws://127.0.0.1:{self.ports.ws}/", "stalled"), 1.0),
            self._forever(self._churn, 2.0),
            self._forever(self._preview, 1.0),
            self._forever(lambda: self._stalled(f"ws://127.0.0.1:{self.ports.preview}/ws", "stalled"), 1.0),
            self._forever(self._page, 10.0),
            self._forever(self._vmc, 0.5),
        )


# ------------------------------------------------------------------ run
def mocapd_command() -> list[str]:
    exe = Path(sys.executable).with_name("mocapd")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from mocapd.daemon.cli import main; sys.exit(main())"]


def growth_per_hour(t: np.ndarray, v: np.ndarray) -> float:
    """Slope of a straight line through the second half of the samples, per hour."""
    h = len(t) // 2
    if len(t) - h < 3:
        return float("nan")
    return float(np.polyfit(t[h:], v[h:], 1)[0] * 3600.0)


def run(a) -> int:
    from mocapd.daemon.datasets import pose2sim_videos

    work = Path(tempfile.mkdtemp(prefix="mocapd-soak-"))
    rundir = work / "run"
    rundir.mkdir(mode=0o700)
    ports, vmc = free_ports()
    cfg = write_config(work, pose2sim_videos()[0], f"soak{os.getpid()}", ports)
    url_file = rundir / METRICS_URL_NAME  # ([metrics] port = 0: the daemon notes where it listens)
    log_path = work / "daemon.log"
    env = {**os.environ, "MOCAPD_RUNTIME_DIR": str(rundir)}
    logf = open(log_path, "wb")
    proc = subprocess.Popen([*mocapd_command(), "run", "--config", str(cfg)], stdout=logf, stderr=subprocess.STDOUT,
                            env=env)
    sock = rundir / "control.sock"
    clients = Clients(ports, vmc)
    url = ""
    rows: list[tuple[float, float, int, int]] = []
    last_m: dict[str, float] = {}
    max_queue = 0.0
    hups = estops = statuses = 0
    ok = True
    try:
        end_ready = time.monotonic() + 120
        while time.monotonic() < end_ready:  # up once the metrics answer and a frame came
            if proc.poll() is not None:
                raise RuntimeError(f"the daemon ended at start-up (exit {proc.returncode}); see {log_path}")
            try:
                url = url or url_file.read_text().strip()
                if scrape(url)["poses"] > 0:
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            time.sleep(0.5)
        clients.start()
        t0 = time.monotonic()
        nxt = {"sample": t0, "status": t0 + 3, "estop": t0 + 20, "hup": t0 + a.reload_s, "metrics": t0}
        while (now := time.monotonic()) < t0 + a.seconds:
            if proc.poll() is not None:
                print(f"the daemon ended (exit {proc.returncode}); see {log_path}", file=sys.stderr)
                ok = False
                break
            if now >= nxt["sample"]:
                nxt["sample"] += a.sample_s
                s = sample(proc.pid)
                if s is not None:
                    rows.append((now - t0, *s))
            if now >= nxt["metrics"]:
                nxt["metrics"] += 5.0
                try:
                    last_m = scrape(url)
                    max_queue = max(max_queue, last_m["max_queue"])
                except Exception:  # noqa: BLE001 - mid-reload
                    pass
            try:
                if now >= nxt["status"]:
                    nxt["status"] += 3.0
                    control(sock, "status")
                    statuses += 1
                if now >= nxt["estop"]:
                    nxt["estop"] += 20.0
                    control(sock, "estop")
                    control(sock, "clear")
                    estops += 1
            except OSError:
                pass
            if a.reload_s > 0 and now >= nxt["hup"]:
                nxt["hup"] += a.reload_s
                proc.send_signal(signal.SIGHUP)
                hups += 1
            time.sleep(0.05)
        try:
            last_m = scrape(url)
        except Exception:  # noqa: BLE001
            pass
    finally:
        clients.join(5.0)
        vmc.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        logf.close()
    text = log_path.read_text(errors="replace")
    reloads = text.count("reloading config")
    crashed = text.count("Traceback")
    if a.csv:
        with open(a.csv, "w") as f:
            f.write("t_s,rss_mib,fds,threads\n")
            f.writelines(f"{t:.1f},{r:.1f},{fd},{th}\n" for t, r, fd, th in rows)
    if not rows:
        print(f"no samples; see {log_path}")
        return 1
    arr = np.array(rows, dtype=np.float64)
    t = arr[:, 0]
    print(f"soak: mocapd run, {t[-1]:.0f} s, {os.cpu_count()} CPU cores, load average "
          f"{os.getloadavg()[0]:.1f}; {len(rows)} samples every {a.sample_s:g} s; "
          f"{hups} SIGHUP ({reloads} reloads), {estops} estop+clear, {statuses} status")
    print(f"{'':<10}{'start':>10}{'end':>10}{'peak':>10}{'growth/h (2nd half)':>22}")
    for i, (name, fmt) in enumerate((("RSS MiB", "{:.1f}"), ("fds", "{:.0f}"), ("threads", "{:.0f}")), start=1):
        v = arr[:, i]
        g = growth_per_hour(t, v)
        print(f"{name:<10}{fmt.format(v[0]):>10}{fmt.format(v[-1]):>10}{fmt.format(v.max()):>10}{g:>+22.1f}")
    if t[-1] < 600:
        print("(under 10 minutes the second half is still mostly warm-up: model, kernels, allocator)")
    n = clients.n
    print(f"daemon: {last_m.get('frames', 0):.0f} camera frames, {last_m.get('poses', 0):.0f} poses published, "
          f"{last_m.get('drops', 0):.0f} dropped in the stages; deepest sink queue seen {max_queue:.0f}")
    print(f"clients: {n['ws_poses']} WebSocket poses read, {n['ws_connects']} connect/disconnects "
          f"({n['ws_aborts']} cut off), {n['stalled']} non-reading clients, {n['preview_msgs']} preview messages, "
          f"{n['page_gets']} page loads, {n['vmc_packets']} VMC packets, {n['errors']} client errors")
    if crashed:
        print(f"the daemon's log has {crashed} traceback(s): {log_path}")
    if a.keep or crashed or not ok:
        print(f"kept: {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if ok and proc.returncode == 0 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="how long to run (after start-up)")
    ap.add_argument("--sample-s", type=float, default=2.0, help="sampling period")
    ap.add_argument("--reload-s", type=float, default=30.0, help="SIGHUP period (0: none)")
    ap.add_argument("--csv", default=None, help="write the samples here")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (config, log, files)")
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
