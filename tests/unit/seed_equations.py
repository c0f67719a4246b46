"""The seed's typeset equations, transcribed as printed (OCR text of
../shared/seed/000_d3c6221e2294c71b.txt), typos included. Tests compare them with the
derivation; docs/model.md lists every disagreement. Do not "fix" this file: it is the seed."""

from __future__ import annotations

import sympy as sp


def eq27(sym: dict[str, sp.Symbol], speeds: tuple[sp.Symbol, ...]) -> tuple[sp.Matrix, sp.Matrix]:
    """Seed eq. 27: A and C exactly as typeset (rows/columns in the order ẋ, ψ̇, φ̇)."""
    xd, psid, phid = speeds
    q = sym["q_imu"]
    mB, mw, L, R = sym["m_B"], sym["m_w"], sym["L"], sym["R"]
    YYw, ZZw = sym["YY_w"], sym["ZZ_w"]
    MX, MY, MZ = sym["MX_B"], sym["MY_B"], sym["MZ_B"]
    XX, YY, ZZ = sym["XX_B"], sym["YY_B"], sym["ZZ_B"]
    XY, XZ, YZ = sym["XY_B"], sym["XZ_B"], sym["YZ_B"]
    s, c = sp.sin(q), sp.cos(q)
    M1 = MY * c + MZ * s
    M2 = MZ * c - MY * s
    M3 = ZZ * s**2 + YY * c**2 + YZ * c * s
    M4 = XZ * s + XY * c + MX / mB * M1
    M5 = -XZ * c + XY * s + MX / mB * M2
    M6 = (MY**2 + MZ**2) / mB
    M8 = YZ * sp.cos(2 * q) + (ZZ - YY) * c * s
    M7 = ((MZ**2 - MY**2) * sp.sin(2 * q) + 2 * MX * MZ * sp.cos(2 * q)) / mB - 2 * M8
    A = sp.Matrix([
        [mB + 2 * mw + 2 * YYw / R**2, MX, -M1],
        [MX, mw * L**2 / 2 + YYw * L**2 / (2 * R**2) + 2 * ZZw + M2**2 / mB + M3 + MX**2 / mB,
         M4],
        [-M1, M4, M6 + XX],
    ])
    C = sp.Matrix([
        [0, M2 * psid, M2 * phid],
        [-M2 * psid / 2, -M2 * xd / 2 + M7 * phid / 2, M5 * phid + M7 * psid / 2],
        [0, M8 - M1 * M2 / mB, 0],
    ])
    return A, C


def eq33(speeds: tuple[sp.Symbol, ...]) -> tuple[sp.Matrix, sp.Matrix, dict[str, sp.Symbol]]:
    """Seed eq. 33 (our model in the symbols of Kim et al. [1]), as typeset."""
    xd, psid, phid = speeds
    names = ["m_S", "m_C", "I_w2", "I_w3", "I_1", "I_2", "I_3", "d", "L", "R", "phi"]
    k = {n: sp.Symbol(n, real=True) for n in names}
    mS, mC, Iw2, Iw3 = k["m_S"], k["m_C"], k["I_w2"], k["I_w3"]
    I2, I3, d, L, R, phi = k["I_2"], k["I_3"], k["d"], k["L"], k["R"], k["phi"]
    sf, cf = sp.sin(phi), sp.cos(phi)
    A = sp.Matrix([
        [mS + 2 * mC + 2 * Iw3 / R**2, 0, -mS * d * cf],
        [0, 2 * mC * L**2 + 2 * Iw3 * L**2 / R**2 + 2 * Iw2 + mS * d**2 * sf**2 + I2, 0],
        [-mS * d * cf, 0, mS * d**2 + I3],
    ])
    C = sp.Matrix([
        [0, mS * d * sf * psid, mS * d * sf * phid],
        [-mS * d * sf * psid / 2, -mS * d * sf * xd / 2 + mS * d**2 * sp.sin(2 * phi) * phid / 2,
         mS * d**2 * sp.sin(2 * phi) * psid / 2],
        [0, -mS * d**2 * sp.sin(2 * phi) * psid / 2, 0],
    ])
    return A, C, k


def eq28(speeds: tuple[sp.Symbol, ...], k: dict[str, sp.Symbol]) -> tuple[sp.Matrix, sp.Matrix]:
    """Seed eq. 28: Kim et al.'s model as the seed re-derived it (other side of the equation)."""
    _xd, psid, phid = speeds
    mS, mC, Iw2, Iw3 = k["m_S"], k["m_C"], k["I_w2"], k["I_w3"]
    I2, I3, d, L, R, phi = k["I_2"], k["I_3"], k["d"], k["L"], k["R"], k["phi"]
    sf, cf = sp.sin(phi), sp.cos(phi)
    A = sp.Matrix([
        [-(mS + 2 * mC + 2 * Iw3 / R**2), 0, mS * d * cf],
        [0, -(2 * mC * L**2 + 2 * Iw3 * L**2 / R**2 + 2 * Iw2 + mS * d**2 * sf**2 + I2), 0],
        [mS * d * cf, 0, -(mS * d**2 + I3)],
    ])
    C = sp.Matrix([
        [0, -mS * d * sf * psid, -mS * d * sf * phid],
        [0, -mS * d**2 * sf * cf * phid, 0],
        [0, mS * d**2 * sf * cf * psid, 0],
    ])
    return A, C


def rhs(sym: dict[str, sp.Symbol]) -> sp.Matrix:
    """Seed §5.3, eq1-eq3, for one end-effector force F at r and torque T (components in
    x0y0z0), as typeset but with one end effector (the seed's E_ry is its r_ry)."""
    q = sym["q_imu"]
    R, L, g = sym["R"], sym["L"], sym["g"]
    tl, tr = sym["tau_L"], sym["tau_R"]
    MY, MZ = sym["MY_B"], sym["MZ_B"]
    Fx, Fy, Fz = sym["F_x"], sym["F_y"], sym["F_z"]
    rx, ry, rz = sym["r0_x"], sym["r0_y"], sym["r0_z"]
    Ty, Tz = sym["T_y"], sym["T_z"]
    return sp.Matrix([
        tl / R + tr / R + Fx,
        -L / (2 * R) * tl + L / (2 * R) * tr + Tz + rx * Fy - ry * Fx,
        tl + tr + g * (MZ * sp.cos(q) - MY * sp.sin(q)) - Ty + rx * Fz - rz * Fx,
    ])
