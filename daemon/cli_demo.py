"""``mocapd demo``: see mocapd.daemon.demo."""

from mocapd.daemon.demo import add_arguments, main

__all__ = ["add_arguments", "main"]
