"""The adaptive-predictive controller: Kalman filter, RLS and the constrained MPC of every station.

``AdaptiveMpc.step`` reads like the study's loop (Fig. 1):

1. observe: Kalman predict with the speeds the drives actually ran, update
   with the flow meter (gated, and monitored by the NIS test), RLS on a,
   viscosity estimate, pressure-bias update, re-linearisation when the
   operating point moved;
2. steady-state target (the setpoint, or the feasible flow nearest to it);
3. the MPC's QP;
4. the fallback ladder decides what goes out, and the safety clamp has the
   last word.

``track`` runs step 1 only, every cycle another mode is in command, so the
estimates are warm and the take-over is bumpless. The controller knows the
plant through its configuration only (geometry, pump curves, limits,
nominal viscosity) and the validated measurements in ``ProcessValues``.

Frames. The filter's state is x = [Q - Q_lin, d] in the frame of the
present design model. At an operating point (Q_lin the setpoint, n_lin its
steady split) the frame is fixed until a re-linearisation; while tracking a
start-up far from the setpoint the model is re-linearised every cycle at the
present flow and speeds (an extended Kalman filter on the nonlinear model
(12)). A change of frame keeps the one-cycle prediction at the present point
unchanged (the disturbance absorbs the difference), so it is bumpless, and
the reported disturbance is carried on continuously across frame changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.base import ProcessValues
from controller.mpc.base import MpcBase, built
from controller.mpc.design_model import (
    DesignModel,
    linearise_exact,
    linearise_study,
    viscosity_from_balance,
)
from controller.mpc.diagnostics import MpcDiagnostics, TargetReport
from controller.mpc.kalman import (
    KalmanFilter,
    NoiseEstimator,
    offset_free_detectable,
)
from controller.mpc.mpc import MpcSolution, StationMpc
from controller.mpc.qp import RiseLinearisation
from controller.mpc.rls import RecursiveLeastSquares
from controller.mpc.settings import AdaptiveMpcSettings
from controller.mpc.target import SteadyTarget
from controller.mpc.viscosity_seed import ViscositySeed
from oilline.config import PlantConfig
from oilline.hydraulics.steady import SplitRule

__all__ = ["AdaptiveMpc"]

FLOW_TAG = "flow_m3_s"


@dataclass
class _Observation:
    """What the observe phase of one cycle found (for the QP and the diagnostics)."""

    speeds: tuple[float, ...]
    kf_updated: bool
    nis: float
    outlier: bool
    rls_reason: str
    relinearised: str


class AdaptiveMpc(MpcBase):
    """Adaptive MPC for a line of any number of stations, implementing ``OperatingController``.

    Parameters
    ----------
    plant_config : PlantConfig
        Design knowledge: geometry, pump curves, limits, nominal viscosity.
    settings : AdaptiveMpcSettings
        Tuning (defaults: the study's).
    cycle_s : float
        Control cycle. [s]
    """

    def __init__(self, plant_config: PlantConfig, settings: AdaptiveMpcSettings, cycle_s: float,
                 split_rule: SplitRule = "centre"):
        if settings.wave.enabled:
            # The settings ask for the wave design (controller.mpc.wave_mpc.WaveMpc), which the registry
            # builds; this lumped design would silently ignore them.
            raise ValueError("adaptive.wave.enabled selects the wave design: build it with "
                             "controller.registry.make_operating_controller (or WaveMpc)")
        super().__init__(plant_config, settings, cycle_s, split_rule)
        self.mpc = StationMpc(self.pmap, settings.mpc, self._speed_min, self._speed_max,
                                 self.limits.rate_per_cycle, self._step_bar, settings.ladder.solution_tolerance)
        ks = settings.kalman
        self.noise = NoiseEstimator([ks.measurement_noise], ks.noise_window_cycles, ks.noise_warmup_cycles,
                                    ks.noise_dead_band, ks.noise_sigma_ratio_min, ks.noise_sigma_ratio_max)
        self._since_jump = 10**9
        self._init_flow: float | None = None
        self._updates = 0
        self.kf: KalmanFilter | None = None
        self.model: DesignModel | None = None
        self.rls: RecursiveLeastSquares | None = None
        self.last_solution: MpcSolution | None = None
        self._posterior_last: np.ndarray | None = None
        self._posterior_var_last = 0.0
        self._settled = 0
        self._frame_setpoint: float | None = None
        self._nu_lin = self._nu_nominal
        self._t_phys = math.nan
        self._d_report_offset = 0.0
        self._cycles_since_relin = 0
        self._detectable = True
        self._restored: dict | None = None
        self._seed: ViscositySeed | None = None
        self._nu_known = False
        """Whether the viscosity estimate is the oil's (seeded from the balance, restored, or given up on)."""

    # ------------------------------------------------------------------ the filter and model in use
    @property
    def _design(self) -> DesignModel:
        return built(self.model, "design model")

    @property
    def _filter(self) -> KalmanFilter:
        return built(self.kf, "Kalman filter")

    # ------------------------------------------------------------------ the base's hooks
    def _plan(self, obs: _Observation, setpoint: float, applied) -> tuple[MpcSolution, SteadyTarget]:
        lin = RiseLinearisation.at(self.line, obs.speeds, self._flow_estimate())
        target = self._target(setpoint, lin)
        m = self._design
        sol = self.mpc.solve(m, float(self._filter.x[0]), float(self._filter.x[1]), self._flow_estimate(), obs.speeds,
                             applied, target.flow_m3_s - m.flow_m3_s, target.speeds, lin, self._bias)
        return sol, target

    def _reinitialise(self) -> bool:
        """A lasting break: start the filter again from the meter (the prediction is the best prior left).

        (The NIS window judges against the learned meter noise, the datasheet's until it is learned, two
        minutes at the operating point: a noisier meter may then cost one fallback, after which the test
        knows it.)"""
        if self.model is None:
            return False
        q = self._flow_estimate()
        self._new_filter(self.model, q - self._design.flow_m3_s)
        self._nu_hat = self._nu_lin
        if self.rls is not None:
            self.rls.roll_back()
        return True

    @property
    def settling(self) -> bool:
        """The filter started from the meter has not averaged ``settle_updates`` samples yet: one noisy sample
        must not move the pumps (a take-over at 0.012 m3/s of meter noise moved the flow by 14 l/s)."""
        return self.kf is None or self._updates < self.settings.kalman.settle_updates

    def restart(self, flow_m3_s: float | None = None) -> None:
        """Start the filter and the design model afresh at the next cycle (the line-up changed under it), from
        ``flow_m3_s`` (default: its own filtered estimate) rather than one sample of the meter; what was learned of
        the oil (the viscosity estimate) and of the meter (its noise) is kept."""
        if flow_m3_s is None and self.kf is not None and self.model is not None:
            flow_m3_s = self._flow_estimate()  # its own filtered flow: the frame was wrong, the flow was not
        self.kf = None
        self.model = None
        self._seed = None  # a window begun on the old line-up does not hold for the new one
        self.monitor.reset()
        self._fault_cycles = 0
        self._init_flow = flow_m3_s if flow_m3_s is not None and math.isfinite(flow_m3_s) else None

    # ------------------------------------------------------------------ warm restart
    STATE_VERSION = 1

    def export_state(self) -> dict:
        """What a warm restart needs to go on adapted: the identified viscosity and the disturbance estimate.

        The design model and the filter's frame are rebuilt from these at the
        plant's present point (the frame is the operating point of a setpoint),
        so the state is small, JSON, and independent of the code's internals.
        """
        if self.kf is None or self.model is None:
            return {}
        return {
            "version": self.STATE_VERSION,
            "viscosity_estimate_m2_s": float(self._nu_hat),
            "frame_setpoint_m3_s": self._frame_setpoint,
            "disturbance_m3_s": float(self._filter.x[1]),
            "disturbance_variance": float(self._filter.P[1, 1]),
            "a_hat": float(self.rls.theta[0]) if self.rls is not None else None,
        }

    def restore_state(self, state: dict) -> None:
        """Take a saved state; ``ValueError`` if it is not one this controller wrote (then it starts cold)."""
        if not state:
            return
        if state.get("version") != self.STATE_VERSION:
            raise ValueError(f"saved MPC state version {state.get('version')!r}, expected {self.STATE_VERSION}")
        nu = float(state["viscosity_estimate_m2_s"])
        lo, hi = self._plausible_viscosity()
        if not (math.isfinite(nu) and lo <= nu <= hi):
            raise ValueError(f"saved viscosity estimate {nu} m2/s outside [{lo}, {hi}]")
        d, var = float(state["disturbance_m3_s"]), float(state["disturbance_variance"])
        if not (math.isfinite(d) and abs(d) < 1.0 and math.isfinite(var) and var > 0.0):
            raise ValueError("saved disturbance estimate is not plausible")
        self._nu_hat = self._nu_lin = nu
        self._nu_known = True
        self._restored = dict(state)

    def _apply_restored(self, setpoint: float) -> None:
        """Once the operating frame of the saved setpoint is in place, put the saved disturbance back."""
        st, self._restored = self._restored, None
        if st is None:
            return
        frame = st.get("frame_setpoint_m3_s")
        if frame is None or abs(float(frame) - setpoint) > 1e-9 or self.kf is None:
            return  # another frame: the saved disturbance does not mean the same there
        self._filter.x = np.array([float(self._filter.x[0]), float(st["disturbance_m3_s"])])
        P = self._filter.P.copy()
        P[1, 1] = float(st["disturbance_variance"])
        P[0, 1] = P[1, 0] = 0.0
        self._filter.P = P
        a_hat = st.get("a_hat")
        if a_hat is not None and self.rls is not None and math.isfinite(float(a_hat)):
            self.rls.reset([float(a_hat)])

    def _flow_estimate(self) -> float:
        return float(self._design.flow_m3_s + self._filter.x[0])

    def _linearise(self, flow: float, speeds, nu: float, steady: bool) -> DesignModel:
        ms = self.settings.mpc
        if ms.design_model == "study" and steady:
            return linearise_study(self.line, flow, speeds, nu, self.cycle_s, ms.input_hold)
        return linearise_exact(self.line, flow, speeds, nu, self.cycle_s, ms.input_hold, steady=steady)

    def _new_filter(self, model: DesignModel, dq: float) -> None:
        ks = self.settings.kalman
        A = np.array([[model.a, 1.0], [0.0, 1.0]])
        self._updates = 0
        self.kf = KalmanFilter(A, self._kf_input_matrix(model), [[1.0, 0.0]],
                               np.diag([ks.process_noise_flow, ks.process_noise_disturbance]),
                               np.diag(self.noise.R), [dq, 0.0],
                               # The first state comes from one sample of the meter: no surer than its noise.
                               np.diag([max(ks.initial_flow_variance, float(self.noise.R[0])),
                                        ks.initial_disturbance_variance]))
        self.monitor.reset()

    @staticmethod
    def _kf_input_matrix(model: DesignModel) -> np.ndarray:
        # u = [dn_old (N), dn_new (N), 1]: the last column carries the drift c of a non-steady point.
        n = len(model.speeds)
        B = np.zeros((2, 2 * n + 1))
        B[0, 0:n] = model.b_old
        B[0, n:2 * n] = model.b_new
        B[0, 2 * n] = model.c
        return B

    def _set_model(self, model: DesignModel, speeds_now, carry_report: bool) -> None:
        """Switch to a new design model; keep the present one-cycle prediction (bumpless)."""
        old = self.model
        if old is None or self.kf is None:
            self.model = model
            return
        n = np.asarray(speeds_now, dtype=float)
        q_hat = old.flow_m3_s + float(self._filter.x[0])

        def pred(m: DesignModel, dq: float) -> float:
            return m.flow_m3_s + m.predict(dq, n, n, 0.0)

        # x_new = T x_old + offset; the map is affine in dq_old, so two evaluations give it exactly.
        dq0 = q_hat - old.flow_m3_s
        off_q = old.flow_m3_s - model.flow_m3_s
        base = pred(old, dq0) - pred(model, dq0 + off_q)
        slope = old.a - model.a
        T = np.array([[1.0, 0.0], [slope, 1.0]])
        offset = np.array([off_q, base - slope * dq0])
        d_before = float(self._filter.x[1])
        self._filter.transform(T, offset)
        if carry_report:
            self._d_report_offset += d_before - float(self._filter.x[1])
        self.model = model
        self._filter.set_model(A=np.array([[model.a, 1.0], [0.0, 1.0]]), B=self._kf_input_matrix(model))
        self._posterior_last = None  # the RLS regression needs one cycle in the same frame
        self._cycles_since_relin = 0
        self._settled = 0
        self._detectable = offset_free_detectable(self._filter.A, self._filter.C, 1) and 0.0 < model.a < 1.0

    def _reset_rls(self, model: DesignModel) -> None:
        rs = self.settings.rls
        f = rs.time_constant_factor
        # The plausible range is centred on the physics, not on what the RLS has learned so far.
        t = self._t_phys if math.isfinite(self._t_phys) else model.time_constant_s
        lo, hi = math.exp(-self.cycle_s / (t / f)), math.exp(-self.cycle_s / (t * f))
        if self.rls is None:
            self.rls = RecursiveLeastSquares([model.a], rs.initial_covariance, rs.forgetting,
                                             rs.excitation_threshold_m3_s, rs.covariance_min, rs.covariance_max,
                                             [lo], [hi], rs.max_step)
        else:
            self.rls.reset([model.a], None, [lo], [hi])

    def _operating_model(self, setpoint: float, nu: float, speeds_now) -> DesignModel:
        """Design model at the operating point of a setpoint, with the RLS correction of T carried over."""
        q, n = self._operating_point(setpoint, nu)
        model = self._linearise(q, n, nu, steady=True)
        t_phys = model.time_constant_s
        if self.model is not None and self._design.is_operating_point and math.isfinite(self._t_phys):
            model = model.with_a(math.exp(-self.cycle_s / (t_phys * self._design.time_constant_s / self._t_phys)))
        self._t_phys = t_phys
        return model

    def _observe(self, pv: ProcessValues, setpoint: float, applied, operating: bool) -> _Observation:
        ks, ms = self.settings.kalman, self.settings.mpc
        speeds = self._measured_speeds(pv, applied)
        flow_ok = pv.flow_ok and math.isfinite(pv.flow_m3_s)
        y = float(pv.flow_m3_s)
        relin = ""
        # Start (or after a long gap): a local model at the measured point, filter from the meter.
        if self.kf is None:
            q0 = y if flow_ok else 0.0
            if self._init_flow is not None:
                q0, self._init_flow = float(self._init_flow), None
            self.model = self._linearise(max(q0, 1e-3), speeds, self._nu_hat, steady=False)
            self._new_filter(self.model, q0 - self._design.flow_m3_s)
            self._t_last, self._speeds_last = pv.t_s, speeds
            # A cold start on a running line takes the oil from its first steady samples (the settling hold's);
            # a start from rest learns it by the low-pass (the start-up's speeds ramp).
            if flow_ok and q0 >= 0.01 and not self._nu_known and self._restored is None:
                self._seed = self._new_seed()
            self._posterior_last = None
            relin = "init"
        cycles = max(int(round((pv.t_s - self._t_last) / self.cycle_s)), 0) if self._t_last is not None else 1
        near = abs(self._flow_estimate() - setpoint) <= ms.track_local_band * max(setpoint, 1e-3)
        want_operating = operating or near
        # Frame choice: the operating point, or the present point (start-up).
        if want_operating:
            if not self._design.is_operating_point:
                self._set_model(self._operating_model(setpoint, self._nu_hat, speeds), self._speeds_last, False)
                self._d_report_offset = 0.0
                self._frame_setpoint = setpoint
                self._nu_lin = self._nu_hat
                self._reset_rls(self._design)
                relin = "operating_point"
                if self._restored is not None:
                    self._apply_restored(setpoint)
            elif self._frame_setpoint is None or abs(setpoint - self._frame_setpoint) > 1e-9:
                self._set_model(self._operating_model(setpoint, self._nu_hat, speeds), self._speeds_last, True)
                self._frame_setpoint = setpoint
                self._nu_lin = self._nu_hat
                self._reset_rls(self._design)
                relin = "setpoint"
        else:
            q_hat = max(self._flow_estimate(), 1e-3)
            if q_hat < 0.01:
                # The column stands (check valves): nothing to filter, start from the meter.
                self.model = self._linearise(0.01, self._speeds_last, self._nu_hat, steady=False)
                self._new_filter(self.model, (y if flow_ok else 0.0) - self._design.flow_m3_s)
                cycles = 0
            else:
                local = self._linearise(q_hat, self._speeds_last, self._nu_hat, steady=False)
                d = float(self._filter.x[1])
                self._filter.x = np.array([q_hat - local.flow_m3_s, d])
                self.model = local
                self._filter.set_model(A=np.array([[local.a, 1.0], [0.0, 1.0]]), B=self._kf_input_matrix(local))
            self._frame_setpoint = None
            self._posterior_last = None
            relin = relin or "local"
        self._settled += 1
        # Time update over the cycles since the last observation (speeds interpolated over a gap).
        m = self._design
        n_lin = np.asarray(m.speeds)
        s0 = np.asarray(self._speeds_last, dtype=float)
        s1 = np.asarray(speeds, dtype=float)
        for j in range(cycles):
            a_ = s0 + (s1 - s0) * j / cycles
            b_ = s0 + (s1 - s0) * (j + 1) / cycles
            self._filter.predict(np.concatenate([a_ - n_lin, b_ - n_lin, [1.0]]))
        # Measurement update, gated; the NIS goes to the monitor either way.
        kf_updated, nis, outlier = False, math.nan, False
        if flow_ok and cycles > 0:
            upd = self._filter.update([y - m.flow_m3_s], gate=ks.outlier_gate)
            nis, kf_updated, outlier = upd.nis, upd.applied, not upd.applied
            self._updates += int(upd.applied)
            # The fault test judges the innovation against the noise the meter really has (the estimate, the
            # datasheet's at least: a quieter meter does not make the test touchier than it was tuned); the
            # filter itself keeps the estimate's dead band, so its gain does not follow every wobble.
            r_test = float(self.noise.test_variance()[0])
            s_est = float(upd.innovation_cov[0, 0]) - float(self._filter.R[0, 0]) + r_test
            self.monitor.push(float(upd.innovation[0]) ** 2 / s_est if s_est > 0.0 else upd.nis)
            if upd.applied:
                self._jump_test(float(upd.innovation[0]) / math.sqrt(float(upd.innovation_cov[0, 0])))
                self._learn_noise(upd)
        # RLS on a, at an operating point, one cycle after the last one in the same frame.
        rls_reason = "not_operating_point"
        if m.is_operating_point and self.rls is not None:
            if self._posterior_last is None or cycles != 1:
                rls_reason = "no_history"
            else:
                phi = float(self._posterior_last[0])
                d_prev = float(self._posterior_last[1])
                target = y - m.flow_m3_s - (m.b_old @ (s0 - n_lin) + m.b_new @ (s1 - n_lin) + m.c) - d_prev
                rs = self.settings.rls
                # Learn only where the regression holds: d_hat settled (it is subtracted from the target),
                # and the flow within the range where the linear model is valid.
                valid = (abs(phi) <= rs.validity_fraction * m.flow_m3_s and self._settled >= rs.settle_cycles
                         and _max_abs_deviation(s1, n_lin) <= rs.speed_validity
                         and _max_abs_deviation(s0, n_lin) <= rs.speed_validity)
                learn = flow_ok and not outlier and not self.monitor.fault and valid
                floor = self.settings.rls.excitation_sigmas * math.sqrt(max(self._posterior_var_last, 0.0))
                res = self.rls.update([phi], target, learn=learn, noise_floor=floor)
                rls_reason = res.reason
                if res.updated:
                    new = m.with_a(float(res.theta[0]))
                    self.model = new
                    self._filter.set_model(A=np.array([[new.a, 1.0], [0.0, 1.0]]), B=self._kf_input_matrix(new))
                    self._detectable = offset_free_detectable(self._filter.A, self._filter.C, 1) and 0.0 < new.a < 1.0
        self._posterior_last = self._filter.x.copy() if (kf_updated and self._design.is_operating_point) else None
        self._posterior_var_last = float(self._filter.P[0, 0])
        # Viscosity estimate from the steady flow the model expects at these speeds, and re-linearisation.
        seeded = (self._design.is_operating_point and self._seed is not None and kf_updated
                  and not self.monitor.fault and self._seed_viscosity(pv.t_s, y, speeds, setpoint))
        if seeded:
            relin = "viscosity_seed"
        elif self._design.is_operating_point:
            m = self._design
            q_ss = m.flow_m3_s + (m.b @ (s1 - np.asarray(m.speeds)) + float(self._filter.x[1]) + m.c) / (1.0 - m.a)
            nu = viscosity_from_balance(self.line, q_ss, speeds)
            if nu is not None and kf_updated:
                # Low-pass: the balance turns the disturbance estimate's noise into viscosity noise (a
                # 4e-4 m^3/s wobble of d_hat is 6 l/s of steady flow); only a lasting change should move it.
                g = min(self.cycle_s / ms.viscosity_filter_s, 1.0)
                self._nu_hat += g * (nu - self._nu_hat)
            self._cycles_since_relin += 1
            moved = abs(self._nu_hat / self._nu_lin - 1.0) > ms.relinearise_viscosity_change
            if moved and self._cycles_since_relin > 5 and not self.monitor.fault:
                self._set_model(self._operating_model(setpoint, self._nu_hat, speeds), speeds, True)
                self._nu_lin = self._nu_hat
                self._reset_rls(self._design)
                relin = "viscosity"
        self._update_bias(pv, speeds)
        self._t_last, self._speeds_last = pv.t_s, speeds
        return _Observation(speeds, kf_updated, nis, outlier, rls_reason, relin)

    def _new_seed(self) -> ViscositySeed:
        ms = self.settings.mpc
        return ViscositySeed(self.line, ms.viscosity_seed_samples, ms.viscosity_seed_max_samples,
                             ms.viscosity_seed_speed_tolerance, ms.viscosity_seed_acceleration_m3_s2,
                             self._plausible_viscosity())

    def _seed_viscosity(self, t_s: float, flow_m3_s: float, speeds, setpoint: float) -> bool:
        """A cold start's first steady samples: once they give the oil's viscosity, the design model is rebuilt
        at it (bumpless: the disturbance absorbs the difference). True when it was."""
        seed = self._seed
        if seed is None:
            return False
        nu = seed.push(t_s, flow_m3_s, speeds)
        if seed.done:
            self._seed = None
            self._nu_known = True
        if nu is None:
            return False
        self._nu_hat = nu
        self._set_model(self._operating_model(setpoint, nu, speeds), speeds, True)
        self._nu_lin = nu
        self._reset_rls(self._design)
        # The window was steady: its mean is the flow, and the disturbance the one that holds it there. The
        # filter's own estimate had followed the datasheet oil's drift meanwhile (its prior model was wrong).
        m = self._design
        dq = seed.mean_flow_m3_s - m.flow_m3_s
        n = np.asarray(seed.mean_speeds, dtype=float) - np.asarray(m.speeds, dtype=float)
        d_before = float(self._filter.x[1])
        d = (1.0 - m.a) * dq - float(m.b @ n) - m.c
        self._filter.x = np.array([dq, d])
        P = self._filter.P.copy()
        P[0, 0] = min(float(P[0, 0]), float(self._filter.R[0, 0]) / max(self.settings.mpc.viscosity_seed_samples, 1))
        P[0, 1] = P[1, 0] = 0.0
        self._filter.P = P
        self._d_report_offset += d_before - d
        self._posterior_last = None
        return True

    def _learn_noise(self, upd) -> None:
        """Covariance matching of the meter noise, while nothing else explains the innovations.

        Not fed for a while after a jump alarm (the innovations then carry the
        step), nor off the operating point (start-up, where the local model
        is rough). A fault of the NIS window test does not stop it: a noisier
        meter than the datasheet's is exactly what raises that test, and the
        estimate (a variance about the running mean) does not take a bias for
        noise.
        """
        ks = self.settings.kalman
        self._since_jump += 1
        if not ks.noise_adaptation or self._since_jump < ks.nis_window:
            return
        if not self._design.is_operating_point:
            return
        prior = float(upd.innovation_cov[0, 0]) - float(self._filter.R[0, 0])
        self.noise.update(upd.innovation, [prior])
        self._filter.R = np.diag(self.noise.R)

    def _jump_test(self, z: float) -> None:
        """Two-sided CUSUM on the normalised innovation; an alarm re-opens the disturbance covariance.

        The quiet Q_f[d, d] keeps the meter noise away from the pumps, but it
        also makes d_hat slow after a real step (a viscosity jump). A lasting
        bias of the innovation is the signature of such a step: the CUSUM
        finds it within a few cycles, and raising P[d, d] lets the filter
        take the new level at once, instead of over minutes.
        """
        ks = self.settings.kalman
        if ks.jump_disturbance_variance == 0.0:
            return
        self._cusum_hi = max(0.0, self._cusum_hi + z - ks.jump_cusum_drift)
        self._cusum_lo = max(0.0, self._cusum_lo - z - ks.jump_cusum_drift)
        if max(self._cusum_hi, self._cusum_lo) > ks.jump_cusum_threshold:
            self._cusum_hi = self._cusum_lo = 0.0
            self._filter.P[1, 1] = max(self._filter.P[1, 1], ks.jump_disturbance_variance)
            self._jumps += 1
            self._settled = 0
            self._since_jump = 0

    def _update_bias(self, pv: ProcessValues, speeds) -> None:
        """Measured minus modelled pressure, filtered: corrects the rows that have a transmitter."""
        gain = self.settings.mpc.pressure_bias_gain
        if gain == 0.0 or not self._design.is_operating_point:
            return
        lim = self.settings.mpc.pressure_bias_max_bar
        lin = RiseLinearisation.at(self.line, speeds, self._flow_estimate())
        rises = [float(v) for v in lin.rise_bar]
        measured = self._measured_pressures(pv)
        for row in self.pmap.measured_rows:
            if row.tag not in measured or row.tag in pv.bad:
                continue
            v = measured[row.tag]
            if not math.isfinite(v):
                continue
            err = v - row.value_bar(*rises)
            b = self._bias.get(row.name, 0.0)
            self._bias[row.name] = min(max(b + gain * (err - b), -lim), lim)

    # ------------------------------------------------------------------ target
    def _target(self, setpoint: float, lin: RiseLinearisation) -> SteadyTarget:
        return self._steady_target(self._design, float(self._filter.x[1]), setpoint, lin)

    # ------------------------------------------------------------------ report
    def _diagnostics(self, obs: _Observation, sol: MpcSolution | None, target: SteadyTarget | None,
                     rung: int) -> MpcDiagnostics:
        m, kf = self._design, self._filter
        d = float(kf.x[1])
        return MpcDiagnostics(
            flow_estimate_m3_s=self._flow_estimate(),
            disturbance_estimate_m3_s=d + self._d_report_offset,
            disturbance_frame_m3_s=d,
            a_hat=float(m.a),
            b1=float(m.b[0]),
            b2=float(m.b[1]) if len(m.b) > 1 else None,
            design_time_constant_s=float(m.time_constant_s),
            nis=float(obs.nis) if math.isfinite(obs.nis) else 0.0,
            nis_window_mean=float(self.monitor.mean),
            nis_window_bound=float(self.monitor.bound),
            kf_updated=bool(obs.kf_updated),
            kf_outlier=bool(obs.outlier),
            rls=obs.rls_reason,
            relinearised=obs.relinearised,
            viscosity_estimate_m2_s=float(self._nu_hat),
            operating_point_m3_s=float(m.flow_m3_s),
            qp_status="" if sol is None else sol.status,
            qp_solve_ms=0.0 if sol is None else float(sol.solve_ms),
            qp_iterations=-1.0 if sol is None else float(sol.iterations),
            qp_rows=0.0 if sol is None else float(sol.n_rows),
            fallback_rung=float(rung),
            slack_max=0.0 if sol is None or not sol.ok else float(sol.slack_max),
            setpoint_unreachable=bool(self._unreachable),
            detectable=bool(self._detectable),
            estimator_fault=bool(self._fault_cycles > 0),
            disturbance_jumps=float(self._jumps),
            target=None if target is None else TargetReport(
                float(target.flow_m3_s), tuple(float(n) for n in target.speeds), target.status,
                float(target.solve_ms)),
            slack={g: float(v) for g, v in sol.slack.items()} if sol is not None and sol.ok else {},
        )


def _max_abs_deviation(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over the stations, NaN if any is NaN (as numpy's max): in floats, it runs every cycle."""
    out = 0.0
    for x, y in zip(a.tolist(), b.tolist(), strict=True):
        v = abs(x - y)
        if v != v:
            return math.nan
        out = max(out, v)
    return out
