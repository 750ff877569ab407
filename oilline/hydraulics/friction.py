"""Darcy friction factor over the whole flow range, zero flow included.

Laminar ``64/Re`` below Re 2000, Colebrook-White above Re 4000 (Newton on
``1/sqrt(lambda)`` from the Swamee-Jain start, to ``|d lambda| < tol``), and
between them a cubic in Re that matches value and slope of both laws at the
ends (the same idea as EPANET's Dunlop interpolation), so the friction
gradient is continuous and has a continuous derivative in Q.

The friction gradient is written as ``lambda(Re) Re`` times a regular factor,
so Q = 0 is regular: in laminar flow the gradient is linear in Q.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "RE_LAMINAR",
    "RE_TURBULENT",
    "reynolds",
    "swamee_jain",
    "colebrook",
    "friction_factor",
    "friction_factor_array",
    "friction_gradient_pa_m",
    "friction_gradient_array_pa_m",
]

RE_LAMINAR = 2000.0
RE_TURBULENT = 4000.0
_LN10 = math.log(10.0)


def reynolds(flow_m3_s: float, diameter_m: float, viscosity_m2_s: float) -> float:
    """Reynolds number Re = |Q| D / (A nu). [-]"""
    area = math.pi * diameter_m**2 / 4.0
    return abs(flow_m3_s) * diameter_m / (area * viscosity_m2_s)


def swamee_jain(re: float, relative_roughness: float) -> float:
    """Explicit approximation (7) of the study, the Newton start. Valid for Re > ~4000."""
    return 0.25 / math.log10(relative_roughness / 3.7 + 5.74 / re**0.9) ** 2


def colebrook(re: float, relative_roughness: float, tol: float = 1e-10, max_iter: int = 50) -> float:
    """Colebrook-White friction factor (6), solved by Newton's method on x = 1/sqrt(lambda).

    Parameters
    ----------
    re : float
        Reynolds number, > 0. [-]
    relative_roughness : float
        epsilon / D. [-]
    tol : float
        Stop when the change in lambda is below this. [-]
    """
    r = relative_roughness / 3.7
    c = 2.51 / re
    lam = swamee_jain(re, relative_roughness)
    x = 1.0 / math.sqrt(lam)
    for _ in range(max_iter):
        arg = r + c * x
        g = x + 2.0 * math.log10(arg)
        dg = 1.0 + 2.0 * c / (arg * _LN10)
        x -= g / dg
        lam_new = 1.0 / (x * x)
        if abs(lam_new - lam) < tol:
            return lam_new
        lam = lam_new
    raise ArithmeticError(f"Colebrook-White did not converge at Re={re:g}")


def _colebrook_slope(re: float, relative_roughness: float, tol: float) -> float:
    """d lambda / d Re of Colebrook-White, by implicit differentiation."""
    lam = colebrook(re, relative_roughness, tol)
    x = 1.0 / math.sqrt(lam)
    r = relative_roughness / 3.7
    arg = r + 2.51 * x / re
    # g(x, Re) = x + 2 log10(r + 2.51 x / Re) = 0
    dg_dx = 1.0 + 2.0 * (2.51 / re) / (arg * _LN10)
    dg_dre = 2.0 * (-2.51 * x / re**2) / (arg * _LN10)
    dx_dre = -dg_dre / dg_dx
    return -2.0 / x**3 * dx_dre


def _transition_cubic(relative_roughness: float, tol: float) -> tuple[float, float, float, float]:
    """Hermite cubic in Re on [2000, 4000] matching laminar and Colebrook value and slope."""
    r0, r1 = RE_LAMINAR, RE_TURBULENT
    f0, s0 = 64.0 / r0, -64.0 / r0**2
    f1, s1 = colebrook(r1, relative_roughness, tol), _colebrook_slope(r1, relative_roughness, tol)
    return f0, s0 * (r1 - r0), f1, s1 * (r1 - r0)


_cubic_cache: dict[tuple[float, float], tuple[float, float, float, float]] = {}


def _transition(re: float, relative_roughness: float, tol: float) -> float:
    key = (relative_roughness, tol)
    coeffs = _cubic_cache.get(key)
    if coeffs is None:
        coeffs = _cubic_cache[key] = _transition_cubic(relative_roughness, tol)
    f0, m0, f1, m1 = coeffs
    t = (re - RE_LAMINAR) / (RE_TURBULENT - RE_LAMINAR)
    h00 = 2 * t**3 - 3 * t**2 + 1
    h10 = t**3 - 2 * t**2 + t
    h01 = -2 * t**3 + 3 * t**2
    h11 = t**3 - t**2
    return h00 * f0 + h10 * m0 + h01 * f1 + h11 * m1


def friction_factor(re: float, relative_roughness: float, tol: float = 1e-10) -> float:
    """Darcy friction factor at any Re > 0 (laminar, transition, turbulent). [-]"""
    if re <= 0.0:
        raise ValueError("friction_factor needs Re > 0; use friction_gradient_pa_m at Q = 0")
    if re <= RE_LAMINAR:
        return 64.0 / re
    if re < RE_TURBULENT:
        return _transition(re, relative_roughness, tol)
    return colebrook(re, relative_roughness, tol)


def friction_gradient_pa_m(
    flow_m3_s: float,
    viscosity_m2_s: float,
    diameter_m: float,
    roughness_m: float,
    density_kg_m3: float,
    tol: float = 1e-10,
) -> float:
    """Frictional pressure gradient lambda rho / (2 D A^2) Q|Q|, signed with Q. [Pa/m]

    Regular at Q = 0 (returns 0; linear in Q in the laminar range).
    """
    area = math.pi * diameter_m**2 / 4.0
    re = abs(flow_m3_s) * diameter_m / (area * viscosity_m2_s)
    if re == 0.0:
        return 0.0
    if re <= RE_LAMINAR:
        # 64/Re * Q|Q| = 64 nu A / D * Q: exact laminar (Hagen-Poiseuille), no division by Q.
        return 64.0 * viscosity_m2_s * area / diameter_m * density_kg_m3 / (2.0 * diameter_m * area**2) * flow_m3_s
    lam = friction_factor(re, roughness_m / diameter_m, tol)
    return lam * density_kg_m3 / (2.0 * diameter_m * area**2) * flow_m3_s * abs(flow_m3_s)


def friction_factor_array(
    re: NDArray[np.float64], relative_roughness: float, tol: float = 1e-10, max_iter: int = 50
) -> NDArray[np.float64]:
    """Vectorised :func:`friction_factor` for an array of Re > 0 (the MOC grid). [-]"""
    re = np.asarray(re, dtype=float)
    out = np.empty_like(re)
    lam_mask = re <= RE_LAMINAR
    out[lam_mask] = 64.0 / re[lam_mask]
    tr_mask = (re > RE_LAMINAR) & (re < RE_TURBULENT)
    if np.any(tr_mask):
        out[tr_mask] = [_transition(v, relative_roughness, tol) for v in re[tr_mask]]
    tu_mask = re >= RE_TURBULENT
    if np.any(tu_mask):
        ret = re[tu_mask]
        r = relative_roughness / 3.7
        c = 2.51 / ret
        lam = 0.25 / np.log10(r + 5.74 / ret**0.9) ** 2
        x = 1.0 / np.sqrt(lam)
        for _ in range(max_iter):
            arg = r + c * x
            x = x - (x + 2.0 * np.log10(arg)) / (1.0 + 2.0 * c / (arg * _LN10))
            lam_new = 1.0 / (x * x)
            done = np.max(np.abs(lam_new - lam)) < tol
            lam = lam_new
            if done:
                break
        else:
            raise ArithmeticError("Colebrook-White did not converge on the grid")
        out[tu_mask] = lam
    return out


def friction_gradient_array_pa_m(
    flow_m3_s: NDArray[np.float64],
    viscosity_m2_s: float,
    diameter_m: float,
    roughness_m: float,
    density_kg_m3: float,
    tol: float = 1e-10,
) -> NDArray[np.float64]:
    """Vectorised :func:`friction_gradient_pa_m`. [Pa/m]"""
    q = np.asarray(flow_m3_s, dtype=float)
    area = math.pi * diameter_m**2 / 4.0
    re = np.abs(q) * diameter_m / (area * viscosity_m2_s)
    k = density_kg_m3 / (2.0 * diameter_m * area**2)
    out = 64.0 * viscosity_m2_s * area / diameter_m * k * q  # laminar branch, also exact at Q = 0
    above = re > RE_LAMINAR
    if np.any(above):
        lam = friction_factor_array(re[above], roughness_m / diameter_m, tol)
        out[above] = lam * k * q[above] * np.abs(q[above])
    return out
