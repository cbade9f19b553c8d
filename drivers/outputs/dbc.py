"""Generic DBC-driven CAN output: channels write named signals of one message.

The config names the DBC file, the message and, per channel, its signal;
``static_signals`` fixes the message's other signals (the rest default to 0
or their DBC initial value). Encoding goes through cantools, which also checks
the signals' ranges and scaling.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from mocapd.daemon.errors import ConfigError


class DbcEncoder:
    def __init__(self, dbc_path: str | Path, message: str, signals: Sequence[str],
                 static: Mapping[str, float] | None = None) -> None:
        import cantools

        try:
            self.db = cantools.database.load_file(str(dbc_path))
        except (OSError, Exception) as e:  # cantools raises its own ParseError types
            raise ConfigError(f"{dbc_path}: cannot load DBC: {e}") from e
        try:
            self.msg = self.db.get_message_by_name(message)
        except KeyError as e:
            raise ConfigError(f"{dbc_path}: no message {message!r}") from e
        names = {s.name for s in self.msg.signals}
        unknown = [s for s in list(signals) + list(static or {}) if s not in names]
        if unknown:
            raise ConfigError(f"{dbc_path}: message {message} has no signal(s) {unknown} (has {sorted(names)})")
        self.signals = list(signals)
        self.base = {}
        for s in self.msg.signals:
            init = s.raw_initial if getattr(s, "raw_initial", None) is not None else 0
            self.base[s.name] = s.scale * init + s.offset if init else (s.minimum if s.minimum and s.minimum > 0 else 0)
        self.base.update(static or {})
        self.frame_id = self.msg.frame_id
        self.is_extended_id = self.msg.is_extended_frame

    def encode(self, values: Sequence[float]) -> bytes:
        data = dict(self.base)
        for s, v in zip(self.signals, values, strict=True):
            data[s] = float(v)
        return bytes(self.msg.encode(data))

    def decode(self, payload: bytes) -> dict:
        return dict(self.msg.decode(payload))
