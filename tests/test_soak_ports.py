"""bench/soak.py on free ports: two soaks on one machine (or a soak beside another program
on 18479) clashed on the fixed ports 18478, 18479, 19478 and 39541."""

from __future__ import annotations

import socket
import sys
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from scripts import load_script  # noqa: E402


def test_two_soak_configs_take_free_ports_and_the_metrics_any_port(tmp_path):
    soak = load_script("bench/soak.py", "soak_bench")
    held = socket.socket()  # the old fixed WebSocket port, taken by another soak
    held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        held.bind(("127.0.0.1", 18479))
    except OSError:
        pass  # (taken already: the same case)
    seen = []
    try:
        for run in ("a", "b"):
            ports, vmc = soak.free_ports()
            seen.append(ports)
            cfg = tomllib.loads(soak.write_config(tmp_path / run, tmp_path / "v.mp4", run, ports).read_text())
            assert cfg["metrics"]["port"] == 0  # the daemon notes its address in metrics.url
            outs = {o["kind"]: o for o in cfg["outputs"]}
            assert cfg["preview"]["port"] == ports.preview and outs["websocket"]["tcp_port"] == ports.ws
            assert outs["vmc"]["udp_port"] == ports.vmc == vmc.getsockname()[1]  # the soak's receiver, bound
            for port in (ports.ws, ports.preview):  # free as the daemon will bind them
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port))
            vmc.close()
    finally:
        held.close()
    assert 18479 not in {seen[0].ws, seen[1].ws} and len({seen[0].ws, seen[0].preview}) == 2
