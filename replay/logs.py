"""Reading CAN logs as a stream of frames, whatever wrote them.

- candump ``-l``/``-L`` text (``(1700000000.123456) can0 2E3#27004A000000``, optionally
  ending in `` R``/`` T``): parsed here, line by line, so a garbage line is skipped and
  counted instead of ending the file;
- ``.asc``, ``.blf``, ``.trc``, ``.csv``: python-can's readers;
- each of them gzip-compressed (``.gz``); a truncated gzip stream ends the frames with a
  warning, never a traceback;
- the daemon's MCAP logs (channels ``/can/rx`` and ``/can/tx``, JSON ``{"t", "id", "data"}``):
  read chunk by chunk, so a file whose writer was killed replays up to its last complete
  chunk.

Memory stays flat: everything is a generator over the file. ``LogStats`` counts what was
read and skipped, and says what went wrong once.
"""

from __future__ import annotations

import datetime
import gzip
import io
import json
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from krang_hw.frames import Frame
from krang_hw.protocol import Side
from krang_hw.startup import DriveConstants

__all__ = ["DaemonLogInfo", "LogError", "LogFrame", "LogStats", "daemon_log_info", "detect_format",
           "read_log"]

PYTHON_CAN_FORMATS = (".asc", ".blf", ".trc", ".csv")
MCAP_MAGIC = b"\x89MCAP"


class LogError(Exception):
    """The log cannot be read at all (missing, unknown format): one line for the user."""


@dataclass(frozen=True, slots=True)
class LogFrame:
    """One frame of a log: the frame (timestamp s, as recorded) and its direction when the
    log says it (True: sent by the host; None: unknown, as in candump -l)."""

    frame: Frame
    tx: bool | None = None
    # the frame's place in the log: a daemon log's MCAP ``seq``, a candump or python-can
    # log's frame count before it (0, 1, ...); None in an MCAP log that has none
    seq: int | None = None


@dataclass
class LogStats:
    path: str = ""
    format: str = ""
    frames: int = 0
    bad_lines: int = 0
    error_frames: int = 0  # CAN error frames and remote frames: not data
    not_classic: int = 0  # 29-bit IDs and CAN FD frames: no Krang device sends them
    warnings: list[str] = field(default_factory=list)
    bad_examples: list[str] = field(default_factory=list)

    def warn(self, msg: str) -> None:
        self.warnings.append(msg)


def detect_format(path: Path) -> tuple[str, bool]:
    """(format, gzipped): format one of candump, mcap, .asc, .blf, .trc, .csv."""
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a log")
    with path.open("rb") as f:
        head = f.read(8)
    gz = head[:2] == b"\x1f\x8b"
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if head.startswith(MCAP_MAGIC) or (suffixes and suffixes[-1] == ".mcap"):
        return "mcap", gz
    ext = suffixes[-1] if suffixes else ""
    if ext in PYTHON_CAN_FORMATS:
        return ext, gz
    if ext in (".log", ".candump", ".txt", ""):
        return "candump", gz
    raise LogError(f"{path}: unknown log format '{ext}' (known: candump .log, .asc, .blf, "
                   ".trc, .csv, .mcap, each optionally .gz)")


def read_log(path: str | Path, stats: LogStats | None = None) -> Iterator[LogFrame]:
    """The frames of the log at ``path`` in file order. Raises LogError before the first
    frame when the file cannot be read; problems after that are counted in ``stats`` and
    end or skip quietly (the caller reports ``stats.warnings``)."""
    p = Path(path)
    st = stats if stats is not None else LogStats()
    fmt, gz = detect_format(p)
    st.path, st.format = str(p), fmt + (" (gzip)" if gz else "")
    if fmt == "mcap":
        return _read_mcap(p, gz, st)
    if fmt == "candump":
        check_candump_head(p, gz)
        return _read_candump(p, gz, st)
    return _read_python_can(p, fmt, gz, st)


def _open_text(p: Path, gz: bool) -> IO[str]:
    if gz:
        return io.TextIOWrapper(gzip.open(p, "rb"), encoding="ascii", errors="replace")
    return p.open("r", encoding="ascii", errors="replace")


