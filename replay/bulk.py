"""Logs read in bulk: chunks of frames as arrays (timestamps, IDs, lengths, data bytes),
which the batched replay (``replay.batch``) decodes and estimates on without a Python object
per frame.

- candump ``-l``/``-L`` text is parsed by a compiled scanner (``_scan``): ~0.1 µs a line
  against ~3.5 µs for ``logs._parse_candump_line``. A line it is not sure of (anything but
  ``(sec.frac) iface ID#hexdata [R|T]`` with an 11-bit ID and ≤ 8 bytes: CAN FD, remote,
  error and 29-bit frames, odd spacing, garbage) goes to that same Python parser, so both
  readers give the same frames, skips and counts (tests/unit/test_replay_batch.py).
- any other log (MCAP, python-can's formats): its ``LogFrame`` stream, gathered into
  chunks.

A timestamp ``N / 10^d`` (``d`` decimals, N < 2^53) is computed as float(N) / 10^d: one
correctly rounded division of two exact numbers, which is the correctly rounded value of
the decimal, as Python's ``float(str)`` gives it. Longer ones go to the Python parser.
Memory stays flat: a chunk is at most CHUNK_BYTES of text.
"""

from __future__ import annotations

import gzip
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from estimator.kernel_cache import njit
from krang_hw.app.frame_clock import SequenceSteps
from krang_hw.dmu_codec import RATE_ID
from replay.logs import (
    GZIP_ERRORS,
    DaemonLogInfo,
    LogFrame,
    LogStats,
    candump_frame,
    check_candump_head,
    detect_format,
    read_log,
    warn_gzip_cut,
)

__all__ = ["CHUNK_FRAMES", "FrameChunk", "read_chunks"]

CHUNK_BYTES = 1 << 20  # text per scan
CHUNK_FRAMES = 16_384  # frames per chunk from a LogFrame stream
READ_BYTES = 8192  # per read of a gzip stream: a truncated one loses at most this much

I64 = NDArray[np.int64]


@dataclass
class FrameChunk:
    """``n`` classic CAN frames: timestamp s, 11-bit ID, data length, data (n, 8) bytes,
    direction (1 sent by the host, 0 received, -1 unknown) and the frame's place in the log
    (``LogFrame.seq``; -1: none)."""

    t: NDArray[np.float64]
    can_id: I64
    dlc: I64
    data: NDArray[np.uint8]
    tx: I64
    seq: I64

    @property
    def n(self) -> int:
        return len(self.t)


# --- candump text, compiled ---
_HEX = np.full(256, -1, dtype=np.int64)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF"):
    _HEX[_c] = 10 + _i
_POW10 = np.array([10.0 ** k for k in range(16)])
OK, PYTHON = 0, 1  # _scan's verdict per line


