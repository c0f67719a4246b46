"""The batched replay: chunks of frames (``replay.bulk``) through one compiled loop that
decodes Krang's frames, runs the estimator feed and keeps the replay's statistics, without
a Python object per frame.

The loop runs the same compiled code as the daemon for everything that estimates
(``feed_kernel.feed_event`` → ``ekf_cycle.update``), so results are bit-identical to the
frame-by-frame ``Replay.frame`` path (tests/unit/test_replay_batch.py compares both on logs
with shoves, slips, lockout recoveries, flying and standing starts). What it decodes itself
is the 1 kHz traffic: the drives' feedback TPDOs, the DMU's halves and the host's current
commands, with the daemon's decoder (``krang_hw.app.frame_kernel.decode``). Every other
frame (SDO, NMT, foreign IDs, a malformed or FD frame, a drive entering its fault state)
is handed back to Python, which runs it through ``FrameEstimator.frame`` as online (its
``ProtocolState`` copied into ``KrangProtocol`` and back). Events before the filter starts
(its initialization, Python) come back the same way.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator import ekf_cycle as cyc
from estimator import ekf_kernel as kern
from estimator.kernel_cache import njit
from krang_hw.app import feed_kernel as fk
from krang_hw.app.frame_kernel import FAULT, N_IDS, R_PYTHON, ST_MASK, ST_VALUE, decode

__all__ = ["FAULT", "N_IDS", "ST_MASK", "ST_VALUE", "frame_stats", "record_update",
           "run_chunk"]

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]
# the replay's statistics: per ID slot (count, bits) and (first, last, dt_sum, dt_sq,
# max_gap); per sensor slot (updates, gated, finite NIS) and the NIS sum; directions
IDI_COUNT, IDI_BITS = 0, 1
IDF_FIRST, IDF_LAST, IDF_DT_SUM, IDF_DT_SQ, IDF_MAX_GAP = range(5)
SSI_UPDATES, SSI_GATED, SSI_FINITE = range(3)

# why run_chunk returned
DONE, ROWS_FULL, PYTHON_FRAME, PYTHON_DECODE, PYTHON_EVENT, STOP_AFTER = range(6)
# run_chunk's scalars rs: t0 (NaN until the first frame), rows in the buffer, updates in it
RS_T0, RS_ROWS, RS_UPDATES = range(3)


# --- compiled ---
@njit(cache=True)
def frame_stats(slot: int, t_rel: float, dlc: int, tx: int, bits_by_dlc: I64, id_i: I64,
                id_f: F64, dirs: I64) -> int:
    """One frame into its ID slot's statistics (``engine.IdStats.add``) and the direction
    counts; returns its bit times (``bits_by_dlc``: by data length 0..8)."""
    bits = bits_by_dlc[min(dlc, 8)]
    if id_i[slot, IDI_COUNT]:
        dt = t_rel - id_f[slot, IDF_LAST]
        id_f[slot, IDF_DT_SUM] += dt
        id_f[slot, IDF_DT_SQ] += dt * dt
        id_f[slot, IDF_MAX_GAP] = max(id_f[slot, IDF_MAX_GAP], dt)
    else:
        id_f[slot, IDF_FIRST] = t_rel
    id_i[slot, IDI_COUNT] += 1
    id_f[slot, IDF_LAST] = t_rel
    id_i[slot, IDI_BITS] += bits
    dirs[tx + 1] += 1
    return bits


@njit(cache=True)
def record_update(out: F64, t_rel: float, ss_i: I64, ss_f: F64, up_t: F64, up_slot: I64,
                  up_gated: I64, up_nis: F64, rs: F64) -> None:
    """One update's outcomes into the sensor statistics (``engine.SensorStats.add``) and the
    buffer the report's time bins are filled from."""
    for slot in range(kern.N_SLOTS):
        if out[kern.OUT_PRESENT + slot] == 0.0:
            continue
        nis = out[kern.OUT_NIS + slot]
        gated = out[kern.OUT_ACCEPTED + slot] == 0.0
        ss_i[slot, SSI_UPDATES] += 1
        if gated:
            ss_i[slot, SSI_GATED] += 1
        fin = math.isfinite(nis)
        if fin:
            ss_f[slot] += nis
            ss_i[slot, SSI_FINITE] += 1
        k = int(rs[RS_UPDATES])
        up_t[k] = t_rel
        up_slot[k] = slot
        up_gated[k] = 1 if gated else 0
        up_nis[k] = nis if fin else 0.0
        rs[RS_UPDATES] = k + 1


@njit(cache=True)
def push_row(e: tuple, ff: F64, ti: I64, rs: F64, rows_t: F64, rows_x: F64, rows_sig: F64,
             rows_ok: I64, rows_src: I64) -> None:
    """The estimate after an IMU update into the row buffer (``engine.Replay._row``)."""
    x, P, fs = e[3], e[4], e[12]
    r = int(rs[RS_ROWS])
    rows_t[r] = fs[cyc.FS_T]
    for i in range(6):
        rows_x[r, i] = x[i]
    kern.reported_sigma_into(e[1], x, P, e[6], rows_sig[r])
    rows_ok[r] = 1 if fk.ok_flag(e, ff) else 0
    rows_src[r] = ti[cyc.TI_SOURCE]
    rs[RS_ROWS] = r + 1


