"""``mocapd replay``: see mocapd.daemon.replay."""

from mocapd.daemon.replay import add_arguments, main

__all__ = ["add_arguments", "main"]