def _read_candump(p: Path, gz: bool, st: LogStats) -> Iterator[LogFrame]:
    with _open_text(p, gz) as f:
        try:
            for n, line in enumerate(f, start=1):
                lf = candump_frame(line, n, st)
                if lf is not None:
                    st.frames += 1  # counted before the consumer may stop at it
                    yield LogFrame(lf.frame, lf.tx, st.frames - 1)
        except GZIP_ERRORS as e:
            warn_gzip_cut(p, e, st)


GZIP_ERRORS = (EOFError, zlib.error, gzip.BadGzipFile, OSError)


def warn_gzip_cut(p: Path, e: BaseException, st: LogStats) -> None:
    """The warning for a gzip stream that ends early, after ``st.frames`` frames."""
    st.warn(f"{p.name}: the gzip stream ends early ({type(e).__name__}): "
            f"replayed the {st.frames} frames before the cut")


def candump_frame(line: str, n: int, st: LogStats) -> LogFrame | None:
    """Line ``n`` of a candump log as a data frame, or None when it is none: a line that is
    not a frame, an error or remote frame, a 29-bit or CAN FD frame, each counted in
    ``st`` (``st.frames`` is the caller's to count)."""
    lf = _parse_candump_line(line)
    if lf is None:
        if line.strip():
            st.bad_lines += 1
            if len(st.bad_examples) < 3:
                st.bad_examples.append(f"line {n}: {line.strip()[:60]!r}")
        return None
    if lf is _ERROR_FRAME:
        st.error_frames += 1
        return None
    if lf is _NOT_CLASSIC:
        st.not_classic += 1
        return None
    return lf


_ERROR_FRAME = LogFrame(Frame(0, b"", 0.0))
_NOT_CLASSIC = LogFrame(Frame(0, b"", 0.0))


def _parse_candump_line(line: str) -> LogFrame | None:
    """One candump -l/-L line (or one of candump's screen format with absolute or
    zero-based stamps, ``_parse_candump_screen``), or None when it is not one;
    ``_ERROR_FRAME`` for an error or remote frame, ``_NOT_CLASSIC`` for a frame with a
    29-bit ID or a CAN FD frame (no Krang device sends one: skipped and counted)."""
    parts = line.split()
    if "[" in line:
        return _parse_candump_screen(parts)
    if len(parts) not in (3, 4) or not (parts[0].startswith("(") and parts[0].endswith(")")):
        return None
    tx: bool | None = None
    if len(parts) == 4:
        if parts[3] not in ("R", "T", "r", "t"):
            return None
        tx = parts[3] in ("T", "t")
    try:
        t = float(parts[0][1:-1])
        cid, sep, data = parts[2].partition("#")
        if not sep or not cid:
            return None
        can_id = int(cid, 16)
        if len(cid) > 3 and can_id & 0x20000000:  # error frame flag (CAN_ERR_FLAG)
            return _ERROR_FRAME
        if data.startswith("#"):  # CAN FD: flags digit, then data
            data = data[2:]
        if data[:1] in ("R", "r"):
            return _ERROR_FRAME  # remote request: no data
        payload = bytes.fromhex(data)
    except ValueError:
        return None
    if can_id > 0x7FF or len(cid) > 3 or len(payload) > 8:
        return _NOT_CLASSIC
    if not math.isfinite(t):  # nan or inf: no time to date a sample by
        return None
    return LogFrame(Frame(can_id, payload, t), tx)


