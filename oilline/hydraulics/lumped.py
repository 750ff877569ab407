"""Time stepping of the lumped flow dynamics (12).

Classical RK4 on sub-steps of the control cycle. With the flow time constant
of 15-26 s and sub-steps of 0.5 s the scheme is far inside its stability
region; the check valve is applied after each sub-step.
"""

from __future__ import annotations

from oilline.hydraulics.line import Line, flow_derivative_m3_s2

__all__ = ["step_flow"]


def step_flow(
    line: Line,
    flow_m3_s: float,
    speeds_start,
    speeds_end,
    viscosity_m2_s: float,
    dt_s: float,
    substeps: int,
) -> float:
    """Advance the column flow over ``dt_s`` with the speeds moving linearly from start to end. [m^3/s]

    Parameters
    ----------
    flow_m3_s : float
        Flow at the start of the interval. [m^3/s]
    speeds_start, speeds_end : sequence of float
        Actual station speeds at the start and end of the interval (drive ramps). [-]
    viscosity_m2_s : float
        Oil viscosity over the interval. [m^2/s]
    """
    h = dt_s / substeps
    n0 = [float(v) for v in speeds_start]
    dn = [float(b) - a for a, b in zip(n0, speeds_end, strict=True)]

    def speeds_at(frac: float) -> list[float]:
        return [a + frac * d for a, d in zip(n0, dn, strict=True)]

    q = flow_m3_s
    for i in range(substeps):
        f0 = i / substeps
        fh = (i + 0.5) / substeps
        f1 = (i + 1) / substeps
        s0, sh, s1 = speeds_at(f0), speeds_at(fh), speeds_at(f1)
        k1 = flow_derivative_m3_s2(line, q, s0, viscosity_m2_s)
        k2 = flow_derivative_m3_s2(line, max(q + 0.5 * h * k1, 0.0), sh, viscosity_m2_s)
        k3 = flow_derivative_m3_s2(line, max(q + 0.5 * h * k2, 0.0), sh, viscosity_m2_s)
        k4 = flow_derivative_m3_s2(line, max(q + h * k3, 0.0), s1, viscosity_m2_s)
        q = max(q + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), 0.0)
    return q
