"""`krang run --foxglove`: the daemon's channels served live to the Foxglove app over its
WebSocket protocol (foxglove-sdk's server), the same topics, JSON payloads and JSON schemas
as the MCAP log (``messages.SCHEMAS``), so a layout made on a log works live and back.

    krang run --sim --foxglove            # then in Foxglove: open connection, ws://localhost:8765

Served: ``/state``, ``/sensors/wheels``, ``/sensors/imu`` (as published on zenoh: every
``sensors_every``-th sample) and ``/health``. The raw CAN frames stay in the log: 7,000
frames/s over a WebSocket are more than a viewer needs. A message costs the CAN path 0.55 µs
with nobody subscribed and 1.4 µs with one viewer (the SDK sends from its own threads); a
failing log call is counted, never raised into the CAN path.
"""

from __future__ import annotations

import json
import time
from typing import Any

from krang_hw.app import messages

__all__ = ["LIVE_TOPICS", "FoxgloveLive"]

LIVE_TOPICS = ("state", "sensors/wheels", "sensors/imu", "health")


class FoxgloveLive:
    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        """``port`` 0: a free one (``port`` says which)."""
        import foxglove

        self._ctx = foxglove.Context()
        self._server = foxglove.start_server(name="krang", host=host, port=port,
                                             context=self._ctx)
        self._channels: dict[str, Any] = {}
        for topic in LIVE_TOPICS:
            schema = messages.SCHEMAS[topic]
            self._channels[topic] = foxglove.Channel(
                f"/{topic}", message_encoding="json", context=self._ctx,
                schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                       data=json.dumps(schema).encode()))
        self.counts = {"messages": 0, "errors": 0}

    @property
    def port(self) -> int:
        return int(self._server.port)

    def put(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """``payload``: the JSON message as the log has it; other topics are ignored."""
        ch = self._channels.get(topic)
        if ch is None:
            return
        try:
            ch.log(payload, log_time=log_time_ns if log_time_ns is not None else time.time_ns())
            self.counts["messages"] += 1
        except Exception:
            self.counts["errors"] += 1

    def close(self) -> None:
        self._server.stop()
