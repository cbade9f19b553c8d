"""``mocapd person``: whom the running daemon follows with several people in view, and the
operator's switch: ``--next`` (follow someone else), ``--reacquire`` (forget the person and
choose again by the start rule: the one most views agree on, ties to the one nearest the
middle of the capture volume).

Talks to the daemon's control socket (see :mod:`mocapd.daemon.control`), found as ``mocapd
estop`` finds it. ``--next`` / ``--reacquire`` ask, then read the daemon's status until the
request is decided (``--wait`` seconds at most; a ``next`` takes up to
``mocapd.daemon.pipeline.PERSON_SWITCH_S`` of the capture's time) and print the outcome.
Exit status 0 when the daemon answered and did what was asked (a switch, a person chosen
again), and for the plain status; 1 when none is running, the socket's folder or its server is
not to be trusted, it refused the request (one camera, no calibrated rig: no person check), a
``--next`` found nobody else (the rig keeps its person), a ``--reacquire`` found nobody, a later
request replaced this one, or no outcome came within ``--wait``.
"""

from __future__ import annotations

import json
import sys
import time

from mocapd.daemon.control import SERVICE_SOCKET, ask_daemon, send_command, socket_path
from mocapd.daemon.errors import ConfigError, DeviceNotAvailable

POLL_S = 0.1  # how often the outcome is asked for while waiting


def add_arguments(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--next", action="store_true",
                   help="follow another person than the current one (one that at least two views agree on); "
                        "with nobody else in view the daemon keeps its person and says so")
    g.add_argument("--reacquire", action="store_true",
                   help="forget the followed person: every view and the rig pick again as at start")
    p.add_argument("--wait", type=float, default=5.0,
                   help="seconds to wait for the outcome of --next / --reacquire (0: only ask; default 5)")
    p.add_argument("--socket", default=None,
                   help=f"control socket (default {socket_path()}; when no daemon answers there, the "
                        f"system service's {SERVICE_SOCKET})")
    p.add_argument("--json", action="store_true", help="print the daemon's last reply as JSON")


def describe(person: dict) -> str:
    """One line for the operator: whom the rig follows (where, in which views), and what is pending."""
    if not person.get("check"):
        return f"no person check: {person.get('off') or 'off'}"
    at = person.get("followed")
    if at:
        line = (f"following the person at ({', '.join(f'{float(x):.2f}' for x in at)}) m, seen by "
                f"{', '.join(person.get('views') or []) or 'no view now'}")
    else:
        line = "following nobody (no two views agree on anyone)"
    if person.get("pending"):
        line += f"; a '{person['pending']}' request in progress"
    last = person.get("last")
    if last:
        line += f"; last request ({last.get('id')}, {last.get('action')}): {last.get('message')}"
    return line


def main(args) -> int:
    action = "next" if args.next else "reacquire" if args.reacquire else None
    if not args.wait >= 0:  # (NaN too)
        raise ConfigError(f"--wait {args.wait}: seconds, 0 or more")
    reply = ask_daemon("person", "person", args.socket, action=action) if action else \
        ask_daemon("person", "status", args.socket)
    if reply is None:
        return 1
    if action is None:
        person = reply.get("person")
        if args.json:
            print(json.dumps(reply, indent=2))
        elif person is None:  # a daemon still building its pipeline (or of a version before this)
            print("no person reported (the daemon may still be starting)")
        else:
            print(describe(person))
        return 0
    requested = reply.get("requested")
    if not isinstance(requested, dict) or "id" not in requested:
        print(f"mocapd person: the daemon took no {action} request (its reply has no request id: "
              "a mocapd of another version?)", file=sys.stderr)
        return 1
    rid = int(requested["id"])
    checked = (reply.get("person") or {}).get("sets_checked")  # (to tell "no set to take it on" apart)
    end = time.monotonic() + args.wait
    last = (reply.get("person") or {}).get("last")
    while args.wait > 0 and not (last and int(last.get("id", 0)) >= rid) and time.monotonic() < end:
        time.sleep(POLL_S)
        try:
            reply = send_command("status", args.socket)
        except DeviceNotAvailable as e:
            print(f"mocapd person: request {rid} ({action}) sent, then: {e}", file=sys.stderr)
            return 1
        last = (reply.get("person") or {}).get("last")
    if args.json:
        print(json.dumps(reply, indent=2))
    if args.wait == 0:
        if not args.json:
            print(f"person {action}: requested (request {rid}); `mocapd person` tells the outcome")
        return 0
    if not (last and int(last.get("id", 0)) >= rid):
        now_checked = (reply.get("person") or {}).get("sets_checked")
        why = ("are frame sets coming? see mocapd status" if checked is None or now_checked is None
               or now_checked > checked else
               "no frame set of two or more calibrated views came meanwhile, and the person check runs only on "
               "those: see mocapd status, mocapd_sets_fused_total{views}")
        print(f"mocapd person: request {rid} ({action}) not decided within {args.wait:g} s ({why})", file=sys.stderr)
        return 1
    if int(last["id"]) > rid:
        print(f"mocapd person: request {rid} ({action}) was replaced by a later one (request {last['id']}, "
              f"{last.get('action')}): {last.get('message')}", file=sys.stderr)
        return 1
    if last.get("result") in ("switched", "reacquired"):
        if not args.json:
            print(f"person {action}: {last.get('message')}")
        return 0
    print(f"mocapd person: {action}: {last.get('message')}", file=sys.stderr)
    return 1
