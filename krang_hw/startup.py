"""Start-up of one AMC drive as a pure state machine: frames and timestamps in, frames out.

The sequence is the original driver's (krang-hardware.md, "Start-up, per drive"):

1. NMT enter pre-operational;
2. SDO uploads of k_p (0x20D8.0C), switching frequency (0x20D8.24), k_i (0x2032.08);
3. PDO COB-IDs (communication objects sub 1), transmission type 0xFE (sub 2), Timer 1
   (0x2120 cycle time ms, 0x2121 TPDO mask 0x0F);
4. controlword 0x6040: Shutdown, Fault reset, three times; NMT start remote node;
   Shutdown; Switch on; modes of operation 0x6060 = 4 (current); Enable operation;
5. statusword 0x6041 read back: done when & 0x6F == 0x27, else the whole attempt repeats
   (the original retried up to 100 times, 100 ms apart).

Each SDO request has its own timeout and retries; an abort or an exhausted retry ends the
attempt. After the last attempt the machine is FAILED with a message naming the step.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.canopen_codec import (
    NmtCommand,
    SdoAbortFrame,
    SdoDownloadAck,
    SdoUploadData,
    build_nmt,
    build_sdo_download,
    build_sdo_upload,
    parse_sdo_response,
    sdo_tx_id,
)
from krang_hw.ds402 import OPERATION_ENABLED_MASK, state_of
from krang_hw.frames import Frame, ProtocolError

__all__ = ["K_I", "K_P", "SWITCHING_FREQUENCY", "DriveConstants", "DriveStartup",
           "StartupParams", "StartupState", "Step", "raw_constants", "startup_steps"]

CONTROLWORD, STATUSWORD, MODES_OF_OPERATION = 0x6040, 0x6041, 0x6060
CURRENT_MODE = 4
TIMER1_CYCLE, TIMER1_MASK = 0x2120, 0x2121
TIMER1_ALL_TPDOS = 0x0F  # bit 0 TPDO 1, bit 1 TPDO 3, bit 2 TPDO 4, bit 3 TPDO 5
# The default: position (TPDO 3) and current (TPDO 5) each cycle. All four TPDOs of both
# drives at 1 kHz plus the DMU and the commands exceed a 1 Mbit/s bus (bus_timing.py); the
# statusword rides in bytes 0-1 of every TPDO, and the EKF uses encoder angles, not rates.
TIMER1_POSITION_CURRENT = 0x0A
TIMER1_BITS = ((0, "statusword"), (1, "position"), (2, "velocity"), (3, "current"))
TRANSMISSION_ASYNC = 0xFE
COB_NO_RTR = 1 << 30
K_P = (0x20D8, 0x0C)
SWITCHING_FREQUENCY = (0x20D8, 0x24)
K_I = (0x2032, 0x08)
# "RPDO 3, 4, 5 (0x1402, 0x1403, 0x1404) take k = 0, 1, 2; TPDO 1, 3, 4, 5 (0x1800,
#  0x1802, 0x1803, 0x1804) carry k = 6, 3, 4, 5"
RPDO_COMM = ((0x1402, Pdo.POSITION_COMMAND), (0x1403, Pdo.VELOCITY_COMMAND),
             (0x1404, Pdo.CURRENT_COMMAND))
TPDO_COMM = ((0x1800, Pdo.STATUSWORD), (0x1802, Pdo.POSITION), (0x1803, Pdo.VELOCITY),
             (0x1804, Pdo.CURRENT))


@dataclass(frozen=True)
class Step:
    """One start-up step: an NMT command, an SDO upload (``size`` bytes expected) or an
    expedited SDO download of ``value``."""

    kind: str  # "nmt" | "upload" | "download"
    name: str
    index: int = 0
    subindex: int = 0
    value: int = 0
    size: int = 0
    nmt: NmtCommand | None = None


def startup_steps(node_id: int, tpdo_period_ms: int = 1,
                  tpdo_mask: int = TIMER1_POSITION_CURRENT) -> list[Step]:
    """The whole sequence for ``node_id``, in order. ``tpdo_mask``: the TPDOs Timer 1 sends
    every ``tpdo_period_ms`` (bit 0 statusword, 1 position, 2 velocity, 3 current)."""
    steps = [Step("nmt", "enter pre-operational", nmt=NmtCommand.ENTER_PRE_OPERATIONAL),
             Step("upload", "k_p (peak current)", *K_P, size=2),
             Step("upload", "switching frequency", *SWITCHING_FREQUENCY, size=4),
             Step("upload", "k_i (feedback interpolation)", *K_I, size=2)]
    for comm, pdo in RPDO_COMM:
        steps.append(Step("download", f"RPDO {pdo.name} COB-ID", comm, 1,
                          pdo_id(node_id, pdo), 4))
        steps.append(Step("download", f"RPDO {pdo.name} transmission type", comm, 2,
                          TRANSMISSION_ASYNC, 1))
    for comm, pdo in TPDO_COMM:
        steps.append(Step("download", f"TPDO {pdo.name} COB-ID", comm, 1,
                          pdo_id(node_id, pdo) | COB_NO_RTR, 4))
        steps.append(Step("download", f"TPDO {pdo.name} transmission type", comm, 2,
                          TRANSMISSION_ASYNC, 1))
    steps += [Step("download", "Timer 1 cycle time", TIMER1_CYCLE, 0, tpdo_period_ms, 4),
              Step("download", "Timer 1 TPDO mask", TIMER1_MASK, 0, tpdo_mask, 4)]
    for _ in range(3):
        steps += [Step("download", "controlword Shutdown", CONTROLWORD, 0, 0x06, 2),
                  Step("download", "controlword Fault reset", CONTROLWORD, 0, 0x80, 2)]
    steps += [Step("nmt", "start remote node", nmt=NmtCommand.START_REMOTE_NODE),
              Step("download", "controlword Shutdown", CONTROLWORD, 0, 0x06, 2),
              Step("download", "controlword Switch on", CONTROLWORD, 0, 0x07, 2),
              Step("download", "modes of operation = current", MODES_OF_OPERATION, 0,
                   CURRENT_MODE, 1),
              Step("download", "controlword Enable operation", CONTROLWORD, 0, 0x0F, 2),
              Step("upload", "statusword", STATUSWORD, 0, size=2)]
    return steps


@dataclass(frozen=True)
class StartupParams:
    sdo_timeout_s: float = 0.1  # per SDO request
    sdo_tries: int = 3  # per request, before the attempt fails
    attempts: int = 100  # whole-sequence attempts (the original: 100)
    retry_interval_s: float = 0.1  # between attempts (the original: 100 ms)
    tpdo_period_ms: int = 1
    tpdo_mask: int = TIMER1_POSITION_CURRENT  # Timer 1: which TPDOs each cycle

    def __post_init__(self) -> None:
        if not 0 < self.tpdo_mask <= TIMER1_ALL_TPDOS:
            raise ValueError(f"tpdo_mask must be 1..0x0F (bit 0 statusword, 1 position, "
                             f"2 velocity, 3 current), got {self.tpdo_mask:#x}")
        if self.tpdo_period_ms < 1:
            raise ValueError(f"tpdo_period_ms must be >= 1, got {self.tpdo_period_ms}")


@dataclass(frozen=True)
class DriveConstants:
    """Read at start-up. k_p in 0.1 A, k_s in Hz, k_i dimensionless."""

    k_p: int
    k_s: float
    k_i: int


def raw_constants(uploads: dict[tuple[int, int], int]) -> tuple[int, float, int]:
    """(k_p in 0.1 A, k_s in Hz, k_i) from the uploaded values of K_P,
    SWITCHING_FREQUENCY (fixed point, value / 65536 = kHz) and K_I, unchecked."""
    return (uploads[K_P], uploads[SWITCHING_FREQUENCY] / 65536.0 * 1000.0, uploads[K_I])


class StartupState(enum.Enum):
    IDLE = "idle"
    RUNNING = "running"
    WAITING_RETRY = "waiting to retry"
    DONE = "done"
    FAILED = "failed"


@dataclass
class DriveStartup:
    """Drive one node through ``startup_steps``. Feed it every frame from the node's SDO
    response ID with ``handle`` and call ``poll`` regularly; send what they return."""

    node_id: int
    name: str
    params: StartupParams = field(default_factory=StartupParams)

    def __post_init__(self) -> None:
        self.steps = startup_steps(self.node_id, self.params.tpdo_period_ms,
                                    self.params.tpdo_mask)
        self.state = StartupState.IDLE
        self.attempt = 0
        self.error: str | None = None
        self.history: list[str] = []  # one line per failed attempt
        self._i = 0
        self._tries = 0
        self._deadline = 0.0
        self._uploads: dict[tuple[int, int], int] = {}
        self.constants: DriveConstants | None = None

    @property
    def response_id(self) -> int:
        return sdo_tx_id(self.node_id)

    def start(self, now: float) -> list[Frame]:
        self.attempt = 0
        self.history.clear()
        self.error = None
        return self._begin_attempt(now)

    def _begin_attempt(self, now: float) -> list[Frame]:
        self.attempt += 1
        self.state = StartupState.RUNNING
        self._i = 0
        self._uploads.clear()
        return self._run(now)

    def _run(self, now: float) -> list[Frame]:
        """Send steps until one needs an answer."""
        out: list[Frame] = []
        while self._i < len(self.steps):
            step = self.steps[self._i]
            if step.kind == "nmt":
                assert step.nmt is not None
                out.append(build_nmt(step.nmt, self.node_id))
                self._i += 1
                continue
            self._tries = 1
            self._deadline = now + self.params.sdo_timeout_s
            out.append(self._request(step))
            return out
        self._finish(now)
        return out

    def _request(self, step: Step) -> Frame:
        if step.kind == "upload":
            return build_sdo_upload(self.node_id, step.index, step.subindex)
        return build_sdo_download(self.node_id, step.index, step.subindex, step.value,
                                  step.size)

    def _fail_attempt(self, now: float, why: str) -> list[Frame]:
        step = self.steps[self._i] if self._i < len(self.steps) else None
        where = f"step {self._i + 1}/{len(self.steps)} '{step.name}'" if step else "check"
        self.history.append(f"attempt {self.attempt}: {where}: {why}")
        if self.attempt >= self.params.attempts:
            self.state = StartupState.FAILED
            self.error = (
                f"{self.name} drive (node 0x{self.node_id:02X}) did not start after "
                f"{self.attempt} attempt(s); last: {where}: {why}. Check the drive's power "
                f"and enable input, the CAN wiring and termination, the bitrate (1 Mbit/s) "
                f"and the node ID.")
            return []
        self.state = StartupState.WAITING_RETRY
        self._deadline = now + self.params.retry_interval_s
        return []

    def _finish(self, now: float) -> None:
        sw = self.statusword
        kp, ks, ki = raw_constants(self._uploads)
        if sw is None or (sw & OPERATION_ENABLED_MASK[0]) != OPERATION_ENABLED_MASK[1]:
            st = state_of(sw) if sw is not None else None
            self._i = len(self.steps) - 1
            self._fail_attempt(now, f"statusword 0x{sw:04X} ({st.value if st else 'unknown'})"
                               f" is not 'operation enabled'" if sw is not None
                               else "no statusword")
            return
        if kp <= 0 or ks <= 0 or ki <= 0:
            self._i = 1
            self._fail_attempt(now, f"implausible drive constants k_p={kp}, k_s={ks}, k_i={ki}")
            return
        self.constants = DriveConstants(kp, ks, ki)
        self.state = StartupState.DONE

    def handle(self, frame: Frame, now: float) -> list[Frame]:
        """An SDO response from this node. Unexpected or malformed answers raise
        ProtocolError (the caller counts them); they do not derail the sequence."""
        if self.state != StartupState.RUNNING or frame.can_id != self.response_id:
            return []
        resp = parse_sdo_response(frame)
        step = self.steps[self._i]
        if (resp.index, resp.subindex) != (step.index, step.subindex):
            raise ProtocolError(f"{self.name}: SDO answer for 0x{resp.index:04X}:"
                                f"{resp.subindex:02X} while waiting for 0x{step.index:04X}:"
                                f"{step.subindex:02X}")
        if isinstance(resp, SdoAbortFrame):
            return self._fail_attempt(now, f"SDO abort 0x{resp.code:08X} ({resp.meaning})")
        if step.kind == "upload":
            if not isinstance(resp, SdoUploadData):
                raise ProtocolError(f"{self.name}: expected upload data for '{step.name}'")
            self._uploads[(step.index, step.subindex)] = resp.unsigned()
        elif not isinstance(resp, SdoDownloadAck):
            raise ProtocolError(f"{self.name}: expected a download ack for '{step.name}'")
        self._i += 1
        return self._run(now)

    def poll(self, now: float) -> list[Frame]:
        """Timeouts: re-send the pending request, fail the attempt, or start the next."""
        if self.state == StartupState.WAITING_RETRY and now >= self._deadline:
            return self._begin_attempt(now)
        if self.state != StartupState.RUNNING or now < self._deadline:
            return []
        step = self.steps[self._i]
        if self._tries < self.params.sdo_tries:
            self._tries += 1
            self._deadline = now + self.params.sdo_timeout_s
            return [self._request(step)]
        return self._fail_attempt(
            now, f"no answer after {self._tries} tries of {self.params.sdo_timeout_s * 1e3:.0f}"
            " ms")

    @property
    def statusword(self) -> int | None:
        """The statusword read back by the start-up's last step (None before it)."""
        return self._uploads.get((STATUSWORD, 0))

    @property
    def done(self) -> bool:
        return self.state in (StartupState.DONE, StartupState.FAILED)

    def next_deadline(self) -> float | None:
        """When ``poll`` next has work (for the driver's wait), or None."""
        if self.state in (StartupState.RUNNING, StartupState.WAITING_RETRY):
            return self._deadline
        return None