def _parse_candump_screen(parts: list[str]) -> LogFrame | None:
    """A line of candump's screen format, as ``candump -ta can0 > file`` writes it:
    ``(1765036413.842812)  can0  2E3   [6]  27 00 4A 00 00 00``; also ``-tz`` (from the
    first frame), ``-tA`` (``(2025-12-06 15:53:33.842812)``, local time), ``-x``
    (``RX - -`` after the interface) and CAN FD's ``[06]``. Without a stamp, None
    (``check_candump_head`` says what to record instead)."""
    if not parts or not parts[0].startswith("("):
        return None
    try:
        if parts[0].endswith(")"):
            t = float(parts[0][1:-1])
            rest = parts[2:]
        else:  # -tA: date and time, two fields
            stamp = datetime.datetime.strptime(f"{parts[0][1:]} {parts[1][:-1]}",
                                               "%Y-%m-%d %H:%M:%S.%f")
            t = stamp.timestamp()
            rest = parts[3:]
        tx: bool | None = None
        if rest[:1] in (["RX"], ["TX"]):  # -x: direction and two flag fields
            tx = rest[0] == "TX"
            rest = rest[3:]
        cid, length = rest[0], rest[1]
        if not (length.startswith("[") and length.endswith("]")):
            return None
        can_id = int(cid, 16)
        n = int(length[1:-1])
        if "remote" in rest[2:3] or "ERRORFRAME" in rest or (len(cid) > 3 and can_id & 0x20000000):
            return _ERROR_FRAME
        payload = bytes(int(b, 16) for b in rest[2:2 + n])
    except (ValueError, IndexError):
        return None
    if len(payload) != n:
        return None
    if can_id > 0x7FF or len(cid) > 3 or n > 8 or len(length) > 3:  # [06]: CAN FD
        return _NOT_CLASSIC
    if not math.isfinite(t):  # nan or inf: no time to date a sample by
        return None
    return LogFrame(Frame(can_id, payload, t), tx)


def check_candump_head(p: Path, gz: bool, lines: int = 200) -> None:
    """LogError when the first ``lines`` lines are candump's screen format without stamps
    or with stamps relative to the previous frame (``-td``): nothing could date the
    samples (a stamp that goes back, line after line, is not a clock)."""
    stamped = unstamped = backwards = 0
    last = -math.inf
    with _open_text(p, gz) as f:
        try:
            for _, line in zip(range(lines), f, strict=False):
                parts = line.split()
                if "[" not in line or len(parts) < 3:
                    continue
                if parts[0].startswith("("):
                    lf = _parse_candump_screen(parts)
                    if lf is not None and lf is not _ERROR_FRAME and lf is not _NOT_CLASSIC:
                        stamped += 1
                        backwards += lf.frame.timestamp < last
                        last = lf.frame.timestamp
                else:
                    unstamped += 1
        except GZIP_ERRORS:
            pass
    if unstamped and not stamped:
        raise LogError(f"{p}: candump's screen format without timestamps: nothing dates "
                       "the samples. Record with candump -l can0 (or -ta)")
    if stamped >= 10 and backwards > stamped // 4:
        raise LogError(f"{p}: its timestamps go back {backwards} times in {stamped} frames: "
                       "candump -td (each stamp the time since the previous frame)? Record "
                       "with candump -l can0 (or -ta)")


def _read_python_can(p: Path, fmt: str, gz: bool, st: LogStats) -> Iterator[LogFrame]:
    import can

    readers = {".asc": can.ASCReader, ".blf": can.BLFReader, ".trc": can.TRCReader,
               ".csv": can.CSVReader}
    binary = fmt == ".blf"
    try:
        if gz:
            fh: IO[str] | IO[bytes] = (gzip.open(p, "rb") if binary  # noqa: SIM115
                                       else _open_text(p, True))  # the reader closes it
            reader = readers[fmt](fh)
        else:
            reader = readers[fmt](str(p))
    except Exception as e:  # python-can raises assorted types on a bad header
        raise LogError(f"{p}: not a readable {fmt} log ({type(e).__name__}: {e})") from e
    with reader:
        it = iter(reader)
        while True:
            try:
                m = next(it)
            except StopIteration:
                break
            except Exception as e:  # a bad record ends what python-can can read
                st.warn(f"{p.name}: reading stopped after {st.frames} frames "
                        f"({type(e).__name__}: {e})")
                break
            if m.is_error_frame or m.is_remote_frame:
                st.error_frames += 1
                continue
            if m.is_extended_id or m.arbitration_id > 0x7FF or len(m.data) > 8:
                st.not_classic += 1
                continue
            if not math.isfinite(m.timestamp):
                st.bad_lines += 1
                continue
            st.frames += 1
            yield LogFrame(Frame(m.arbitration_id, bytes(m.data), float(m.timestamp)),
                           None if m.is_rx is None else not m.is_rx, st.frames - 1)