@njit(cache=True)
def run_chunk(ct: F64, cid: I64, cdlc: I64, cdata: NDArray[np.uint8], ctx: I64,
              est_mask: NDArray[np.bool_], i0: int, stop_at: int, routes: I64, sc: F64,
              pi: I64, pf: F64, st_mask: I64, st_value: I64, fault: int, bits_by_dlc: I64,
              e: tuple, ts: F64, ti: I64,
              ff: F64, fc: I64, rs: F64, id_i: I64, id_f: F64, dirs: I64, ss_i: I64,
              ss_f: F64, fb_t: F64, fb_bits: I64, up_t: F64, up_slot: I64, up_gated: I64,
              up_nis: F64, rows_t: F64, rows_x: F64, rows_sig: F64, rows_ok: I64,
              rows_src: I64, ev: F64) -> tuple[int, int]:
    """Frames i0.. of the chunk until one needs Python or the row buffer is full. Returns
    (the frame to go on with, why): DONE; ROWS_FULL; PYTHON_FRAME (that frame, whole: a
    CAN FD frame or an ID past 11 bits); PYTHON_DECODE (that frame: its statistics are kept, Python
    decodes it); PYTHON_EVENT (that frame is decoded; its event, before the filter runs, is
    in ``ev``: route, side, t, values); STOP_AFTER (frame ``stop_at`` is done)."""
    out = np.empty(kern.OUT_SIZE)
    v = np.zeros(9)
    n = ct.size
    cap = rows_t.size
    for i in range(i0, n):
        c = cid[i]
        if c >= N_IDS or cdlc[i] > 8:
            return i, PYTHON_FRAME
        t = ct[i]
        if math.isnan(rs[RS_T0]):
            rs[RS_T0] = t
        t_rel = t - rs[RS_T0]
        route = routes[c]
        bits = frame_stats(c, t_rel, cdlc[i], ctx[i], bits_by_dlc, id_i, id_f, dirs)
        fb_t[i] = t_rel
        fb_bits[i] = bits
        if not est_mask[i]:
            continue
        if route == R_PYTHON:
            return i, PYTHON_DECODE  # statistics kept: only the decoding is Python's
        code = decode(route, t, cdlc[i], cdata[i], sc, pi, pf, st_mask, st_value, fault, v)
        if code == -1:
            return i, PYTHON_DECODE
        if code >= 0:
            kind, side = code % 8, code // 8
            r = fk.feed_event(e, ts, ti, ff, fc, kind, side, t, v, out)
            if r == fk.PRE_INIT:
                ev[0], ev[1], ev[2] = route, side, t
                ev[3:12] = v
                return i, PYTHON_EVENT
            if r == fk.UPDATED:
                record_update(out, t_rel, ss_i, ss_f, up_t, up_slot, up_gated, up_nis, rs)
                if kind == fk.EV_IMU:
                    push_row(e, ff, ti, rs, rows_t, rows_x, rows_sig, rows_ok, rows_src)
        if i == stop_at:
            return i + 1, STOP_AFTER
        if rs[RS_ROWS] >= cap:
            return i + 1, ROWS_FULL
    return n, DONE


def warm_up() -> None:
    """Run every compiled function of the batched replay once on a tiny log: numba loads
    (or, the first time on a machine, compiles) them here (scripts/warm-kernels)."""
    import tempfile
    from pathlib import Path

    from replay.bulk import read_chunks
    from replay.engine import Replay

    lines = ["(1.000000) can0 040#0100020003000000", "(1.000100) can0 050#0100020003000000",
             "(1.000200) can0 123#01", "(1.000300) can0 2E3#270000000000"]
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "warm.log"
        log.write_text("\n".join(lines) + "\n")
        rep = Replay()
        rep.run_batched(read_chunks(log))
    e, ff, ti = rep.feed.ekf.kernel_arrays(), rep.feed.ff.copy(), rep.feed.torque.ti
    z = np.zeros(8)
    frame_stats(0, 0.0, 0, -1, np.zeros(9, dtype=np.int64), np.zeros((1, 2), dtype=np.int64),
                np.zeros((1, 5)), np.zeros(3, dtype=np.int64))
    record_update(np.zeros(kern.OUT_SIZE), 0.0, np.zeros((6, 3), dtype=np.int64), np.zeros(6),
                  z, np.zeros(8, dtype=np.int64), np.zeros(8, dtype=np.int64), z,
                  np.zeros(3))
    push_row(tuple(a.copy() for a in e), ff, ti, np.zeros(3), z, np.zeros((8, 6)),
             np.zeros((8, 6)), np.zeros(8, dtype=np.int64), np.zeros(8, dtype=np.int64))
