"""The MPC on the wave design model: for a plant whose flow meter sees the stations through pressure waves.

``WaveMpc`` is the ``OperatingController`` the registry builds instead of
``AdaptiveMpc`` when ``[adaptive.wave] enabled = true``; both stand on
:class:`controller.mpc.base.MpcBase`. It keeps the structure of the lumped
design (Kalman filter with a disturbance state, steady-state target,
constrained QP, fallback ladder, safety clamp) and replaces the model:

- **estimation**: a Kalman filter on the state of
  :class:`controller.mpc.wave_model.WaveModel` (node pressures and flows of
  the design grid, and g_d, a uniform extra friction gradient as the
  offset-free disturbance), updated with the metered flow. The filter knows
  that what the stations did in the last 84 s (NPS-2) and 168 s (NPS-1) has
  not reached the meter yet, and that a friction change (the viscosity
  jump) shows at the meter at once and keeps growing for a wave time. With
  ``pressure_measurements`` it also reads the station and route pressure
  transmitters (each with a bias state): through the pump curves the
  discharges carry the station flows with far less noise than the meter.
  A two-sided CUSUM on the normalised update of g_d re-opens its covariance
  along the state a step of the detected age would have produced, when a
  real step arrives (the lumped design's idea, made consistent with the
  wave states).
- **prediction**: free response and step responses of the same model over
  H_p cycles (beyond the longest wave delay), for the meter flow and for
  every node pressure, so the pressure limits in the QP are the wave
  model's pressures at each predicted instant (NPS-2's suction, the
  discharges, the line minimum), not the rigid-column map.
- **target**: the lumped steady-state target (``controller.mpc.target``),
  whose static gains are the wave model's (the steady state of the wave
  model is the linearised steady balance).

Start-up and other modes: while a station is off, or the flow is more than
``steady_init_band`` from the setpoint, the linear model at the operating
point does not apply; the filter is then restarted every cycle at the
steady state that matches the measured speeds and flow, and runs from
there once the line is near its operating point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from controller.base import ProcessValues
from controller.mpc.base import MpcBase, built
from controller.mpc.design_model import BAR, PressureRow, linearise_exact
from controller.mpc.diagnostics import MpcDiagnostics, TargetReport
from controller.mpc.kalman import WaveKalman
from controller.mpc.qp import (
    Prediction,
    QpSolver,
    RiseLinearisation,
    assemble,
    move_bounds,
    move_cost,
    output_cost,
    soft_rows,
    speed_bound_rows,
    split_cost,
)
from controller.mpc.settings import AdaptiveMpcSettings
from controller.mpc.target import SteadyTarget
from controller.mpc.wave_model import WaveModel
from oilline.config import PlantConfig
from oilline.hydraulics.line import Line
from oilline.hydraulics.steady import SplitRule

__all__ = ["WaveMpc", "WaveSolution"]

Array = NDArray[np.float64]


@dataclass
class _Rows:
    """One QP pressure row on the wave model: node weights, reference value, limits."""

    row: PressureRow
    weights: Array
    """Pressure deviation = weights . node pressures (a difference for a station dP). [-]"""
    ref_bar: float
    """Absolute value at the operating point. [bar]"""


@dataclass(frozen=True)
class WaveSolution:
    ok: bool
    speeds: tuple[float, ...]
    plan: Array
    status: str
    slack: dict[str, float]
    solve_ms: float
    n_rows: int
    predicted_flow_m3_s: Array

    @property
    def slack_max(self) -> float:
        return max(self.slack.values(), default=0.0)


class WaveMpc(MpcBase):
    """Adaptive MPC with the wave design model, implementing ``OperatingController``.

    Parameters
    ----------
    plant_config : PlantConfig
        Design knowledge: geometry, wave speed, pump curves, limits, meter position, nominal viscosity.
    settings : AdaptiveMpcSettings
        ``wave`` holds this design's own tuning; ``kalman`` (meter noise, gates, CUSUM),
        ``mpc`` (margins, target, solver) and ``ladder`` are shared with the lumped design.
    cycle_s : float
        Control cycle. [s]
    """

    def __init__(self, plant_config: PlantConfig, settings: AdaptiveMpcSettings, cycle_s: float,
                 split_rule: SplitRule = "centre"):
        super().__init__(plant_config, settings, cycle_s, split_rule)
        self.ws = settings.wave
        self.model: WaveModel | None = None
        self.kf: WaveKalman | None = None
        self.last_solution: WaveSolution | None = None
        self._live = False
        self._run_hi = self._run_lo = 0
        self._rows_cache: dict[str, _Rows] = {}
        self._setpoint_frame: float | None = None
        self._relin = ""
        self._y_filtered: float | None = None
        self._y_count = 0
        self._qp = QpSolver(settings.mpc.solver, settings.ladder.solution_tolerance)
        self._gated: NDArray[np.int_] = np.zeros(0, dtype=int)
        self._ref_p: Array = np.zeros(0)
        self._ref_q: Array = np.zeros(0)
        self._ref_g = 0.0

    # ------------------------------------------------------------------ the filter and model in use
    @property
    def _wave(self) -> WaveModel:
        return built(self.model, "wave design model")

    @property
    def _filter(self) -> WaveKalman:
        return built(self.kf, "wave Kalman filter")

    # ------------------------------------------------------------------ the base's hooks
    def _plan(self, obs: dict, setpoint: float, applied) -> tuple[WaveSolution, SteadyTarget]:
        speeds = np.asarray(obs["speeds"], dtype=float)
        lin = RiseLinearisation.at(self.line, speeds, self._flow_estimate())
        target = self._target(setpoint, lin)
        return self._solve(speeds, np.asarray(applied, dtype=float), target), target

    def _reinitialise(self) -> bool:
        """A lasting fault: the filter starts again from a steady state at the next cycle."""
        self._live = False
        self._nu_hat = self._nu_lin
        self.monitor.reset()
        return True

    # ------------------------------------------------------------------ model
    def _build_model(self, setpoint: float, nu: float) -> None:
        """A new wave model at the operating point of a setpoint, the state carried over in absolute terms."""
        q0, n0 = self._operating_point(setpoint, nu)
        old, old_ref = self.model, (self._ref_p, self._ref_q, self._ref_g) if self.model is not None else None
        m = WaveModel(self.line, q0, n0, nu, self.cycle_s, self.ws.substeps)
        longest = max(m.input_delays_s) / self.cycle_s
        if self.ws.prediction_horizon <= longest:
            raise ValueError(f"wave.prediction_horizon = {self.ws.prediction_horizon} cycles does not reach beyond "
                             f"the longest wave delay to the meter ({longest:.1f} cycles)")
        self.model = m
        self.lumped = linearise_exact(self.line, q0, n0, nu, self.cycle_s, "ramp", steady=True)
        self._ref_p, self._ref_q, self._ref_g = self._reference(m)
        self._g_nominal = self.line.friction_gradient_pa_m(q0, self._nu_nominal)
        self._n0 = np.asarray(n0, dtype=float)
        self._setpoint_frame = setpoint
        self._nu_lin = nu
        self._rows_cache.clear()
        self._prepare_prediction()
        self._channels = self._pressure_channels(m)
        if old is not None and self.kf is not None and old_ref is not None and self._live:
            # Same absolute pressures and flows at every node (both grids are the same for one config),
            # and the same total friction gradient at the present mean flow; biases and covariance kept.
            n = m.n_nodes
            x = self._filter.x
            p_abs = old_ref[0] + x[:n]
            q_abs = old_ref[1] + x[n:2 * n]
            q_bar = float(np.mean(q_abs))
            g_total = old_ref[2] + old.friction_slope * (q_bar - old.flow_m3_s) + float(x[-1])
            g_new = g_total - self._ref_g - m.friction_slope * (q_bar - m.flow_m3_s)
            z0 = np.concatenate([p_abs - self._ref_p, q_abs - self._ref_q, [g_new], self._filter.z[m.n_states:]])
            self.kf = self._new_filter(m, z0, self._filter.P * np.outer(self._filter._d, self._filter._d))
        else:
            self.kf = None
            self._live = False

    def _pressure_channels(self, m: WaveModel) -> list[tuple[str, Array]]:
        """Pressure transmitters the filter reads: (tag, output row of the wave state in Pa)."""
        if not self.ws.pressure_measurements:
            return []
        st = self.config.pipeline.stations
        out = []
        for k, s_ in enumerate(st):
            if k > 0:
                out.append((f"{s_.name.lower()}_suction_pressure_bar", m.suction_row(k)))
            out.append((f"{s_.name.lower()}_discharge_pressure_bar", m.discharge_row(k)))
        for km in self.config.pipeline.route_points_km:
            out.append((f"route_{km:g}km_pressure_bar".replace(".", "p"), m.pressure_row(km)))
        return out

    def _new_filter(self, m: WaveModel, z0: Array, P0: Array) -> WaveKalman:
        ws, ks = self.ws, self.settings.kalman
        ns, nb = m.n_states, len(self._channels)
        C = np.zeros((1 + nb, ns + nb))
        C[0, :ns] = m.meter_row
        for j, (_, row) in enumerate(self._channels):
            C[1 + j, :ns] = row / BAR
            C[1 + j, ns + j] = 1.0
        R = np.concatenate([[ks.measurement_noise], np.full(nb, ws.pressure_noise_bar**2)])
        Q = np.zeros(ns + nb)
        Q[m.n_nodes:2 * m.n_nodes] = ws.process_noise_flow
        Q[ns - 1] = ws.process_noise_friction
        Q[ns:] = ws.pressure_bias_noise_bar**2
        return WaveKalman(m, C, R, Q, z0, P0)

    def _measurement(self, pv: ProcessValues, y_flow: float | None) -> tuple[Array, NDArray[np.bool_]]:
        """Deviations of the meter [m^3/s] and the pressure channels [bar] from the operating point, and a mask."""
        m = self._wave
        values = self._measured_pressures(pv)
        y = np.zeros(1 + len(self._channels))
        use = np.zeros(y.size, dtype=bool)
        if y_flow is not None:
            y[0] = y_flow - m.flow_m3_s
            use[0] = True
        n = m.n_nodes
        for j, (tag, row) in enumerate(self._channels):
            v = values.get(tag)
            if v is None or tag in pv.bad or not math.isfinite(v):
                continue
            y[1 + j] = v - float(row[:n] @ self._ref_p) / BAR
            use[1 + j] = True
        return y, use

    def _reference(self, m: WaveModel) -> tuple[Array, Array, float]:
        """Absolute steady pressures [Pa] and flows at the design nodes, and G(Q0) [Pa/m], of the operating point."""
        line, p = self.line, self.line.pipeline
        g = m.grid
        G0 = line.friction_gradient_pa_m(m.flow_m3_s, m.viscosity_m2_s)
        x = g.x_m
        z = np.asarray(p.elevation_m(x), dtype=float)
        zL = float(p.elevation_m(np.array([p.length_m]))[0])
        pressure = p.tank_pressure_bar * BAR + G0 * (p.length_m - x) + line.rho_g * (zL - z)
        rises = line.station_rises_pa(m.speeds, m.flow_m3_s)
        for k in range(len(p.stations) - 1, -1, -1):
            pressure[: g.section_start[k]] -= rises[k]
        return pressure, np.full(g.n_nodes, m.flow_m3_s), float(G0)

    def _prepare_prediction(self) -> None:
        """Step responses of the meter and every node pressure, and the move matrices (time-invariant)."""
        m = self._wave
        hp, hu, n_u = self.ws.prediction_horizon, self.ws.control_horizon, m.n_inputs
        n = m.n_nodes
        rows = np.vstack([m.meter_row[None, :], np.eye(n, m.n_states)])
        S = m.step_responses(rows, hp)  # (hp, 1 + n, n_u)
        nz = n_u * hu
        Phi = np.zeros((hp, 1 + n, nz))
        for j in range(hu):
            # A move at cycle k+j ramps the speed from k+j to k+j+1: its effect at k+i is S[i - j - 1].
            Phi[j:, :, j * n_u:(j + 1) * n_u] = S[: hp - j]
        self._Phi_y = Phi[:, 0, :]
        self._Phi_p = Phi[:, 1:, :]
        self._Fs = sparse.csr_matrix(np.where(np.abs(m.F) > 1e-15, m.F, 0.0))
        self._G_sum = m.G_old + m.G_new
        self._free_cache: dict = {}
        M = np.zeros((hp + 1, n_u, nz))
        for i in range(1, hp + 1):
            for j in range(min(i, hu)):
                M[i, :, j * n_u:(j + 1) * n_u] = np.eye(n_u)
        self._M = M
        stride = self.ws.constraint_stride
        self._instants = np.array([i for i in range(hp) if i < 5 or (i + 1) % stride == 0])

    def _wave_rows(self, rows: list[PressureRow]) -> list[_Rows]:
        m = self._wave
        g = m.grid
        n = m.n_nodes
        rises = np.array(self.line.station_rises_pa(m.speeds, m.flow_m3_s)) / BAR
        out = []
        # Station k's rows: discharge = its section's first node, suction = the section upstream's last node,
        # dP = their difference (NPS-1's suction is the supply tank: no deviation).
        side: dict[str, tuple[tuple[int, float], ...]] = {}
        for k, st in enumerate(self.config.pipeline.stations):
            nm = st.name.lower()
            side[f"{nm}_discharge"] = ((g.section_start[k], 1.0),)
            if k > 0:
                side[f"{nm}_suction"] = ((g.section_end[k - 1], 1.0),)
                side[f"{nm}_dp"] = ((g.section_start[k], 1.0), (g.section_end[k - 1], -1.0))
            else:
                side[f"{nm}_dp"] = ((g.section_start[0], 1.0),)
        for r in rows:
            hit = self._rows_cache.get(r.name)
            if hit is None:
                w = np.zeros(n)
                if r.name in side:
                    for node, v in side[r.name]:
                        w[node] = v
                elif r.x_km is None:
                    raise ValueError(f"pressure row {r.name} has no position on the line")
                else:
                    w = m.pressure_row(float(r.x_km))[:n]
                hit = _Rows(r, w, float(r.value_bar(*rises)))
                self._rows_cache[r.name] = hit
            out.append(hit)
        return out

    # ------------------------------------------------------------------ observe
    def _flow_estimate(self) -> float:
        if self.kf is None:
            return self._wave.flow_m3_s
        return float(self._wave.flow_m3_s + self._wave.meter_row @ self._filter.x)

    def _steady_start(self, speeds: tuple[float, ...], y: float | None, pv: ProcessValues | None = None) -> None:
        """Filter from a steady state at the measured speeds, g_d fitted to the (low-passed) meter.

        The prior is the steady line with an uncertain friction disturbance: the
        covariance of the wave states is that of g_d mapped through the steady
        state, so the first samples correct flows, pressures and g_d together.
        """
        m = self._wave
        dn = np.asarray(speeds) - self._n0
        q_lin = m.flow_m3_s + float(m.static_gain @ dn)
        # The prior of g_d: what the low-passed meter says once it has seen enough samples, else nothing
        # (one noisy sample, 5 l/s, is a poor prior; the filter learns the rest from its innovations).
        y = self._y_filtered if self._y_count >= self.ws.restart_min_samples else None
        g_d = 0.0 if y is None else (y - q_lin) / m.disturbance_gain
        x0 = m.steady_state(dn, g_d)
        v = m.steady_state(np.zeros(m.n_inputs), 1.0)
        nb = len(self._channels)
        P0 = np.zeros((m.n_states + nb, m.n_states + nb))
        P0[: m.n_states, : m.n_states] = self.ws.initial_friction_variance * np.outer(v, v)
        P0[m.n_states:, m.n_states:] = np.eye(nb) * self.ws.pressure_bias_initial_bar**2
        b0 = np.zeros(nb)
        if pv is not None and nb:
            # Each transmitter's bias starts at what the steady model misses now (linearisation error,
            # a line not yet steady); the random walk lets it follow as the line settles.
            yv, use = self._measurement(pv, None)
            b0[use[1:]] = (yv[1:] - np.array([row[: m.n_nodes] @ x0[: m.n_nodes] for _, row in self._channels]) / BAR)[use[1:]]
        self.kf = self._new_filter(m, np.concatenate([x0, b0]), P0)
        self._gated = np.zeros(nb, dtype=int)
        self.monitor.reset()
        self._cusum_hi = self._cusum_lo = 0.0
        self._run_hi = self._run_lo = 0

    def _observe(self, pv: ProcessValues, setpoint: float, applied, operating: bool = True) -> dict:
        # (The wave design observes the same whether it commands or tracks.)
        ks = self.settings.kalman
        speeds = self._measured_speeds(pv, applied)
        flow_ok = pv.flow_ok and math.isfinite(pv.flow_m3_s)
        y = float(pv.flow_m3_s) if flow_ok else None
        self._relin = ""
        if y is not None:
            # A low-pass of the meter for the steady restarts: one noisy sample is a poor prior for g_d.
            a = min(self.cycle_s / self.ws.restart_flow_filter_s, 1.0)
            self._y_filtered = y if self._y_filtered is None else self._y_filtered + a * (y - self._y_filtered)
            self._y_count += 1
        if self.model is None or self._setpoint_frame is None or abs(setpoint - self._setpoint_frame) > 1e-9:
            self._relin = "init" if self.model is None else "setpoint"
            self._build_model(setpoint, self._nu_hat)
        band = self.ws.steady_init_band * max(setpoint, 1e-3)
        all_on = all(pv.running) and all(s > 0.0 for s in speeds)
        near = (y is not None and abs(y - setpoint) <= band
                and float(np.max(np.abs(np.asarray(speeds) - self._n0))) <= self.ws.steady_init_speed_band)
        cycles = 1
        if self._t_last is not None:
            cycles = max(int(round((pv.t_s - self._t_last) / self.cycle_s)), 0)
        nis, updated, outlier = math.nan, False, False
        if not all_on or (not self._live and not near) or cycles > self.ws.prediction_horizon:
            # Outside the model's range: restart steady at the meter every cycle.
            self._steady_start(speeds, y)
            self._live = all_on and near
        elif not self._live:
            self._steady_start(speeds, y, pv)
            self._live = True
        else:
            s0 = np.asarray(self._speeds_last, dtype=float) - self._n0
            s1 = np.asarray(speeds, dtype=float) - self._n0
            for j in range(cycles):
                self._filter.predict(s0 + (s1 - s0) * j / cycles, s0 + (s1 - s0) * (j + 1) / cycles)
            if cycles > 0:
                yv, use = self._measurement(pv, y)
                e, S = self._filter.innovation(yv, use)
                z2 = e * e / np.diag(S)  # per-channel normalised innovation squared
                if use[0]:
                    nis = float(z2[0])
                    self.monitor.push(nis)
                # One sample far outside its distribution is not learned from, channel by channel.
                gate = np.ones(use.size, dtype=bool)
                gate[use] = z2 <= ks.outlier_gate
                outlier = bool(use[0] and not gate[0])
                # A transmitter gated out cycle after cycle has a wrong bias, not spikes: restart its bias.
                self._gated = np.where(use[1:] & ~gate[1:], self._gated + 1, 0)
                for jj in np.flatnonzero(self._gated >= self.ws.pressure_regate_cycles):
                    self._filter.reset_bias(int(jj), yv[1 + jj], self.ws.pressure_bias_initial_bar**2)
                    self._gated[jj] = 0
                use &= gate
                if np.any(use):
                    zg = self._filter.update(yv, use)
                    updated = bool(use[0])
                    self._jump_test(zg)
            if y is not None and abs(y - setpoint) > 3.0 * band:
                self._live = False  # far off the operating point (a trip, a big upset): the model no longer holds
        self._update_viscosity(updated)
        self._update_bias(pv)
        self._t_last, self._speeds_last = pv.t_s, speeds
        return {"speeds": speeds, "kf_updated": updated, "nis": nis, "outlier": outlier}

    def _jump_test(self, z: float) -> None:
        """Two-sided CUSUM on the normalised g_d update; an alarm re-opens the covariance along the step.

        The statistic's run length (cycles since it last left zero) estimates
        when the change began; the covariance is raised along the state a
        g_d step of that age would have produced by now, so the next updates
        move g_d and the wave states together, consistently.
        """
        ks = self.settings.kalman
        if self.ws.jump_friction_variance == 0.0:
            return
        self._cusum_hi = max(0.0, self._cusum_hi + z - ks.jump_cusum_drift)
        self._cusum_lo = max(0.0, self._cusum_lo - z - ks.jump_cusum_drift)
        self._run_hi = self._run_hi + 1 if self._cusum_hi > 0.0 else 0
        self._run_lo = self._run_lo + 1 if self._cusum_lo > 0.0 else 0
        if max(self._cusum_hi, self._cusum_lo) > ks.jump_cusum_threshold:
            age = self._run_hi if self._cusum_hi > self._cusum_lo else self._run_lo
            self._cusum_hi = self._cusum_lo = 0.0
            self._run_hi = self._run_lo = 0
            self._filter.reopen_g(self.ws.jump_friction_variance, min(age, self.ws.prediction_horizon))
            self._jumps += 1

    def _update_viscosity(self, updated: bool) -> None:
        """Viscosity whose friction at Q0 equals G(Q0) + g_d (low-pass); re-linearise when it moved."""
        if not (self._live and updated):
            return
        m = self._wave
        target = self._ref_g + float(self._filter.x[-1])
        nu = _viscosity_for_gradient(self.line, m.flow_m3_s, target, m.viscosity_m2_s)
        if nu is None:
            return
        ms = self.settings.mpc
        g = min(self.cycle_s / ms.viscosity_filter_s, 1.0)
        self._nu_hat += g * (nu - self._nu_hat)
        frame = self._setpoint_frame
        if (frame is not None and abs(self._nu_hat / self._nu_lin - 1.0) > ms.relinearise_viscosity_change
                and not self.monitor.fault):
            self._build_model(frame, self._nu_hat)
            self._relin = "viscosity"

    def _node_pressures_now(self) -> Array:
        return self._ref_p + (self._filter.x[: self._wave.n_nodes] if self.kf is not None else 0.0)

    def _update_bias(self, pv: ProcessValues) -> None:
        gain = self.settings.mpc.pressure_bias_gain
        if gain == 0.0 or not self._live:
            return
        lim = self.settings.mpc.pressure_bias_max_bar
        measured = self._measured_pressures(pv)
        p_now = self._node_pressures_now()
        rows = [r for r in self.pmap.measured_rows if r.tag in measured]
        for wr in self._wave_rows(rows):
            r = wr.row
            if r.tag is None:
                continue
            v = measured[r.tag]
            if r.tag in pv.bad or not math.isfinite(v):
                continue
            model_bar = float(wr.weights @ p_now) / BAR
            err = v - model_bar
            b = self._bias.get(r.name, 0.0)
            self._bias[r.name] = min(max(b + gain * (err - b), -lim), lim)

    # ------------------------------------------------------------------ target
    def _disturbance_flow(self) -> float:
        """Steady metered-flow change the estimated friction disturbance causes at fixed speeds. [m^3/s]"""
        return float(self._wave.disturbance_gain * self._filter.x[-1])

    def _target(self, setpoint: float, lin: RiseLinearisation) -> SteadyTarget:
        lm = self.lumped
        d = self._disturbance_flow() * (1.0 - lm.a)  # the lumped target's d: q_off = d / (1 - a)
        return self._steady_target(lm, d, setpoint, lin)

    # ------------------------------------------------------------------ QP
    def _free_operator(self, key) -> tuple[Array, Array]:
        """Free response of one output over the horizon: (O, W) with y(k+1+j) = O[j] x(k+1) + W[j] a.

        ``key`` is ``"meter"`` or a node index (its pressure); ``a`` is the speed deviation held from
        k+1 on. Computed once per model and output (the model is time-invariant).
        """
        hit = self._free_cache.get(key)
        if hit is not None:
            return hit
        m = self._wave
        hp = self.ws.prediction_horizon
        r = m.meter_row.copy() if key == "meter" else np.eye(1, m.n_states, int(key))[0]
        rows = np.empty((hp, m.n_states))
        W = np.zeros((hp, m.n_inputs))
        for j in range(hp):
            rows[j] = r
            if j + 1 < hp:
                W[j + 1] = W[j] + r @ self._G_sum
            r = r @ m.F
        self._free_cache[key] = (rows, W)
        return rows, W

    def _solve(self, speeds_now: Array, applied: Array, target: SteadyTarget) -> WaveSolution:
        ws, ms = self.ws, self.settings.mpc
        m = self._wave
        hp, hu, n_u = ws.prediction_horizon, ws.control_horizon, m.n_inputs
        # State at k+1 with this cycle's ramp to ``applied``; from there the speeds are held.
        held = applied - self._n0
        x1 = self._Fs @ self._filter.x + m.G_old @ (speeds_now - self._n0) + m.G_new @ held
        Om, Wm = self._free_operator("meter")
        y_free = Om @ x1 + Wm @ held
        S_free = np.empty((hp + 1, n_u))
        S_free[0] = speeds_now
        S_free[1:] = applied
        pred = Prediction(y_free, self._Phi_y, S_free, self._M, hp, hu)
        lin = RiseLinearisation.at(self.line, speeds_now, self._flow_estimate())
        spread = lin.gain_bar * self.limits.rate_per_cycle * hu + 3.0
        rows = self.pmap.select(lin.rise_bar, spread)
        wrows = self._wave_rows(rows)
        discharge = [w for w in wrows if w.row.name.endswith("_discharge")]
        groups = sorted({w.row.group for w in wrows}) + [f"rate_{w.row.name}" for w in discharge]
        n_moves = n_u * hu
        nz = n_moves + len(groups)
        cols = {g: n_moves + j for j, g in enumerate(groups)}
        target_dq = target.flow_m3_s - m.flow_m3_s
        costs = [
            output_cost(pred, ws.output_weight, target_dq, nz),
            move_cost(n_moves, ws.move_weight, nz),
            split_cost(pred, ws.split_weight, target.speeds, lin.gain_bar, nz),
        ]
        cons = [speed_bound_rows(pred, self._speed_min, self._speed_max, self.limits.rate_per_cycle, nz)]
        idx = self._instants
        # Free node pressures only where a selected row looks (each row weighs at most two nodes).
        nodes = sorted({int(i) for w in wrows for i in np.flatnonzero(w.weights)})
        P_free = np.zeros((hp, m.n_nodes))
        for i in nodes:
            Oi, Wi = self._free_operator(i)
            P_free[:, i] = Oi @ x1 + Wi @ held
        Phi_p = self._Phi_p[:, nodes, :]
        if wrows:
            W = np.vstack([w.weights for w in wrows])[:, nodes]  # (r, nodes)
            ref = np.array([w.ref_bar + self._bias.get(w.row.name, 0.0) for w in wrows])
            E = np.einsum("rn,hnz->hrz", W, Phi_p[idx]) / BAR  # (h, r, moves)
            e = ref[None, :] + (P_free[idx][:, nodes] @ W.T) / BAR
            lo = np.array([w.row.lower_bar for w in wrows])
            hi = np.array([w.row.upper_bar for w in wrows])
            h_ = idx.size
            c = np.tile([cols[w.row.group] for w in wrows], h_)
            cons.append(soft_rows(E.reshape(h_ * len(wrows), -1), e.reshape(-1), np.tile(lo, h_), np.tile(hi, h_),
                                  c, nz))
        if discharge:
            Wf = np.vstack([w.weights for w in discharge])
            now = Wf @ self._node_pressures_now() / BAR
            W = Wf[:, nodes]
            E = np.einsum("rn,hnz->hrz", W, Phi_p) / BAR
            e = (P_free[:, nodes] @ W.T + (Wf @ self._ref_p)[None, :]) / BAR
            E = np.concatenate([np.zeros((1, *E.shape[1:])), E])
            e = np.concatenate([now[None, :], e])
            dE = (E[1:] - E[:-1]).reshape(-1, n_moves)
            de = (e[1:] - e[:-1]).reshape(-1)
            # The rate limit binds where the moves act at once (the first instants) and where a wave
            # arrives; the same instants as the pressure limits keep the QP small.
            instants = np.zeros((hp, len(discharge)), dtype=bool)
            instants[idx] = True
            keep = instants.reshape(-1)
            dE, de = dE[keep], de[keep]
            step = np.full(de.size, self._step_bar)
            c = np.tile([cols[f"rate_{w.row.name}"] for w in discharge], idx.size)
            cons.append(soft_rows(dE, de, -step, step, c, nz))
        lb_u, ub_u = move_bounds(n_u, hu, self.limits.rate_per_cycle)
        lb = np.concatenate([lb_u, np.zeros(len(groups))])
        ub = np.concatenate([ub_u, np.full(len(groups), math.inf)])
        data = assemble(costs, cons, lb, ub, n_moves, groups, ms.slack_penalty, ms.slack_quadratic)
        res = self._qp.solve(data)
        if not res.ok or res.x is None:
            return WaveSolution(False, tuple(applied), np.tile(applied, (hu, 1)), res.status, {}, res.solve_ms,
                                data.G.shape[0], np.zeros(0))
        du = res.x[:n_moves].reshape(hu, n_u)
        plan = applied + np.cumsum(du, axis=0)
        slack = {g: float(v) for g, v in zip(groups, res.x[n_moves:], strict=True)}
        flow = m.flow_m3_s + y_free + self._Phi_y @ res.x[:n_moves]
        return WaveSolution(True, tuple(float(v) for v in plan[0]), plan, "solved", slack, res.solve_ms,
                            data.G.shape[0], flow)

    # ------------------------------------------------------------------ report
    def _diagnostics(self, obs: dict, sol: WaveSolution | None, target: SteadyTarget | None,
                     rung: int) -> MpcDiagnostics:
        m = self._wave
        g_d = float(self._filter.x[-1]) if self.kf is not None else 0.0
        nis = obs["nis"]
        return MpcDiagnostics(
            flow_estimate_m3_s=self._flow_estimate(),
            # Relative to the friction at the nominal viscosity: continuous across re-linearisations.
            disturbance_estimate_m3_s=float(m.disturbance_gain * (g_d + self._ref_g - self._g_nominal)),
            friction_disturbance_pa_m=g_d,
            a_hat=float(self.lumped.a),
            design_model="wave",
            wave_delays_s=",".join(f"{d:g}" for d in m.input_delays_s),
            nis=float(nis) if math.isfinite(nis) else 0.0,
            nis_window_mean=float(self.monitor.mean),
            nis_window_bound=float(self.monitor.bound),
            kf_updated=bool(obs["kf_updated"]),
            kf_outlier=bool(obs["outlier"]),
            kf_live=bool(self._live),
            relinearised=self._relin,
            viscosity_estimate_m2_s=float(self._nu_hat),
            operating_point_m3_s=float(m.flow_m3_s),
            qp_status="" if sol is None else sol.status,
            qp_solve_ms=0.0 if sol is None else float(sol.solve_ms),
            qp_iterations=-1.0,
            qp_rows=0.0 if sol is None else float(sol.n_rows),
            fallback_rung=float(rung),
            slack_max=0.0 if sol is None or not sol.ok else float(sol.slack_max),
            setpoint_unreachable=bool(self._unreachable),
            detectable=True,
            estimator_fault=bool(self._fault_cycles > 0),
            disturbance_jumps=float(self._jumps),
            target=None if target is None else TargetReport(
                float(target.flow_m3_s), tuple(float(n) for n in target.speeds), target.status),
            slack={g: float(v) for g, v in sol.slack.items()} if sol is not None and sol.ok else {},
        )

def _viscosity_for_gradient(line: Line, flow_m3_s: float, gradient_pa_m: float, nu_guess: float) -> float | None:
    """Viscosity at which the friction gradient at ``flow_m3_s`` equals ``gradient_pa_m``. [m^2/s]

    Secant iteration on log(nu) from the last estimate (a few friction evaluations per cycle); None
    when it does not converge within nu_guess / 8 .. nu_guess * 8 (no turbulent solution near).
    """
    lo, hi = math.log(nu_guess / 8.0), math.log(nu_guess * 8.0)

    def f(ln: float) -> float:
        return line.friction_gradient_pa_m(flow_m3_s, math.exp(ln)) - gradient_pa_m

    x0, x1 = math.log(nu_guess), math.log(nu_guess * 1.01)
    f0, f1 = f(x0), f(x1)
    for _ in range(30):
        if abs(f1) <= 1e-9 * max(abs(gradient_pa_m), 1e-12):
            break
        if f1 == f0:
            return None
        x0, x1, f0 = x1, x1 - f1 * (x1 - x0) / (f1 - f0), f1
        if not lo <= x1 <= hi:
            return None
        f1 = f(x1)
    else:
        return None
    return math.exp(x1)
