"""The replay report: PNG plots and an ``index.html`` that shows them with the summary.

- ``states.png``: the six states with their ±2σ band;
- ``nis.png``: per sensor the mean NIS of each 0.1-s bin with its 95% band (consistent
  filter: inside it about 95% of the time), and the fraction of gated updates;
- ``bus.png``: frame rate and inter-arrival jitter per COB-ID, bus load over time.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

import numpy as np

from replay.engine import Replay

__all__ = ["write_report"]

_LABELS = (("x", "m"), ("ψ", "rad"), ("φ", "deg"), ("ẋ", "m/s"), ("ψ̇", "rad/s"),
           ("φ̇", "deg/s"))


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _states(rep: Replay, out: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    if rep.series:
        t = np.array([r.t for r in rep.series])
        x = np.array([r.state for r in rep.series])
        s = np.array([r.sigma for r in rep.series])
        for i, ax in enumerate(axes.T.ravel()):
            k = 180.0 / math.pi if i in (2, 5) else 1.0
            ax.plot(t, x[:, i] * k, lw=0.8, color="C0")
            ax.fill_between(t, (x[:, i] - 2 * s[:, i]) * k, (x[:, i] + 2 * s[:, i]) * k,
                            color="C0", alpha=0.25, lw=0)
            name, unit = _LABELS[i]
            ax.set_ylabel(f"{name} [{unit}]")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s] from the log's first frame")
    fig.suptitle("Estimate with ±2σ")
    fig.tight_layout()
    fig.savefig(out / "states.png", dpi=90)
    plt.close(fig)


def _nis(rep: Replay, out: Path) -> None:
    from scipy.stats import chi2

    plt = _plt()
    sensors = [s for s in rep.sensors.values() if s.updates]
    fig, axes = plt.subplots(len(sensors) + 1, 1, figsize=(12, 2.2 * (len(sensors) + 1)),
                             sharex=True, squeeze=False)
    for ax, s in zip(axes[:-1, 0], sensors, strict=False):
        t, sums = s.bins.series()
        n = sums[:, 0]
        mean = sums[:, 2] / np.maximum(n, 1)
        nn = max(1, int(np.median(n)))
        lo, hi = chi2.ppf([0.025, 0.975], nn * s.dof) / nn
        ax.semilogy(t, np.maximum(mean, 1e-3), lw=0.8, label=f"{s.name}: bin mean NIS")
        ax.axhspan(lo, hi, color="C2", alpha=0.2, label=f"95% band ({nn} updates/bin)")
        ax.axhline(s.dof, color="C2", lw=0.6)
        ax.set_ylabel(f"NIS ({s.dof} dof)")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    ax = axes[-1, 0]
    for s in sensors:
        t, sums = s.bins.series()
        ax.plot(t, sums[:, 1] / np.maximum(sums[:, 0], 1.0), lw=0.8, label=s.name)
    ax.set_ylabel("gated fraction")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "nis.png", dpi=90)
    plt.close(fig)


def _bus(rep: Replay, out: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(12, 8))
    ids = sorted(rep.ids)
    names = [f"0x{c:03X}" for c in ids]
    axes[0].bar(names, [rep.ids[c].rate_hz for c in ids])
    axes[0].set_ylabel("frames/s")
    axes[1].bar(names, [rep.ids[c].jitter_s * 1e6 for c in ids],
                label="σ(Δt) of the estimator's times")
    axes[1].bar(names, [rep.ids[c].max_gap * 1e6 for c in ids], alpha=0.3, label="max gap")
    # the sensors' frames are dated on their devices' schedules: the bus's own jitter is
    # their stamps' spread about them
    sch = rep.est.clock.schedule.summary()
    if sch:
        axes[1].bar(names, [sch[c][1] * 1e6 if c in sch else 0.0 for c in ids], alpha=0.6,
                    label="stamps' σ about the device's schedule")
    axes[1].set_yscale("log")
    axes[1].set_ylabel("µs")
    axes[1].legend(fontsize=7)
    for ax in axes[:2]:
        ax.tick_params(axis="x", labelrotation=60, labelsize=7)
    t, bits = rep.bins_bits.series()
    bitrate = float(rep.config.tables["bus"]["bitrate"])
    axes[2].plot(t, 100.0 * bits[:, 0] / (bitrate * rep.bins_bits.width), lw=0.8)
    axes[2].set_ylabel("bus load [%] (worst-case stuffing)")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "bus.png", dpi=90)
    plt.close(fig)


def write_report(rep: Replay, out: Path, title: str) -> Path:
    """Plots and index.html into ``out``; returns the index's path."""
    out.mkdir(parents=True, exist_ok=True)
    _states(rep, out)
    _nis(rep, out)
    _bus(rep, out)
    s = rep.summary()
    rows = []
    for name, d in s["sensors"].items():  # type: ignore[union-attr]
        lo, hi = d["nis_band_95"]
        rows.append(f"<tr><td>{name}</td><td>{d['updates']}</td><td>{d['gated']} "
                    f"({100 * d['gated_fraction']:.2f}%)</td><td>{d['mean_nis']:.2f}</td>"
                    f"<td>{lo:.2f}–{hi:.2f}</td><td>{d['recoveries']}</td></tr>")
    esc = html.escape
    assumed = " (assumed from the configuration)" if s["assumed_constants"] else ""
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}}
td,th{{padding:2px 10px;text-align:right}}</style></head><body>
<h1>krang replay: {esc(title)}</h1>
<p>{s['duration_s']:.2f} s of log, {s['rows']} estimates, start: {esc(str(s['start_kind']))}
at {s['started_at_s'] or 0.0:.3f} s; bus load {s['bus_load_percent']:.1f}% (worst-case
stuffing); push alarms {s['push_alarms']}; torque noise at the end
{s['torque_noise_scale']:.2f}× the configured variance; drive constants
{esc(str(s['constants']))}{assumed}.</p>
<table><tr><th>sensor</th><th>updates</th><th>gated</th><th>mean NIS</th>
<th>95% band</th><th>recoveries</th></tr>{''.join(rows)}</table>
<h2>States</h2><img src="states.png" width="100%">
<h2>Innovations</h2><img src="nis.png" width="100%">
<h2>Bus</h2><img src="bus.png" width="100%">
<h2>Frames</h2><pre>{esc(str(s['frames']))}
malformed: {esc(str(s['malformed']))}</pre>
</body></html>"""
    index = out / "index.html"
    index.write_text(page)
    return index
