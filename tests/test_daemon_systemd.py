"""The systemd unit, sysusers and udev files: required settings, and `systemd-analyze verify`."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).resolve().parent.parent / "systemd"


def _unit() -> dict[str, list[tuple[str, str]]]:
    out: dict[str, list[tuple[str, str]]] = {}
    sec = None
    for line in (SYSTEMD / "mocapd.service").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            sec = line.strip("[]")
            out[sec] = []
        else:
            k, v = line.split("=", 1)
            out[sec].append((k, v))
    return out


def test_unit_has_what_the_issue_asks():
    u = _unit()
    svc = dict(u["Service"])
    assert svc["Type"] == "notify" and "WatchdogSec" in svc and svc["Restart"] == "on-failure"
    assert svc["User"] == "mocapd" and set(svc["SupplementaryGroups"].split()) >= {"video", "dialout"}
    allow = {v.split()[0] for k, v in u["Service"] if k == "DeviceAllow"}
    assert allow >= {"char-video4linux", "char-ttyACM", "char-ttyUSB", "char-usb_device"}
    assert svc["ProtectSystem"] == "strict" and svc["NoNewPrivileges"] == "yes" and svc["StateDirectory"]
    assert "mocapd run --config" in svc["ExecStart"] and "kill -HUP" in svc["ExecReload"]


def test_sysusers_and_udev_rule():
    s = (SYSTEMD / "mocapd.sysusers.conf").read_text()
    assert "u mocapd" in s and "m mocapd video" in s and "m mocapd dialout" in s
    r = (SYSTEMD / "80-luxonis-oak.rules").read_text()
    assert 'ATTRS{idVendor}=="03e7"' in r and 'GROUP="video"' in r


@pytest.mark.skipif(not shutil.which("systemd-analyze"), reason="systemd-analyze not available")
def test_systemd_analyze_verify(tmp_path):
    exe = Path(sys.executable).parent / "mocapd"
    unit = tmp_path / "mocapd.service"
    unit.write_text((SYSTEMD / "mocapd.service").read_text().replace("/opt/mocapd/.venv/bin/mocapd", str(exe)))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    if "Failed to" in r.stderr and "bus" in r.stderr.lower():
        pytest.skip(f"systemd-analyze cannot run here: {r.stderr.strip()[:200]}")
    problems = [ln for ln in r.stderr.splitlines() if "mocapd.service" in ln]
    assert r.returncode == 0 and not problems, r.stderr




def test_the_unit_waits_longer_for_a_stop_than_the_daemon_takes():
    """TimeoutStopSec below daemon.shutdown_timeout_s would SIGKILL the daemon while it brings
    the sinks to their safe state and flushes the recording."""
    from mocapd.daemon.config import DaemonConfig

    svc = dict(_unit()["Service"])
    assert float(svc["TimeoutStopSec"]) >= DaemonConfig().shutdown_timeout_s + 5.0
