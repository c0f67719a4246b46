"""The daemon's MCAP log, read back by the mcap library: channels with JSON schemas,
metadata, flush bound under SIGKILL, rotation, drops and I/O errors that do not stop the
producer."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from krang_hw.app import messages
from krang_hw.app.mcap_log import McapLog


def _messages(path: Path) -> list[tuple[str, dict]]:
    with path.open("rb") as f:
        return [(ch.topic, json.loads(m.data))
                for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def test_channels_schemas_metadata_read_back(tmp_path: Path) -> None:
    log = McapLog(tmp_path, {"config": {"toml": "[bus]\n"}}, flush_s=0.05).start()
    log.write("can/rx", 1_000, messages.encode_can_frame(1e-6, 0x2E3, b"\x27\x00", 0))
    log.write("health", 2_000, {"t": 1.0, "ok": True, "nan": float("nan")})
    log.add_metadata("estimator", {"begin_seq": "0"})
    log.close()
    (f,) = log.files
    got = _messages(f)
    assert got[0] == ("/can/rx", {"t": 1e-6, "id": 0x2E3, "data": "2700", "seq": 0})
    assert got[1] == ("/health", {"t": 1.0, "ok": True, "nan": None})
    with f.open("rb") as fh:
        reader = make_reader(fh)
        schemas = {s.name: json.loads(s.data) for s in reader.get_summary().schemas.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas["krang.CanFrame"]["properties"]["seq"] == {"type": "integer"}
    assert meta["config"] == {"toml": "[bus]\n"} and meta["estimator"] == {"begin_seq": "0"}
    assert log.status()["error"] is None and log.counts["written"] == 2


def test_a_full_queue_drops_and_counts(tmp_path: Path) -> None:
    log = McapLog(tmp_path, queue_size=10)  # not started: nothing drains
    results = [log.write("state", i, b"{}") for i in range(15)]
    assert results.count(False) == 5 and log.counts["dropped_full"] == 5


def test_rotation_by_size(tmp_path: Path) -> None:
    log = McapLog(tmp_path, {"config": {"toml": "x"}}, rotate_bytes=20_000, flush_s=0.01)
    log.start()
    for i in range(4000):
        log.write("can/rx", i, messages.encode_can_frame(i * 1e-3, 0x40, os.urandom(8), i))
        if i % 500 == 0:
            time.sleep(0.03)
    log.close()
    assert len(log.files) >= 2
    seqs = [m["seq"] for f in log.files for _, m in _messages(f)]
    assert seqs == list(range(4000))  # nothing lost across files
    for f in log.files:  # each file stands alone: its own metadata
        with f.open("rb") as fh:
            assert {m.name for m in make_reader(fh).iter_metadata()} == {"config"}


def test_an_unwritable_directory_is_reported_and_the_producer_keeps_going(tmp_path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    log = McapLog(blocker / "logs", retry_s=0.05).start()
    for i in range(100):
        assert log.write("state", i, b"{}") in (True, False)
    time.sleep(0.2)
    st = log.status()
    assert st["error"] and "cannot write the MCAP log" in st["error"]
    assert st["dropped_error"] > 0
    log.close()


class _FullDisk:
    """A file that accepts its first ``ok`` bytes, then fails with ENOSPC."""

    def __init__(self, path: Path, ok: int) -> None:
        self.fh: IO[bytes] = path.open("wb")
        self.ok = ok

    def write(self, b: bytes) -> int:
        if self.fh.tell() + len(b) > self.ok:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.fh.write(b)

    def __getattr__(self, name: str) -> object:
        return getattr(self.fh, name)


def test_a_full_disk_is_reported_and_retried(tmp_path: Path) -> None:
    opened: list[Path] = []

    def opener(p: Path) -> IO[bytes]:
        opened.append(p)
        return _FullDisk(p, 4_000) if len(opened) == 1 else p.open("wb")  # type: ignore

    log = McapLog(tmp_path, flush_s=0.01, retry_s=0.05, opener=opener).start()
    for i in range(3000):
        log.write("can/rx", i, messages.encode_can_frame(i * 1e-3, 0x40, b"\x01" * 8, i))
        if i % 100 == 0:
            time.sleep(0.01)
    time.sleep(0.1)
    st = log.status()
    log.close()
    assert st["errors"] >= 1 and len(opened) >= 2
    assert log.error is None  # recovered: the second file works
    assert _messages(opened[-1])  # and holds the later records


WRITER = """
import sys, time
from krang_hw.app import messages
from krang_hw.app.mcap_log import McapLog
log = McapLog(sys.argv[1], flush_s=float(sys.argv[2])).start()
i = 0
t0 = time.time()
while True:
    log.write("can/rx", time.time_ns(), messages.encode_can_frame(time.time(), 0x40, b"", i))
    i += 1
    if i == 1:
        print("writing", flush=True)
    time.sleep(0.001)
"""


def test_sigkill_loses_at_most_the_flush_interval(tmp_path: Path) -> None:
    flush_s = 0.5
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), str(flush_s)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "writing"
    time.sleep(2.2)
    killed_at = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=5)
    (f,) = list(tmp_path.glob("*.mcap"))
    last = None
    with f.open("rb") as fh:  # no footer, no summary: read record by record
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Message):
                    last = json.loads(rec.data)["t"]
        except Exception:  # the cut-off end of the file
            pass
    assert last is not None
    lost = killed_at - last
    # at most one flush interval (plus the 5 ms drain and scheduling)
    assert lost < flush_s + 0.1, f"lost {lost:.3f} s"
