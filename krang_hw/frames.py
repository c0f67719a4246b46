"""The frame type of the protocol layer, and the errors of krang-hw.

Protocol modules (``canopen_codec``, ``amc_codec``, ``dmu_codec``, ``ds402``, ``startup``,
``imu_stream``, ``torque``, ``protocol``) may import only this module, ``scaling`` and the
standard library's pure parts: no ``socket``, ``can``, ``zenoh``, ``asyncio``, ``threading``
or ``time``. Timestamps come in as arguments. tests/unit/test_sans_io.py keeps it so.

Exception tree::

    KrangError
     ├── ProtocolError          a frame that cannot be what its ID says (wrong DLC, bad value)
     │    └── SdoAbort          the remote SDO server aborted a transfer (has .code)
     ├── StartupError           a device did not come up; says which step and why
     └── BusError (OSError)     the CAN interface failed; raised ``from`` the OSError
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

__all__ = ["NOT_MODELLED", "BusError", "Frame", "KrangError", "NotModelled", "ProtocolError",
           "SdoAbort", "StartupError"]


@dataclass(frozen=True, slots=True)
class Frame:
    """A classic CAN frame: 11-bit ``can_id``, 0-8 data bytes, receive time in s (kernel
    timestamp on SocketCAN; 0.0 for frames not yet sent)."""

    can_id: int
    data: bytes
    timestamp: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.can_id <= 0x7FF:
            raise ValueError(f"CAN ID 0x{self.can_id:X} is not an 11-bit identifier")
        if len(self.data) > 8:
            raise ValueError(f"classic CAN carries at most 8 data bytes, got {len(self.data)}")

    def __str__(self) -> str:  # candump's compact form
        return f"{self.can_id:03X}#{self.data.hex().upper()}"


class NotModelled:
    """The type of ``NOT_MODELLED``: a frame a receive loop read that the protocol layer
    does not model (error, remote, extended, FD), counted and skipped."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "NOT_MODELLED"


NOT_MODELLED: Final = NotModelled()


class KrangError(Exception):
    """Root of krang-hw's errors."""


class ProtocolError(KrangError):
    """A frame that cannot be decoded as what its identifier says."""


class SdoAbort(ProtocolError):
    """The SDO server aborted the transfer of ``index``:``subindex`` with ``code``."""

    def __init__(self, node_id: int, index: int, subindex: int, code: int, meaning: str):
        super().__init__(f"node 0x{node_id:02X}: SDO abort 0x{code:08X} ({meaning}) on "
                         f"0x{index:04X}:{subindex:02X}")
        self.node_id, self.index, self.subindex, self.code = node_id, index, subindex, code


class StartupError(KrangError):
    """A device did not start; the message names the step, the retries and what to check."""


class BusError(KrangError, OSError):
    """The CAN interface failed (raised from the underlying OSError, errno kept)."""
