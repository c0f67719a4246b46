"""CANopen frames Krang uses (CiA 301): NMT and expedited SDO, as pure build/parse
functions. Bytes in, typed values out; no I/O (see krang_hw/frames.py).

Why not the ``canopen`` package here: its SDO client runs on its own Network and bus
thread; the drive start-up must be a pure state machine driven by frames and timestamps.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from krang_hw.frames import Frame, ProtocolError

__all__ = [
    "ABORT_CODES",
    "NMT_ID",
    "NmtCommand",
    "SdoAbortFrame",
    "SdoDownloadAck",
    "SdoRequest",
    "SdoResponse",
    "SdoUploadData",
    "build_nmt",
    "build_sdo_abort",
    "build_sdo_download",
    "build_sdo_download_ack",
    "build_sdo_upload",
    "build_sdo_upload_reply",
    "parse_nmt",
    "parse_sdo_request",
    "parse_sdo_response",
    "sdo_rx_id",
    "sdo_tx_id",
]

NMT_ID = 0x000

# "SDO request COB-ID 0x600+id, SDO response 0x580+id, NMT on 0x000" (krang-hardware.md)
def sdo_rx_id(node_id: int) -> int:
    """COB-ID of SDO requests to ``node_id`` (client → server)."""
    return 0x600 + node_id


def sdo_tx_id(node_id: int) -> int:
    """COB-ID of SDO responses from ``node_id`` (server → client)."""
    return 0x580 + node_id


class NmtCommand(enum.IntEnum):
    START_REMOTE_NODE = 0x01
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


# NMT: byte 0 command specifier, byte 1 node id (0 = all)
NMT = struct.Struct("<BB")
# SDO: byte 0 command specifier, u16 index, u8 subindex, 4 data bytes
SDO = struct.Struct("<BHB4s")

# Command specifiers (byte 0)
CCS_DOWNLOAD_EXPEDITED = {4: 0x23, 3: 0x27, 2: 0x2B, 1: 0x2F}  # ccs=1, e=1, s=1, n=4-size
SCS_UPLOAD_EXPEDITED = {4: 0x43, 3: 0x47, 2: 0x4B, 1: 0x4F}  # scs=2, e=1, s=1
CCS_UPLOAD_REQUEST = 0x40
SCS_DOWNLOAD_ACK = 0x60
CS_ABORT = 0x80

ABORT_CODES: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x08000000: "general error",
    0x08000022: "data cannot be transferred because of the present device state",
}


def build_nmt(command: NmtCommand, node_id: int) -> Frame:
    return Frame(NMT_ID, NMT.pack(int(command), node_id))


def parse_nmt(frame: Frame) -> tuple[NmtCommand, int]:
    if frame.can_id != NMT_ID or len(frame.data) != 2:
        raise ProtocolError(f"NMT frame must be ID 0x000 with 2 bytes, got {frame}")
    cs, node = NMT.unpack(frame.data)
    try:
        return NmtCommand(cs), node
    except ValueError:
        raise ProtocolError(f"unknown NMT command 0x{cs:02X}") from None


def build_sdo_upload(node_id: int, index: int, subindex: int) -> Frame:
    return Frame(sdo_rx_id(node_id), SDO.pack(CCS_UPLOAD_REQUEST, index, subindex, bytes(4)))


def build_sdo_download(node_id: int, index: int, subindex: int, value: int, size: int) -> Frame:
    """Expedited download of an unsigned or signed integer of ``size`` bytes (1, 2, 4)."""
    if size not in CCS_DOWNLOAD_EXPEDITED:
        raise ValueError(f"expedited SDO carries 1-4 bytes, not {size}")
    payload = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little").ljust(4, b"\0")
    return Frame(sdo_rx_id(node_id), SDO.pack(CCS_DOWNLOAD_EXPEDITED[size], index, subindex,
                                              payload))


def build_sdo_upload_reply(node_id: int, index: int, subindex: int, value: int,
                           size: int) -> Frame:
    payload = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little").ljust(4, b"\0")
    return Frame(sdo_tx_id(node_id), SDO.pack(SCS_UPLOAD_EXPEDITED[size], index, subindex,
                                              payload))


def build_sdo_download_ack(node_id: int, index: int, subindex: int) -> Frame:
    return Frame(sdo_tx_id(node_id), SDO.pack(SCS_DOWNLOAD_ACK, index, subindex, bytes(4)))


def build_sdo_abort(node_id: int, index: int, subindex: int, code: int,
                    from_server: bool = True) -> Frame:
    cob = sdo_tx_id(node_id) if from_server else sdo_rx_id(node_id)
    return Frame(cob, SDO.pack(CS_ABORT, index, subindex, code.to_bytes(4, "little")))


@dataclass(frozen=True, slots=True)
class SdoUploadData:
    index: int
    subindex: int
    data: bytes  # 1-4 bytes, little-endian

    def unsigned(self) -> int:
        return int.from_bytes(self.data, "little")


@dataclass(frozen=True, slots=True)
class SdoDownloadAck:
    index: int
    subindex: int


@dataclass(frozen=True, slots=True)
class SdoAbortFrame:
    index: int
    subindex: int
    code: int

    @property
    def meaning(self) -> str:
        return ABORT_CODES.get(self.code, "unknown abort code")


SdoResponse = SdoUploadData | SdoDownloadAck | SdoAbortFrame


def _check_sdo(frame: Frame) -> tuple[int, int, int, bytes]:
    if len(frame.data) != 8:
        raise ProtocolError(f"SDO frame must have 8 data bytes, got {len(frame.data)}: {frame}")
    return SDO.unpack(frame.data)


def parse_sdo_response(frame: Frame) -> SdoResponse:
    """A server's answer (0x580 + id)."""
    cs, index, sub, payload = _check_sdo(frame)
    if cs == CS_ABORT:
        return SdoAbortFrame(index, sub, int.from_bytes(payload, "little"))
    if cs == SCS_DOWNLOAD_ACK:
        return SdoDownloadAck(index, sub)
    if cs & 0xE0 == 0x40:  # upload response
        if cs & 0x02:  # expedited
            size = 4 - ((cs >> 2) & 0x3) if cs & 0x01 else 4
            return SdoUploadData(index, sub, payload[:size])
        raise ProtocolError(f"segmented SDO upload of 0x{index:04X}:{sub:02X} is not supported "
                            "(every object Krang uses fits in 4 bytes)")
    raise ProtocolError(f"SDO response with unknown command specifier 0x{cs:02X}")


@dataclass(frozen=True, slots=True)
class SdoRequest:
    """A client's request as a server sees it: upload (data None) or expedited download."""

    index: int
    subindex: int
    data: bytes | None


def parse_sdo_request(frame: Frame) -> SdoRequest:
    cs, index, sub, payload = _check_sdo(frame)
    if cs == CCS_UPLOAD_REQUEST:
        return SdoRequest(index, sub, None)
    if cs & 0xE0 == 0x20 and cs & 0x02:
        size = 4 - ((cs >> 2) & 0x3) if cs & 0x01 else 4
        return SdoRequest(index, sub, payload[:size])
    raise ProtocolError(f"SDO request with unsupported command specifier 0x{cs:02X}")
