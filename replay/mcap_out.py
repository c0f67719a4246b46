"""The replay's MCAP output: ``/state`` at every estimate, ``/health`` at 10 Hz of log time
and ``/innovations`` (per sensor update: y, S's diagonal, NIS, accepted), each a JSON
channel with its JSON schema, so Foxglove plots them as they are. Log time is the frame
clock (ns since the epoch, as recorded); zstd chunks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from replay.engine import STATE_COLUMNS, Row

__all__ = ["STATE_SCHEMA", "ReplayMcap"]

_NUM = {"type": "number"}
STATE_SCHEMA: dict[str, Any] = {
    "title": "krang.State",
    "description": "EKF estimate: t s (log clock), x m, psi rad, phi rad, xdot m/s, "
                   "psidot rad/s, phidot rad/s and their standard deviations",
    "type": "object",
    "properties": {**{c: _NUM for c in STATE_COLUMNS}, "ok": {"type": "boolean"},
                   "torque_source": {"type": "string"}},
}
HEALTH_SCHEMA: dict[str, Any] = {
    "title": "krang.ReplayHealth",
    "description": "per sensor: updates, gated, mean NIS so far; filter flags",
    "type": "object",
    "properties": {"t": _NUM, "sensors": {"type": "object"}, "flags": {"type": "object"}},
}
INNOVATION_SCHEMA: dict[str, Any] = {
    "title": "krang.Innovation",
    "description": "one sensor update: innovation y (sensor units), diagonal of its "
                   "covariance S, NIS = y' S^-1 y, accepted (false: gated)",
    "type": "object",
    "properties": {"t": _NUM, "sensor": {"type": "string"},
                   "y": {"type": "array", "items": _NUM}, "s": {"type": "array", "items": _NUM},
                   "nis": _NUM, "accepted": {"type": "boolean"}},
}


def _plain(v: Any) -> Any:
    """numpy scalars and arrays as JSON values."""
    import numpy as np

    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


class ReplayMcap:
    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        self._fh: IO[bytes] = Path(path).open("wb")  # noqa: SIM115 (closed by close())
        self.w = Writer(self._fh, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="krang-hw replay")
        self._ch = {}
        for topic, schema in (("/state", STATE_SCHEMA), ("/health", HEALTH_SCHEMA),
                              ("/innovations", INNOVATION_SCHEMA)):
            sid = self.w.register_schema(schema["title"], "jsonschema",
                                         json.dumps(schema).encode())
            self._ch[topic] = self.w.register_channel(topic, "json", sid)
        if metadata:
            self.w.add_metadata("krang-replay", metadata)
        self._next_health: float | None = None

    def _put(self, topic: str, t_abs: float, payload: dict[str, Any]) -> None:
        ns = round(t_abs * 1e9)
        self.w.add_message(self._ch[topic], log_time=ns, publish_time=ns,
                           data=json.dumps(payload, default=_plain).encode())

    def state(self, row: Row, t0: float) -> None:
        d: dict[str, Any] = {"t": t0 + row.t}  # the frame clock, as the daemon's /state
        for i, c in enumerate(STATE_COLUMNS[1:7]):
            d[c] = float(row.state[i])
        for i, c in enumerate(STATE_COLUMNS[7:]):
            d[c] = float(row.sigma[i])
        d["ok"] = row.ok
        d["torque_source"] = row.torque_source
        self._put("/state", t0 + row.t, d)

    def innovation(self, t_abs: float, sensor: str, y: list[float], s: list[float],
                   nis: float, accepted: bool) -> None:
        self._put("/innovations", t_abs, {"t": t_abs, "sensor": sensor, "y": y, "s": s,
                                          "nis": nis, "accepted": accepted})

    def health_due(self, t_abs: float) -> bool:
        """0.1 s of log time has passed since the last /health."""
        return self._next_health is None or t_abs >= self._next_health

    def health(self, t_abs: float, payload: dict[str, Any]) -> None:
        self._next_health = t_abs + 0.1
        self._put("/health", t_abs, payload)

    def close(self) -> None:
        self.w.finish()
        self._fh.close()
