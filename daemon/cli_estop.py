"""``mocapd estop``: latch (or ``--clear``) the emergency stop of the running daemon.

Talks to the daemon's control socket (see :mod:`mocapd.daemon.control`).
Exit status 0 when the daemon answered and did what was asked; 1 when none is running, the
socket's folder or its server is not to be trusted (another user's folder, one others can
write: the reason on stderr), it refused the request, or it refused a ``--clear`` (an e-stop input still active: the e-stop stays
latched, the reason on stderr).
The same latch is tripped by ``kill -USR1 <pid>``.
"""

from __future__ import annotations

import json
import sys

from mocapd.daemon.control import SERVICE_SOCKET, ask_daemon, socket_path


def add_arguments(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--clear", action="store_true", help="clear a latched e-stop (motion resumes with a ramp)")
    g.add_argument("--status", action="store_true", help="only print whether the e-stop is latched")
    p.add_argument("--socket", default=None,
                   help=f"control socket (default {socket_path()}; when no daemon answers there, the "
                        f"system service's {SERVICE_SOCKET})")
    p.add_argument("--json", action="store_true", help="print the daemon's whole reply as JSON")


def main(args) -> int:
    cmd = "clear" if args.clear else "status" if args.status else "estop"
    reply = ask_daemon("estop", cmd, args.socket)
    if reply is None:
        return 1
    if args.json:
        print(json.dumps(reply, indent=2))
    else:
        state = "LATCHED" if reply["estop"] else "clear"
        why = f" ({reply['reason']})" if reply.get("reason") else ""
        print(f"e-stop {state}{why}; {len(reply.get('sinks', {}))} sink(s)")
    # a clear the daemon did not take (an e-stop input still active): answered, but refused
    if args.clear and (reply.get("cleared") is False or reply.get("estop")):
        print(f"mocapd estop: clear refused: {reply.get('reason') or 'the e-stop is still latched'}",
              file=sys.stderr)
        return 1
    return 0
