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

from dataclasses import MISSING, dataclass, fields
from typing import Any, Final, TypeVar

__all__ = ["NOT_MODELLED", "BusError", "Frame", "KrangError", "NotModelled", "ProtocolError",
           "SdoAbort", "StartupError", "fast_init"]

T = TypeVar("T")


def fast_init(cls: type[T]) -> type[T]:
    """A frozen slots dataclass with an ``__init__`` of the same signature that sets each
    slot through its descriptor, where the generated one calls ``object.__setattr__`` per
    field (frozen ``__setattr__`` refuses): 0.44 against 0.72 µs a ``Frame`` (its
    ``__post_init__`` check included), 0.69 against 1.09 µs a ``WheelFeedback``, and the
    receive path makes one of each per frame, 7,000 a second. Still frozen: assignment
    after ``__init__`` raises as before."""
    fs = fields(cls)  # type: ignore[arg-type]
    ns: dict[str, Any] = {}
    params, body = ["self"], []
    for f in fs:
        if f.default_factory is not MISSING:
            raise TypeError(f"fast_init: {cls.__name__}.{f.name} has a default factory")
        ns[f"_set_{f.name}"] = cls.__dict__[f.name].__set__
        if f.default is MISSING:
            params.append(f.name)
        else:
            ns[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
        body.append(f"    _set_{f.name}(self, {f.name})")
    if hasattr(cls, "__post_init__"):
        body.append("    self.__post_init__()")
    exec(f"def __init__({', '.join(params)}):\n" + "\n".join(body), ns)
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__  # type: ignore[misc]
    cls.__init__ = init  # type: ignore[misc]
    return cls


@fast_init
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