def _read_mcap(p: Path, gz: bool, st: LogStats) -> Iterator[LogFrame]:
    """Record by record (mcap's StreamReader): no summary needed, so a file cut short by a
    killed writer gives every frame of its complete chunks."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    with gzip.open(p, "rb") if gz else p.open("rb") as raw:
        try:
            for rec in StreamReader(raw, validate_crcs=True).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                    continue
                if not isinstance(rec, Message):
                    continue
                topic = topics.get(rec.channel_id)
                if topic not in ("/can/rx", "/can/tx"):
                    continue
                try:
                    d = json.loads(rec.data)
                    frame = Frame(int(d["id"]), bytes.fromhex(d["data"]), float(d["t"]))
                    seq = d.get("seq")
                    seq = int(seq) if seq is not None else None
                except (ValueError, KeyError, TypeError):
                    st.bad_lines += 1
                    continue
                st.frames += 1
                yield LogFrame(frame, topic == "/can/tx", seq)
        except (McapError, EOFError, OSError, ValueError, zlib.error, KeyError) as e:
            st.warn(f"{p.name}: the MCAP file ends early ({type(e).__name__}): replayed "
                    f"{st.frames} frames, up to its last complete chunk")


@dataclass
class DaemonLogInfo:
    """What a daemon's MCAP log says about its estimator, for a replay that reproduces it:
    the configuration it ran (TOML), the drives' constants it read at start-up, the frame
    ``seq`` its estimator began at, its start mode, where it left the stand and where the
    host's clock stepped forward."""

    config_toml: str | None = None
    constants: dict[str, dict[str, float]] = field(default_factory=dict)
    begin_seq: int | None = None
    start_mode: str | None = None
    start_after_seq: int | None = None
    # the wall clock's steps forward the daemon saw (frame seq → step s, frame_clock)
    clock_shifts: dict[int, float] = field(default_factory=dict)

    def drive_constants(self) -> dict[Side, DriveConstants] | None:
        """The constants each drive reported to the daemon at start-up, or None."""
        if not self.constants:
            return None
        return {Side(side): DriveConstants(int(c["k_p"]), float(c["k_s"]), int(c["k_i"]))
                for side, c in self.constants.items()}


def daemon_log_info(path: str | Path) -> DaemonLogInfo | None:
    """The metadata and ``/cmd/start`` record of a daemon MCAP log; None for other logs."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    p = Path(path)
    try:
        fmt, gz = detect_format(p)
    except LogError:
        return None
    if fmt != "mcap":
        return None
    info = DaemonLogInfo()
    found = False
    topics: dict[int, str] = {}
    with gzip.open(p, "rb") if gz else p.open("rb") as raw:
        try:
            for rec in StreamReader(raw, validate_crcs=False).records:
                if isinstance(rec, Metadata):
                    if rec.name == "config":
                        info.config_toml = rec.metadata.get("toml")
                    elif rec.name == "estimator":
                        found = True
                        md = rec.metadata
                        info.begin_seq = int(md["begin_seq"])
                        info.start_mode = md.get("start")
                        info.constants = json.loads(md.get("constants", "{}"))
                elif isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and topics.get(rec.channel_id) == "/cmd/start" \
                        and info.start_after_seq is None:
                    info.start_after_seq = int(json.loads(rec.data)["after_seq"])
                elif isinstance(rec, Message) and \
                        topics.get(rec.channel_id) == "/estimator/clock":
                    d = json.loads(rec.data)
                    info.clock_shifts[int(d["seq"])] = float(d["step_s"])
        except (McapError, EOFError, OSError, ValueError, zlib.error, KeyError):
            pass
    return info if found else None