@njit(cache=True)
def _scan(buf: NDArray[np.uint8], hexv: I64, pow10: NDArray[np.float64], starts: I64,
          ends: I64, status: I64, t: NDArray[np.float64], can_id: I64, dlc: I64,
          data: NDArray[np.uint8], tx: I64) -> int:
    """Split ``buf`` (whole lines) into lines and parse each that has the plain form;
    returns the number of lines. Per line: its [start, end) in ``buf``, OK with the
    fields filled, or PYTHON (the caller parses it)."""
    n = 0
    i = 0
    size = buf.size
    while i < size:
        s = i
        while i < size and buf[i] != 10:
            i += 1
        e = i
        i += 1  # past the newline
        starts[n] = s
        ends[n] = e
        status[n] = PYTHON
        if e > s and buf[e - 1] == 13:
            e -= 1
        k = s
        bad = False
        # (seconds.fraction)
        if k >= e or buf[k] != 40:
            n += 1
            continue
        k += 1
        num = 0
        digits = 0
        frac = -1
        while k < e and (48 <= buf[k] <= 57 or buf[k] == 46):
            if buf[k] == 46:
                if frac >= 0:
                    frac = 99
                    break
                frac = 0
            else:
                num = num * 10 + (buf[k] - 48)
                digits += 1
                if frac >= 0:
                    frac += 1
            k += 1
        if (k >= e or buf[k] != 41 or digits == 0 or digits > 16 or num >= 9007199254740992
                or frac < 0 or frac > 15):
            n += 1
            continue
        k += 1
        if k >= e or buf[k] != 32:
            n += 1
            continue
        k += 1
        # interface name (printable: Python's split() would cut at other whitespace)
        k0 = k
        while k < e and buf[k] != 32:
            if buf[k] < 33 or buf[k] > 126:
                bad = True
            k += 1
        if bad or k == k0 or k >= e:
            n += 1
            continue
        k += 1
        # ID#data
        cid = 0
        k0 = k
        while k < e and buf[k] != 35:
            h = hexv[buf[k]]
            if h < 0:
                bad = True
                break
            cid = cid * 16 + h
            k += 1
        nid = k - k0
        if bad or k >= e or nid != 3:  # extended IDs and error frames: Python's
            n += 1
            continue
        k += 1
        nd = 0
        while k < e and buf[k] != 32:
            h = hexv[buf[k]]
            if h < 0 or nd >= 16:
                bad = True
                break
            if nd % 2 == 0:
                data[n, nd // 2] = h * 16
            else:
                data[n, nd // 2] += h
            nd += 1
            k += 1
        if bad or nd % 2:
            n += 1
            continue
        direction = -1
        if k < e:  # " R" / " T" and nothing after
            if k + 2 != e:
                n += 1
                continue
            c = buf[k + 1]
            if c == 82 or c == 114:
                direction = 0
            elif c == 84 or c == 116:
                direction = 1
            else:
                n += 1
                continue
        status[n] = OK
        t[n] = float(num) / pow10[frac]
        can_id[n] = cid
        dlc[n] = nd // 2
        tx[n] = direction
        n += 1
    return n


def _blocks(f: IO[bytes]) -> Iterator[bytes]:
    """The file's text in blocks of whole lines (the last may lack its newline). A gzip
    stream that ends early raises after the block read before the cut."""
    buf: list[bytes] = []
    size = 0
    while True:
        try:
            piece = f.read(READ_BYTES)
        except GZIP_ERRORS:
            if buf:
                yield b"".join(buf)
            raise
        if not piece:
            break
        buf.append(piece)
        size += len(piece)
        if size >= CHUNK_BYTES:
            block = b"".join(buf)
            cut = block.rfind(b"\n") + 1
            if cut == 0:
                continue
            yield block[:cut]
            buf, size = [block[cut:]], len(block) - cut
    if buf:
        yield b"".join(buf)


def clock_shifts_of(path: str | Path, info: DaemonLogInfo | None) -> dict[int, float]:
    """The recording host's wall-clock steps forward in the log at ``path`` (frame ``seq`` →
    step s, for ``Replay(clock_shifts=...)`` and ``krang play``): a daemon log's own record
    of them (``info``, from ``daemon_log_info``), else told from the DMU's counter."""
    return info.clock_shifts if info is not None else clock_steps_from_counter(path)


def clock_steps_from_counter(path: str | Path) -> dict[int, float]:
    """A log with no record of the daemon's clock (candump, python-can's formats): the host
    wall clock's steps forward told from the DMU's sample counter (``frame_clock.
    SequenceSteps``), frame ``seq`` → step s. One pass over the log."""
    scan = SequenceSteps(RATE_ID)
    for ch in read_chunks(path):
        scan.feed(ch.t, ch.can_id, ch.dlc, ch.data, ch.seq)
    return scan.steps


def _candump_chunks(p: Path, gz: bool, st: LogStats) -> Iterator[FrameChunk]:
    line_no = 0
    with gzip.open(p, "rb") if gz else p.open("rb") as f:
        try:
            for block in _blocks(f):
                yield _scan_block(block, line_no, st)
                line_no += block.count(b"\n") + (not block.endswith(b"\n"))
        except GZIP_ERRORS as e:
            warn_gzip_cut(p, e, st)


def _scan_block(block: bytes, line_no: int, st: LogStats) -> FrameChunk:
    """The frames of ``block`` (whole lines, the first being line ``line_no`` + 1): the
    compiled scanner, and ``logs.candump_frame`` for every line it is not sure of."""
    buf = np.frombuffer(block, dtype=np.uint8)
    cap = block.count(b"\n") + 1
    starts, ends, status = (np.empty(cap, dtype=np.int64) for _ in range(3))
    t = np.empty(cap)
    can_id, dlc, tx = (np.empty(cap, dtype=np.int64) for _ in range(3))
    data = np.zeros((cap, 8), dtype=np.uint8)
    n = _scan(buf, _HEX, _POW10, starts, ends, status, t, can_id, dlc, data, tx)
    keep = np.ones(n, dtype=bool)
    for j in np.flatnonzero(status[:n] != OK):
        line = block[starts[j]:ends[j]].decode("ascii", errors="replace")
        lf = candump_frame(line, line_no + int(j) + 1, st)
        if lf is None:
            keep[j] = False
        else:
            _put(lf, int(j), t, can_id, dlc, data, tx)
    idx = np.flatnonzero(keep)
    seq = np.arange(st.frames, st.frames + len(idx), dtype=np.int64)  # as read_log numbers them
    st.frames += len(idx)
    return FrameChunk(t[idx], can_id[idx], dlc[idx], data[idx], tx[idx], seq)


def _put(lf: LogFrame, j: int, t: NDArray[np.float64], can_id: I64, dlc: I64,
         data: NDArray[np.uint8], tx: I64) -> None:
    f = lf.frame  # a Frame: classic CAN, ≤ 8 bytes
    t[j] = f.timestamp
    can_id[j] = f.can_id
    tx[j] = -1 if lf.tx is None else int(lf.tx)
    d = f.data
    dlc[j] = len(d)
    data[j] = 0
    data[j, :len(d)] = np.frombuffer(d, dtype=np.uint8)


def _stream_chunks(frames: Iterator[LogFrame]) -> Iterator[FrameChunk]:
    """Any ``LogFrame`` stream, CHUNK_FRAMES at a time."""
    while True:
        cap = CHUNK_FRAMES
        t = np.empty(cap)
        can_id, dlc, tx, seq = (np.empty(cap, dtype=np.int64) for _ in range(4))
        data = np.zeros((cap, 8), dtype=np.uint8)
        n = 0
        for lf in frames:
            _put(lf, n, t, can_id, dlc, data, tx)
            seq[n] = -1 if lf.seq is None else lf.seq
            n += 1
            if n == cap:
                break
        if n:
            yield FrameChunk(t[:n], can_id[:n], dlc[:n], data[:n], tx[:n], seq[:n])
        if n < cap:
            return


def read_chunks(path: str | Path, stats: LogStats | None = None) -> Iterator[FrameChunk]:
    """The frames of the log at ``path`` in file order, as chunks; the same frames, skips
    and counts as ``logs.read_log``. Raises LogError before the first chunk when the file
    cannot be read."""
    p = Path(path)
    st = stats if stats is not None else LogStats()
    fmt, gz = detect_format(p)
    if fmt != "candump":
        return _stream_chunks(read_log(p, st))
    st.path, st.format = str(p), fmt + (" (gzip)" if gz else "")
    check_candump_head(p, gz)
    return _candump_chunks(p, gz, st)
