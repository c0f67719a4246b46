"""The plant's RK4 step, compiled (numba): ``Plant.step``'s arithmetic, operation for
operation, so that its trajectories are the same bits as the NumPy version it replaced
(tests/unit/test_plant_kernel.py keeps a reference). In Python the step took about 290 µs
(five derivative evaluations of small-array glue around the compiled Kane solve): a third
of a core for the virtual Krang's 1 kHz, beside the daemon on a 2-core machine.

State layout: ``plant.IX``. Pushes: rows of (t_start, duration, point_body x, y, z in
x1y1z1 m, force_0 x, y, z in x0y0z0 N). Disturbance: (abs σ N·m, rel σ, u_L, u_R over the
step, u_L, u_R after it, common σ, u_c over the step, u_c after it), unused with ``dist_on``
False."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator.kane_kernel import solve_acc, wheel_rates
from estimator.kernel_cache import njit

Vec = NDArray[np.float64]

# IX (plant.py): X0, Y0, PSI, TH_L, TH_R, Q_IMU, X, XD, PSID, PHID
_PSI, _Q, _XD = 2, 5, 7


@njit(cache=True)
def _deriv(mc: Vec, r_w: float, track: float, per_amp: float, fric: float, dist: Vec,
           dist_on: bool, pushes: Vec, t: float, s: Vec, i_l: float, i_r: float, d: Vec,
           qdd: Vec, tau: Vec) -> None:
    """ṡ into ``d`` (10,), the accelerations into ``qdd`` (3,) and the wheel torques into
    ``tau`` (2,): Plant._deriv's arithmetic in its order."""
    psi, q = s[_PSI], s[_Q]
    xd, psid, phid = s[_XD], s[_XD + 1], s[_XD + 2]
    rel_l, rel_r = wheel_rates(mc, xd, psid, phid)
    m_l, m_r = i_l * per_amp, i_r * per_amp
    tau[0] = m_l - fric * rel_l
    tau[1] = m_r - fric * rel_r
    if dist_on:
        tau[0] += (dist[0] + dist[1] * abs(m_l)) * dist[2]
        tau[1] += (dist[0] + dist[1] * abs(m_r)) * dist[3]
        if dist[6] != 0.0:  # the factor common to both wheels
            tau[0] += dist[6] * m_l * dist[7]
            tau[1] += dist[6] * m_r * dist[7]
    e1 = e2 = e3 = 0.0
    first = True
    for k in range(pushes.shape[0]):
        if pushes[k, 0] <= t < pushes[k, 0] + pushes[k, 1]:
            sq, cq = math.sin(q), math.cos(q)
            py, pz, px = pushes[k, 3], pushes[k, 4], pushes[k, 2]
            r0, r1, r2 = sq * py - cq * pz, -px, cq * py + sq * pz
            fx, fy, fz = pushes[k, 5], pushes[k, 6], pushes[k, 7]
            g1, g2, g3 = fx, r0 * fy - r1 * fx, r0 * fz - r2 * fx
            if first:
                e1, e2, e3 = g1, g2, g3
                first = False
            else:
                e1, e2, e3 = e1 + g1, e2 + g2, e3 + g3
    a0, a1, a2 = solve_acc(mc, math.sin(q), math.cos(q), xd, psid, phid, tau[0], tau[1],
                           e1, e2, e3)[0]
    qdd[0], qdd[1], qdd[2] = a0, a1, a2
    d[0] = xd * math.cos(psi)
    d[1] = xd * math.sin(psi)
    d[2] = psid
    d[3] = xd / r_w - track * psid / (2 * r_w)
    d[4] = xd / r_w + track * psid / (2 * r_w)
    d[5] = -phid
    d[6] = xd
    d[7], d[8], d[9] = a0, a1, a2


@njit(cache=True)
def rk4_step(mc: Vec, r_w: float, track: float, per_amp: float, fric: float, dist: Vec,
             dist_on: bool, pushes: Vec, t: float, h: float, s: Vec, i_l: float,
             i_r: float, out: Vec, qdd: Vec, tau: Vec) -> None:
    """One RK4 step of ``h`` s from (``t``, ``s``) with the currents (A) held: the new state
    into ``out``, then the accelerations and wheel torques at it (the sensor models'), with
    the disturbance's next values (``dist[4:6]``, drawn for the next step)."""
    n = s.shape[0]
    k1, k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    tmp = np.empty(n)
    _deriv(mc, r_w, track, per_amp, fric, dist, dist_on, pushes, t, s, i_l, i_r, k1, qdd,
           tau)
    for j in range(n):
        tmp[j] = s[j] + h / 2 * k1[j]
    _deriv(mc, r_w, track, per_amp, fric, dist, dist_on, pushes, t + h / 2, tmp, i_l, i_r,
           k2, qdd, tau)
    for j in range(n):
        tmp[j] = s[j] + h / 2 * k2[j]
    _deriv(mc, r_w, track, per_amp, fric, dist, dist_on, pushes, t + h / 2, tmp, i_l, i_r,
           k3, qdd, tau)
    for j in range(n):
        tmp[j] = s[j] + h * k3[j]
    _deriv(mc, r_w, track, per_amp, fric, dist, dist_on, pushes, t + h, tmp, i_l, i_r, k4,
           qdd, tau)
    for j in range(n):
        out[j] = s[j] + h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j])
    dist[2], dist[3], dist[7] = dist[4], dist[5], dist[8]
    _deriv(mc, r_w, track, per_amp, fric, dist, dist_on, pushes, t + h, out, i_l, i_r, k1,
           qdd, tau)
