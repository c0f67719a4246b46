"""The daemon's MCAP log: a bounded queue in front of one writer thread, so writing never
blocks the CAN path (a full queue drops the record and counts it, never silently). The
queue is a deque the writer drains in bursts every few ms: no lock, no wake-up per record
(a ``queue.Queue`` cost the CAN thread several µs and a GIL hand-off per record).

The writer is foxglove-sdk's (Rust; the files are read back with the ``mcap`` package in the
tests and by replay). Every channel is JSON with its JSON schema (``messages.SCHEMAS``),
chunks are zstd; the writer flushes (finishes the chunk, writes it, fsyncs) at least every
``flush_s``, so a SIGKILL loses at most that much. A new file starts beyond
``rotate_bytes`` or ``rotate_s``; each file begins with the metadata records (configuration,
versions, git revision).

A directory that cannot be written, or a full disk, does not stop the robot: the error is in
``status()`` (the daemon puts it on ``krang/health``), records are dropped and counted while
it lasts, and a new file is tried every ``retry_s``.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from krang_hw.app import messages
from krang_hw.app.realtime import PauseSignal

__all__ = ["McapLog"]

# what a failing write raises: the file's own OSError, or foxglove's writer's RuntimeError
# ("FoxgloveError: MCAP error: I/O error ...")
_WRITE_ERRORS = (OSError, RuntimeError)
DRAIN_S = 0.005  # the writer drains the queue this often
# ... and, once its producer says when it is idle (``idle``), right after that, waiting at
# most this long for it: a drain holds the GIL for 0.1-0.3 ms, which a frame arriving
# meanwhile waited for
IDLE_WAIT_S = 0.003
ROTATE_CHECK_EVERY = 256
# zstd level 1: the daemon's own records (150,000 of a `krang run --sim` log with `krang control`,
# logged one by one as the writer does) 2.60 µs and 45.1 bytes a record, against 3.80 µs and
# 47.5 bytes at foxglove's default level (lz4 2.95 µs and 68 bytes, none 2.86 µs and 171)
ZSTD_LEVEL = 1


class McapLog:
    def __init__(self, directory: str | Path, metadata: dict[str, dict[str, str]] | None = None,
                 *, flush_s: float = 1.0, rotate_bytes: float = 1 << 30,
                 rotate_s: float = 3600.0, queue_size: int = 50_000, retry_s: float = 5.0,
                 prefix: str = "krang",
                 opener: Callable[[Path], IO[bytes]] | None = None) -> None:
        self.directory = Path(directory)
        self.metadata = dict(metadata or {})
        self.flush_s = flush_s
        self.rotate_bytes = rotate_bytes
        self.rotate_s = rotate_s
        self.retry_s = retry_s
        self.prefix = prefix
        self._open_file = opener or (lambda p: p.open("wb"))
        self._q: collections.deque[Any] = collections.deque()
        self._max_queue = queue_size
        self._stop = threading.Event()
        self._idle = PauseSignal()
        self._paced = False  # idle() has been called: drains wait for it
        self._thread: threading.Thread | None = None
        self._fh: IO[bytes] | None = None
        # foxglove-sdk's writer (Rust): 1.0 µs a record against the mcap package's 3.6 µs
        # (Python), which at 14,000 records/s was most of this thread's 9 % of a core. Its
        # channels live in a context of this log's own, so nothing else logs to the file.
        self._ctx = foxglove.Context()
        self._w: Any = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._opened_at = 0.0
        self._retry_at = 0.0
        self.files: list[Path] = []
        self.error: str | None = None
        self.counts = {"queued": 0, "written": 0, "dropped_full": 0, "dropped_error": 0,
                       "flushes": 0, "files": 0, "errors": 0}
        self._close_by = 0.0

    # --- the producer side (any thread, never blocks) ---
    def write(self, topic: str, log_time_ns: int, msg: dict[str, Any] | bytes) -> bool:
        """Queue one message for channel ``/<topic>``; ``msg`` a payload dict or its
        encoding. False (and counted) when the queue is full."""
        if len(self._q) >= self._max_queue:
            self.counts["dropped_full"] += 1
            return False
        self._q.append((topic, log_time_ns, msg))
        self.counts["queued"] += 1
        return True

    def idle(self) -> None:
        """The producer (the CAN I/O thread) has nothing to do until its next frame: a
        drain due runs now. From then on the writer drains only after such a call (or
        ``IDLE_WAIT_S`` past due, when none comes)."""
        self._paced = True
        self._idle.set()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record now (in order with the messages) and in every later file."""
        self.metadata[name] = dict(data)
        self._q.append(("", 0, (name, dict(data))))

    def status(self) -> dict[str, Any]:
        return {"file": str(self.files[-1]) if self.files else None, "error": self.error,
                "queue": len(self._q), **self.counts}

    # --- lifecycle ---
    def start(self) -> McapLog:
        self._thread = threading.Thread(target=self._run, name="krang-mcap", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Write what is queued (within ``timeout_s``) and finish the file."""
        if self._thread is None:
            return
        self._close_by = time.monotonic() + timeout_s
        self._stop.set()
        self._idle.wake()
        self._thread.join(timeout=timeout_s + 1.0)
        self._thread = None

    # --- the writer thread ---
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        q = self._q
        try:
            while True:
                stopping = self._stop.is_set()
                while q:
                    self._drain(q)
                    if q:  # what _drain leaves: a first record of its kind, a metadata one
                        self._handle(q.popleft())
                    if stopping and time.monotonic() > self._close_by:
                        self.counts["dropped_full"] += len(q)  # out of time at close
                        q.clear()
                now = time.monotonic()
                if now >= next_flush:
                    self._flush()
                    next_flush = now + self.flush_s
                if stopping:
                    break
                self._stop.wait(DRAIN_S)
                if self._paced:
                    self._idle.wait(IDLE_WAIT_S)
        finally:
            self._finish()

    def _drain(self, q: collections.deque[Any]) -> None:
        """The common case in a tight loop: encoded records of channels already registered,
        into an open file (the writer thread's 1.95 → 1.65 µs a record, 100,000 records).
        Stops at anything else, for ``_handle``."""
        channels, written = self._channels, 0
        try:
            while q and self._w is not None:
                topic, t_ns, msg = q[0]
                ch = channels.get(topic)
                if ch is None or not isinstance(msg, bytes):
                    return
                q.popleft()
                ch.log(msg, log_time=t_ns)
                written += 1
                if (self.counts["written"] + written) % ROTATE_CHECK_EVERY == 0:
                    self.counts["written"] += written
                    written = 0
                    self._maybe_rotate()
        except _WRITE_ERRORS as exc:
            self._fail(exc)
        finally:
            self.counts["written"] += written

    def _maybe_rotate(self) -> None:
        # checked every ROTATE_CHECK_EVERY records: a file's tell() costs a system call,
        # and it was 17% of a core at 7,000 records/s
        if self._fh is not None and (self._fh.tell() > self.rotate_bytes
                                     or time.monotonic() - self._opened_at > self.rotate_s):
            self._finish()

    def _handle(self, item: tuple[str, int, Any]) -> None:
        topic, t_ns, msg = item
        if self._w is None and not self._open():
            self.counts["dropped_error"] += 1
            return
        assert self._w is not None
        try:
            if not topic:
                name, data = msg
                self._w.write_metadata(name, data)
                return
            ch = self._channels.get(topic)
            if ch is None:
                ch = self._register(topic)
            ch.log(msg if isinstance(msg, bytes) else messages.encode(msg), log_time=t_ns)
            self.counts["written"] += 1
            if self.counts["written"] % ROTATE_CHECK_EVERY == 0:
                self._maybe_rotate()
        except _WRITE_ERRORS as exc:
            self._fail(exc)

    def _register(self, topic: str) -> foxglove.Channel:
        import json

        schema = messages.SCHEMAS.get(topic, {"type": "object"})
        ch = foxglove.Channel(f"/{topic}", message_encoding="json", context=self._ctx,
                              schema=foxglove.Schema(name=schema.get("title", topic),
                                                     encoding="jsonschema",
                                                     data=json.dumps(schema).encode()))
        self._channels[topic] = ch
        return ch

    def _open(self) -> bool:
        now = time.monotonic()
        if now < self._retry_at:
            return False
        path = self.directory / time.strftime(f"{self.prefix}-%Y%m%d-%H%M%S.mcap")
        n = 1
        while path.exists() or path in self.files:
            path = path.with_name(f"{path.stem.split('.')[0]}.{n}.mcap")
            n += 1
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fh = self._open_file(path)
            w = foxglove.open_mcap(fh, context=self._ctx, writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd, compression_level=ZSTD_LEVEL,
                compression_threads=0))
            for name, data in self.metadata.items():
                w.write_metadata(name, data)
            fh.flush()
        except _WRITE_ERRORS as exc:
            self._fail(exc, path)
            return False
        self._fh, self._w = fh, w
        self._opened_at = now
        self.files.append(path)
        self.counts["files"] += 1
        self.error = None
        return True

    def _flush(self) -> None:
        if self._w is None or self._fh is None:
            return
        try:
            self._w.flush()
            with contextlib.suppress(OSError, ValueError, AttributeError):
                os.fsync(self._fh.fileno())
            self.counts["flushes"] += 1
        except _WRITE_ERRORS as exc:
            self._fail(exc)

    def _finish(self) -> None:
        w, fh = self._w, self._fh
        self._w = self._fh = None
        if w is None or fh is None:
            return
        try:
            w.close()  # the summary and footer; the writer leaves the context
            fh.flush()
            with contextlib.suppress(OSError, ValueError, AttributeError):
                os.fsync(fh.fileno())
        except _WRITE_ERRORS as exc:
            self._fail(exc)
        finally:
            with contextlib.suppress(OSError):
                fh.close()

    def _fail(self, exc: Exception, path: Path | None = None) -> None:
        where = path or (self.files[-1] if self.files else self.directory)
        why = getattr(exc, "strerror", None) or exc
        self.error = (f"cannot write the MCAP log {where}: {why} — "
                      f"free space or fix [log] dir; retrying every {self.retry_s:g} s")
        self.counts["errors"] += 1
        self._retry_at = time.monotonic() + self.retry_s
        w, fh = self._w, self._fh
        self._w = self._fh = None
        if w is not None:  # out of the context, or later records would still go to it
            with contextlib.suppress(Exception):
                w.close()
        if fh is not None:
            with contextlib.suppress(Exception):
                fh.close()
