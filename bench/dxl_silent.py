"""Dynamixel chain with one silent servo: what its health reads cost the live servos' ticks.

A 6-servo chain at 57600 baud on a pseudo-terminal, answering at wire speed on a simulated
clock shared with the driver (``WireSpeedServoBus``, a fake the tests share in
tests/outputs_common.py: a Sync Read on the wire for its bytes' time, then each servo in turn
after the 500 us return delay). One servo is silent (its power off) from the start; the sink
ticks at ``--rate`` for ``--seconds``, then the servo's power comes back (torque off, as after
a power loss) and the run goes on until it is enabled again.

Times are on the chain's clock: a tick's duration is what the driver waited in it for the bus
(its computation is not counted, so the numbers do not move with the machine's load). Prints,
per case (``--phases`` runs, the power back a quarter period later in each): tick duration p50 /
p99 / max once the servo has been reported silent, ticks longer than a period, when it was
reported, how many other servos were reported silent with it, and the time from its power
coming back to the driver noticing it (the sink's reconnect) and to its torque being on again
(median / max over the runs).

    .venv/bin/python bench/dxl_silent.py [--rate 60] [--baud 57600] [--seconds 6] [--silent 6]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

# the chain is the tests' fake (tests/outputs_common.py, a helper module, no test module): one
# simulator for both, until it is a first-class fake of the package that both import
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def run_case(rate: float, baud: int, seconds: float, silent: int, chained: bool, n: int = 6) -> dict:
    from outputs_common import WireSpeedServoBus, channels, make_pose

    from mocapd.daemon.config import OutputConfig
    from mocapd.daemon.sinks import HardwareSink
    from mocapd.drivers.outputs import hardware
    from mocapd.drivers.outputs.hardware import make_driver
    from mocapd.drivers.outputs.retarget import Retargeter

    bus = WireSpeedServoBus(list(range(1, n + 1)), baud)
    bus.chained = chained
    bus.silent.add(silent)
    cfg = OutputConfig(kind="dynamixel", port=bus.port, baudrate=baud, channels=channels("dynamixel", n),
                       ramp_s=0.1, rate_hz=rate)
    s = HardwareSink(cfg, make_driver(cfg), Retargeter(cfg.channels))
    bus.sent = lambda: s.driver.link.bytes_sent
    saved = hardware.time
    hardware.time = type("Clock", (), {"monotonic": staticmethod(bus.monotonic), "sleep": staticmethod(bus.sleep)})
    pose = make_pose(np.full((24, 3), 0.3))
    dt = 1.0 / rate
    ticks: list[tuple[float, float]] = []  # (start, duration) on the chain's clock
    reported = back_at = noticed = enabled = wrongly = None
    k = 0
    try:
        while True:
            slot = k * dt
            if bus.now < slot:
                bus.sleep(slot - bus.now)
            start = bus.now
            s.submit(pose)
            s._tick(start)
            ticks.append((start, bus.now - start))
            bus._take_what_was_written()
            k += 1
            if reported is None and f"id {silent}:" in s.stats()["device_fault"]:
                reported = bus.now
            if back_at is None and start >= seconds:
                back_at = bus.now
                wrongly = sum(1 for i in range(1, n + 1) if i != silent and ("silent", i) in s.driver.device_faults)
                bus.silent.discard(silent)
                bus.torque[silent] = 0  # (its power back)
            elif back_at is not None:
                if noticed is None and not s.connected:  # (the driver's "answers again": the sink reconnects)
                    noticed = bus.now
                if noticed is not None and bus.torque[silent]:
                    enabled = bus.now
                    break
                if bus.now > back_at + 10.0:
                    break
    finally:
        hardware.time = saved
        s._shutdown(0.1)
        bus.close()
    since = 1.0 if reported is None else reported  # (never reported: from the third read on)
    steady = np.array([d for t, d in ticks if since + 0.1 <= t < (back_at or 1e9)])
    return {"steady": steady, "dt": dt, "reported": reported, "wrongly": wrongly,
        "notice": None if noticed is None else noticed - back_at,
        "enabled": None if enabled is None else enabled - back_at}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--baud", type=int, default=57600)
    ap.add_argument("--seconds", type=float, default=6.0, help="silent this long, then its power comes back")
    ap.add_argument("--silent", type=int, nargs="*", default=[6, 3, 1], help="the silent servo's id (1..6), a case each")
    ap.add_argument("--phases", type=int, default=4, help="runs a case, its power back a quarter period later each")
    a = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # (the sink's warnings of the silent servo: one a case)
    print(f"6 servos, {a.baud} baud, {a.rate:g} Hz, one silent for {a.seconds:g} s; chain clock, ms")
    print(f"{'silent id':>9} {'chain':>9} {'p50':>6} {'p99':>6} {'max':>6} {'>period':>9} {'reported':>9} "
          f"{'others reported':>15} {'noticed med/max':>15} {'enabled med/max':>15}")

    def ms(v):
        if any(x is None for x in v):
            return "-"
        return f"{1e3 * v[0]:.0f}" if len(v) == 1 else f"{1e3 * np.median(v):.0f}/{1e3 * max(v):.0f}"

    for chained in (False, True):
        for sid in a.silent:
            runs = [run_case(a.rate, a.baud, a.seconds + k * 0.5 / a.phases, sid, chained) for k in range(a.phases)]
            r = runs[0]
            st = np.concatenate([x["steady"] for x in runs])
            p50, p99, mx = (np.percentile(st, 50), np.percentile(st, 99), st.max()) if len(st) else (0, 0, 0)
            print(f"{sid:>9} {'stops' if chained else 'answers':>9} {1e3 * p50:>6.1f} {1e3 * p99:>6.1f} "
                  f"{1e3 * mx:>6.1f} {int((st > r['dt']).sum()):>4}/{len(st):<4} {ms([r['reported']]):>9} "
                  f"{max(x['wrongly'] or 0 for x in runs):>15} {ms([x['notice'] for x in runs]):>15} "
                  f"{ms([x['enabled'] for x in runs]):>15}")
    print("chain 'answers': a servo after a silent one in the Sync Read's id list still answers; 'stops': it does "
          "not (ROBOTIS: DynamixelSDK issue #364); reported '-': never (every servo silent: the sink reconnects)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
