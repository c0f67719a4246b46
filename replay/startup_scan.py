"""The drives' constants from a log's own start-up.

A log recorded from the robot's power-up (``candump -l can0`` running while ``krang run``
starts) holds each drive's SDO uploads of k_p, the switching frequency and k_i: the values
the drive reported, which may differ from the configuration (a drive tuned to another peak
current scales every current by it). Such a log is replayed with them; a log that starts
mid-stream has none, and the configuration's serve, as before.

Pure: frames in, constants out; the scan stops where feedback traffic has begun for both
drives (the start-up precedes it), so a long log costs a few frames."""

from __future__ import annotations

from collections.abc import Iterable

from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.canopen_codec import SdoUploadData, parse_sdo_response, sdo_tx_id
from krang_hw.frames import Frame, ProtocolError
from krang_hw.protocol import Side
from krang_hw.startup import K_I, K_P, SWITCHING_FREQUENCY, DriveConstants, raw_constants

__all__ = ["logged_constants"]

_WANTED = (K_P, SWITCHING_FREQUENCY, K_I)


def logged_constants(frames: Iterable[Frame], nodes: dict[Side, int],
                     after_feedback: int = 2000) -> dict[Side, DriveConstants]:
    """Each drive's constants from the last complete set of upload answers (0x580 + node)
    before its feedback TPDOs flow; only drives whose three answers are all there and
    plausible (each > 0). ``after_feedback``: frames scanned once both drives' position
    TPDOs have appeared (a start-up's answers come before them; a few stragglers may not)."""
    response = {sdo_tx_id(n): side for side, n in nodes.items()}
    position = {pdo_id(n, Pdo.POSITION) for n in nodes.values()}
    uploads: dict[Side, dict[tuple[int, int], int]] = {side: {} for side in nodes}
    found: dict[Side, DriveConstants] = {}
    seen_feedback: set[int] = set()
    left = after_feedback
    for f in frames:
        side = response.get(f.can_id)
        if side is not None:
            try:
                r = parse_sdo_response(f)
            except ProtocolError:
                continue  # a malformed answer: the start-up retried it, or the log is damaged
            key = (r.index, r.subindex)
            if isinstance(r, SdoUploadData) and key in _WANTED:
                u = uploads[side]
                u[key] = r.unsigned()
                if len(u) == len(_WANTED):
                    kp, ks, ki = raw_constants(u)
                    if kp > 0 and ks > 0 and ki > 0:
                        found[side] = DriveConstants(kp, ks, ki)
        elif f.can_id in position:
            seen_feedback.add(f.can_id)
        if len(seen_feedback) == len(position):
            left -= 1
            if left <= 0:
                break
    return found
