"""The daemon's zenoh session: publishers for ``<prefix>/state``, ``/sensors/wheels``,
``/sensors/imu``, ``/health``, the liveliness token ``<prefix>/alive``, and subscribers for
``<prefix>/cmd/torque``, ``/cmd/reset``, ``/cmd/start`` that hand raw payloads to callbacks.

Thin: no decoding, no policy (``commands.CommandGate`` and the daemon hold those).

A put releases the GIL and takes it back: with the daemon's switch interval
(``realtime.SWITCH_INTERVAL_S``, 1 ms) that costs the calling (CAN) thread at most that
much per message.

Commands: with ``poll_commands`` they wait in a ring channel per key (the newest
``COMMAND_RING`` kept; a command older than those is stale anyway) until ``poll`` hands them
to ``on_command`` on the caller's thread: the daemon polls from its CAN I/O thread between
frames, so no second Python thread takes the GIL 500 times a second (that hand-off cost more
than the command itself: 11 % of a core for 500 commands/s against 3 % for the same callbacks
doing nothing). Otherwise (listen-only) zenoh's thread calls ``on_command``."""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Callable
from typing import Any

import zenoh

__all__ = ["PUBLISHED", "ZenohLink", "close_within", "zenoh_config"]

PUBLISHED = ("state", "sensors/wheels", "sensors/imu", "health")
COMMANDS = ("cmd/torque", "cmd/reset", "cmd/start")
COMMAND_RING = 64  # commands kept per key between two polls


def zenoh_config(table: dict[str, Any]) -> zenoh.Config:
    """From ``[zenoh]``: a config file when ``config_file`` is set, else mode, connect and
    listen endpoints, multicast scouting and shared memory. Errors name the key."""
    if table.get("config_file"):
        try:
            return zenoh.Config.from_file(str(table["config_file"]))
        except Exception as exc:  # zenoh raises its own ZError
            raise ValueError(f"[zenoh] config_file {table['config_file']}: {exc}") from exc
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(table.get("mode", "peer")))
    if table.get("connect"):
        conf.insert_json5("connect/endpoints", json.dumps(list(table["connect"])))
    if table.get("listen"):
        conf.insert_json5("listen/endpoints", json.dumps(list(table["listen"])))
    conf.insert_json5("scouting/multicast/enabled",
                      json.dumps(bool(table.get("multicast_scouting", True))))
    conf.insert_json5("transport/shared_memory/enabled",
                      json.dumps(bool(table.get("shared_memory", False))))
    if table.get("username"):
        conf.insert_json5("transport/auth/usrpwd", json.dumps(
            {"user": table["username"], "password": table.get("password", "")}))
    return conf


class ZenohLink:
    def __init__(self, table: dict[str, Any], on_command: Callable[[str, bytes], None],
                 extra: tuple[str, ...] = (), poll_commands: bool = False) -> None:
        """``on_command(name, payload)`` is called for each put on
        ``<prefix>/cmd/torque|reset|start`` (name without the prefix): from ``poll`` with
        ``poll_commands``, else from zenoh's threads."""
        self.prefix = str(table.get("prefix", "krang")).strip("/")
        self.session = zenoh.open(zenoh_config(table))
        self._pubs = {name: self.session.declare_publisher(
            f"{self.prefix}/{name}",
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if name == "state" else zenoh.Priority.DATA,
            express=name == "state") for name in (*PUBLISHED, *extra)}
        self._subs = []
        self._rings: list[tuple[str, Any]] = []
        self._on_command = on_command
        for name in COMMANDS:
            key = f"{self.prefix}/{name}"
            if poll_commands:
                sub = self.session.declare_subscriber(
                    key, zenoh.handlers.RingChannel(COMMAND_RING))
                self._rings.append((name, sub))
            else:
                def handler(sample: zenoh.Sample, name: str = name) -> None:
                    on_command(name, sample.payload.to_bytes())
                sub = self.session.declare_subscriber(key, handler)
            self._subs.append(sub)
        self._token = self.session.liveliness().declare_token(f"{self.prefix}/alive")
        self.counts = {name: 0 for name in self._pubs} | {"put_errors": 0, "dropped": 0}
        self._closed = False
        self.on_put: Callable[[str, float], None] | None = None  # (name, frame time) after

    def poll(self) -> None:
        """With ``poll_commands``: every command received since the last poll to
        ``on_command``, in order per key (0.3 µs when there are none)."""
        if self._closed:
            return
        for name, sub in self._rings:
            while (sample := sub.try_recv()) is not None:
                self._on_command(name, sample.payload.to_bytes())

    def put(self, name: str, payload: bytes, frame_t: float | None = None) -> None:
        """Publish ``payload`` on ``<prefix>/<name>``; never raises. ``frame_t``: the frame
        time it came from, reported to ``on_put`` once it is out (latency)."""
        if self._closed:
            return
        try:
            self._pubs[name].put(payload)
            self.counts[name] += 1
        except Exception:  # a failing put must not stop the CAN path
            self.counts["put_errors"] += 1
            return
        if frame_t is not None and self.on_put is not None:
            self.on_put(name, frame_t)

    def close(self, timeout_s: float = 2.0) -> bool:
        """Undeclare everything and close the session, within ``timeout_s``: since zenoh 1.8
        an undeclare waits for running callbacks, and a wait that does not end must not
        hold the daemon's exit (the process's end closes the sockets anyway). False when
        it did not finish in time."""
        if self._closed:
            return True
        self._closed = True
        return close_within(self.session, [self._token, *self._subs, *self._pubs.values()],
                            timeout_s)


def close_within(session: zenoh.Session | None, entities: list[Any], timeout_s: float) -> bool:
    """Undeclare ``entities`` and close ``session`` (if given) on a helper thread, waiting
    at most ``timeout_s``."""
    def work() -> None:
        for e in entities:
            with contextlib.suppress(Exception):  # closing anyway
                e.undeclare()
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    th = threading.Thread(target=work, name="krang-zenoh-close", daemon=True)
    th.start()
    th.join(timeout_s)
    return not th.is_alive()
