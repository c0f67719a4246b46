"""Comparing two estimate streams: this replay's rows against another CSV (a replay with
another tuning, a motion-capture reference: any CSV with a ``t`` column and some of the
state columns, SI units, angles in rad) or the ``/state`` channel of an MCAP file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay.engine import STATE_COLUMNS
from replay.logs import LogError

__all__ = ["compare", "load_stream"]

Vec = NDArray[np.float64]
STATES = STATE_COLUMNS[1:7]


def load_stream(path: str | Path, t0: float | None = None) -> dict[str, Vec]:
    """Columns of an estimate stream: ``t`` and whichever of the six states it has. An
    MCAP's ``/state`` (the daemon's or ``krang replay --out``'s) is on the frame clock; with
    ``t0`` (s, the replayed log's first frame on that clock) its ``t`` is made relative to
    it, as a replay's rows and CSVs are."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    with p.open("rb") as f:
        magic = f.read(5)
    cols: dict[str, list[float]] = {}
    if magic == b"\x89MCAP":
        from mcap.reader import make_reader

        with p.open("rb") as f:
            for _s, _c, m in make_reader(f).iter_messages(topics=["/state"]):
                d = json.loads(m.data)
                for k in ("t", *STATES):
                    if k in d:
                        cols.setdefault(k, []).append(float(d[k]))
        if t0 is not None and cols.get("t"):
            cols["t"] = [t - t0 for t in cols["t"]]
    else:
        try:
            data = np.genfromtxt(p, delimiter=",", names=True, dtype=float)
        except ValueError as e:
            raise LogError(f"{p}: not a CSV of estimates ({e})") from e
        names = data.dtype.names or ()
        if "t" not in names:
            raise LogError(f"{p}: no 't' column (have: {', '.join(names)})")
        for k in ("t", *STATES):
            if k in names:
                cols[k] = list(np.atleast_1d(data[k]))
    if not cols.get("t"):
        raise LogError(f"{p}: no estimates in it")
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def compare(mine: dict[str, Vec], other: dict[str, Vec], out_png: Path | None = None,
            labels: tuple[str, str] = ("replay", "other")) -> dict[str, float]:
    """RMSE per state of ``mine`` - ``other`` (``other`` interpolated at ``mine``'s times,
    over the times both cover); x and ψ compared relative to their first common value
    (each stream has its own zero). Optionally the side-by-side plot."""
    t = mine["t"]
    lo, hi = max(t[0], other["t"][0]), min(t[-1], other["t"][-1])
    keep = (t >= lo) & (t <= hi)
    rmse: dict[str, float] = {}
    if not keep.any():
        return rmse
    tk = t[keep]
    series = {}
    for k in STATES:
        if k not in mine or k not in other:
            continue
        a = mine[k][keep]
        b = np.interp(tk, other["t"], other[k])
        if k in ("x", "psi"):
            a, b = a - a[0], b - b[0]
        series[k] = (a, b)
        rmse[k] = float(math.sqrt(np.mean((a - b) ** 2)))
    if out_png is not None and series:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(len(series), 1, figsize=(12, 2.2 * len(series)),
                                 sharex=True, squeeze=False)
        for ax, (k, (a, b)) in zip(axes[:, 0], series.items(), strict=True):
            ax.plot(tk, a, lw=0.8, label=labels[0])
            ax.plot(tk, b, lw=0.8, ls="--", label=labels[1])
            ax.set_ylabel(f"{k}\nRMSE {rmse[k]:.3g}")
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=7)
        axes[-1, 0].set_xlabel("t [s]")
        fig.tight_layout()
        fig.savefig(out_png, dpi=90)
        plt.close(fig)
    return rmse
