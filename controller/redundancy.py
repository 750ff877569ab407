"""Analytical redundancy: every flow and pressure transmitter checked against all the others.

The line's instruments measure more than the state they depend on. In the
rigid-column model the whole line is described by a handful of unknowns,

    theta = [Q, P_in, G_0 .. G_{N-1}]

(the flow [m^3/s], the head station's suction [bar] and the pressure
gradient of each segment downstream of a station [bar/km]: friction plus
the column's acceleration, uniform in the rigid column, so the segments'
gradients are tied together by a soft prior). Every transmitter is a known
function of theta and the measured pump speeds:

* a flow meter (tank-farm meter, head-station meter): ``Q``;
* a pressure at x: ``P_in + sum of the rises of the stations upstream of x
  - sum of G_j over the segment lengths up to x - rho g (z(x) - z_0)``, with
  each running station's rise ``rho g (a0 n^2 - a1 Q^2)`` (floored at 0, the
  bypass check valve). The station pump curves make the flow observable
  from the pressures alone, independently of the viscosity.

Each cycle a weighted least-squares fit (Gauss-Newton on the pump curves'
Q^2, the rest linear) gives theta, the reconciled value and uncertainty of
every tag, and the normalised residual of every transmitter in the fit.
A transmitter that lies is found by the residuals, two ways:

* a **persistent jump** (the validator's "new level") is accepted only when
  the others agree with the new level (its prediction residual within
  ``accept_z_max``); otherwise it is a **bias** and is excluded at once;
* a **drift** or a bias too small to jump is found by a two-sided CUSUM per
  transmitter on its normalised residual (clipped, so one outlier cannot
  trip it); serial elimination excludes the one with the largest statistic,
  if its residual signature can be told apart from every other's.

An excluded transmitter is replaced by its reconciled value (the model's
estimate from the others) and re-admitted once its prediction residual has
been small for ``readmit_cycles``. The noise of each transmitter is
estimated online (bounded), so a noisier instrument than the datasheet's
does not raise false alarms. Detection only runs while the model holds:
enough redundancy to determine the line, a line that flows (at rest the
check valves hold the column, and a stopped station's discharge is not its
suction plus a rise), and (where pressure waves
matter, ``steady_window_s``) a quiet line; a transmitter that reads the
atmospheric floor sits in a slack section the rigid column does not
describe, and is left out of the fit.

Pure numerics: no I/O, the same in the study and the service.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controller.settings import RedundancySettings
from oilline.config import G_M_S2, PipelineConfig
from oilline.signals import FLOW, HEAD_FLOW, TANK_PRESSURE, route_tag, station_tag

__all__ = ["LineObservationModel", "ProfileMap", "Exclusion", "Reconciliation", "Reconciler"]

BAR = 1e5
HISTORY = 150
"""Residuals kept per transmitter, for telling a bias from a drift (5 min of 2-s cycles)."""


@dataclass(frozen=True)
class _Row:
    """One transmitter as a function of theta."""

    tag: str
    kind: str
    """``flow`` or ``pressure``."""
    position_km: float
    linear: NDArray[np.float64]
    """Coefficients on [P_in, G_0 .. G_{N-1}] (pressure rows; zeros for flows)."""
    static_bar: float
    """-rho g (z(x) - z_0) [bar]."""
    rises: tuple[int, ...]
    """Stations whose rise is added (those upstream of the transmitter)."""


@dataclass(frozen=True)
class _Selection:
    upstream: NDArray
    linear: NDArray
    flow: NDArray
    static: NDArray


class LineObservationModel:
    """The transmitters of a line as functions of theta = [Q, P_in, G_0 .. G_{N-1}]."""

    def __init__(self, pipeline: PipelineConfig):
        self.pipeline = pipeline
        st = pipeline.stations
        self.n_stations = len(st)
        self.n_unknowns = 2 + self.n_stations
        self._x_km = [s.position_km for s in st]
        self._rho_g_bar_m = pipeline.density_kg_m3 * G_M_S2 / BAR
        self._a0 = np.array([s.pump.a0_m for s in st])
        self._a1 = np.array([s.pump.a1_s2_m5 for s in st])
        self._a0_list = [float(v) for v in self._a0]
        self._a1_list = [float(v) for v in self._a1]
        z0 = float(pipeline.elevation_m(0.0))
        self._z0 = z0
        rows: list[_Row] = [
            _Row(FLOW, "flow", pipeline.flow_meter_position_km, np.zeros(self.n_stations + 1), 0.0, ()),
            _Row(HEAD_FLOW, "flow", 0.0, np.zeros(self.n_stations + 1), 0.0, ()),
        ]
        for k, s in enumerate(st):
            rows.append(self._pressure_row(station_tag(s.name, "suction_pressure_bar"), s.position_km, k, False))
            rows.append(self._pressure_row(station_tag(s.name, "discharge_pressure_bar"), s.position_km, k, True))
        for km in pipeline.route_points_km:
            rows.append(self._pressure_row(route_tag(km), km, self._segment(km), True))
        rows.append(self._pressure_row(TANK_PRESSURE, pipeline.length_km, self.n_stations - 1, True))
        self.rows = rows
        self.tags = [r.tag for r in rows]
        self.index = {r.tag: i for i, r in enumerate(rows)}
        self._is_flow = np.array([r.kind == "flow" for r in rows])
        self._linear = np.array([r.linear for r in rows])
        self._static = np.array([r.static_bar for r in rows])
        self._upstream = np.array([[1.0 if k in r.rises else 0.0 for k in range(self.n_stations)] for r in rows])

    def _segment(self, km: float) -> int:
        """The station whose segment holds position ``km`` (the last station at or before it)."""
        k = 0
        for j, x in enumerate(self._x_km):
            if x <= km + 1e-9:
                k = j
        return k

    def _lengths_km(self, km: float, last_station: int) -> NDArray[np.float64]:
        """Length of each segment between 0 and ``km``. [km]"""
        ends = [*self._x_km[1:], self.pipeline.length_km]
        out = np.zeros(self.n_stations)
        for j in range(last_station + 1):
            out[j] = max(min(km, ends[j]) - self._x_km[j], 0.0)
        return out

    def _pressure_row(self, tag: str, km: float, station: int, downstream: bool) -> _Row:
        lengths = self._lengths_km(km, station)
        linear = np.concatenate([[1.0], -lengths])
        static = -self._rho_g_bar_m * (float(self.pipeline.elevation_m(km * 1e3)) - self._z0)
        rises = tuple(range(station + 1)) if downstream else tuple(range(station))
        return _Row(tag, "pressure", km, linear, static, rises)

    # ---------------------------------------------------------------- the model
    def rises_bar(self, flow: float, speeds: Sequence[float], running: Sequence[bool]) -> tuple[NDArray, NDArray]:
        """Each station's rise [bar] and its derivative with respect to Q [bar/(m^3/s)]."""
        # In floats, station by station: the same operations as on arrays, without their per-call cost (this
        # runs a few times a cycle).
        rho = self._rho_g_bar_m
        rise = np.zeros(self.n_stations)
        d_rise = np.zeros(self.n_stations)
        for k, (a0, a1, n, on) in enumerate(zip(self._a0_list, self._a1_list, speeds, running, strict=True)):
            n = float(n)
            head = a0 * n * n - a1 * flow * flow
            if bool(on) and head > 0.0:
                rise[k] = rho * head
                d_rise[k] = -2.0 * rho * a1 * flow
        return rise, d_rise

    def predict(self, theta: NDArray, speeds, running, rows: Sequence[int] | None = None) -> tuple[NDArray, NDArray]:
        """Predicted values of the given rows and their Jacobian with respect to theta."""
        return self.predict_selection(theta, speeds, running, self.selection(rows))

    def selection(self, rows: Sequence[int] | None = None) -> _Selection:
        """The model's tables cut to some rows, for predictions of those rows again and again (a fit)."""
        sel = slice(None) if rows is None else np.asarray(rows, dtype=int)
        return _Selection(self._upstream[sel], self._linear[sel], self._is_flow[sel], self._static[sel])

    def predict_selection(self, theta: NDArray, speeds, running, sel: _Selection) -> tuple[NDArray, NDArray]:
        """``predict`` for the rows of a ``selection``."""
        q = float(theta[0])
        rise, d_rise = self.rises_bar(q, speeds, running)
        y = np.where(sel.flow, q, sel.linear @ theta[1:] + sel.static + sel.upstream @ rise)
        jac = np.empty((len(y), self.n_unknowns))
        jac[:, 0] = np.where(sel.flow, 1.0, sel.upstream @ d_rise)
        jac[:, 1:] = sel.linear
        return y, jac

    def profile_map(self, x_km: NDArray) -> ProfileMap:
        """The pressures at fixed positions as an affine map of theta and the rises, built once."""
        x = np.asarray(x_km, dtype=float)
        seg = np.clip(np.searchsorted(np.asarray(self._x_km), x, side="right") - 1, 0, self.n_stations - 1)
        upstream = (np.arange(self.n_stations)[None, :] <= seg[:, None]).astype(float)
        ends = np.array([*self._x_km[1:], self.pipeline.length_km])
        starts = np.array(self._x_km)
        lengths = np.clip(np.minimum(x[:, None], ends[None, :]) - starts[None, :], 0.0, None)
        z = np.asarray(self.pipeline.elevation_m(x * 1e3), dtype=float)
        return ProfileMap(x, upstream, lengths, -self._rho_g_bar_m * (z - self._z0))

    def pressure_profile_bar(self, theta: NDArray, speeds, running, x_km: NDArray) -> NDArray:
        """Pressures at positions ``x_km`` (discharge side at a station node). [bar]"""
        rise, _ = self.rises_bar(float(theta[0]), speeds, running)
        return self.profile_map(x_km).pressures(theta, rise)


@dataclass(frozen=True)
class ProfileMap:
    """Pressures at fixed nodes: P = P_in + upstream @ rises - lengths @ G + static. [bar]"""

    x_km: NDArray[np.float64]
    upstream: NDArray[np.float64]
    lengths_km: NDArray[np.float64]
    static_bar: NDArray[np.float64]

    def pressures(self, theta: NDArray, rises: NDArray) -> NDArray:
        return theta[1] + self.upstream @ rises - self.lengths_km @ theta[2:] + self.static_bar


@dataclass(frozen=True)
class Exclusion:
    """A transmitter the others contradict."""

    tag: str
    reason: str
    """``bias`` (a level the others do not share) or ``drift`` (an error that grows)."""
    since_s: float
    magnitude: float
    """Measured minus reconciled value when it was excluded, in the tag's unit."""


@dataclass(frozen=True)
class Reconciliation:
    """One cycle's reconciled line state."""

    theta: NDArray[np.float64]
    """[Q m^3/s, P_in bar, G_0 .. G_{N-1} bar/km]."""
    covariance: NDArray[np.float64]
    estimates: dict[str, float]
    """Reconciled value of every tag of the model."""
    sigmas: dict[str, float]
    """Standard deviation of each reconciled value."""
    residuals_z: dict[str, float]
    """Normalised residual of each transmitter in the fit (or its prediction residual when out of it)."""
    used: frozenset[str]
    excluded: dict[str, Exclusion]
    rejected: frozenset[str]
    """Candidates (persistent jumps) the others contradicted this cycle."""
    detecting: bool
    """The model holds and there is redundancy: the detector ran this cycle."""
    determinate: bool
    """The fit determined every unknown."""
    speeds: tuple[float, ...]
    running: tuple[bool, ...]

    @property
    def flow_m3_s(self) -> float:
        return float(self.theta[0])

    @property
    def flow_sigma_m3_s(self) -> float:
        return float(math.sqrt(max(self.covariance[0, 0], 0.0)))


@dataclass
class _Track:
    cusum_hi: float = 0.0
    cusum_lo: float = 0.0
    noise_scale_sq: float = 1.0
    samples: int = 0
    history: deque = field(default_factory=lambda: deque(maxlen=HISTORY))
    z_recent: deque = field(default_factory=lambda: deque(maxlen=8))
    samples_out: int = 0
    recent: deque = field(default_factory=deque)
    """Prediction residuals [sigma] of an excluded transmitter, for its re-admission."""


class Reconciler:
    """Stateful reconciliation and fault detection over the line's transmitters."""

    def __init__(self, pipeline: PipelineConfig, settings: RedundancySettings, cycle_s: float):
        self.model = LineObservationModel(pipeline)
        self.settings = settings
        self.cycle_s = cycle_s
        s = settings
        self._sigma_base = np.array([
            math.hypot(s.flow_meter_sigma_m3_s, s.flow_model_sigma_m3_s) if r.kind == "flow"
            else math.hypot(s.pressure_sigma_bar, s.pressure_model_sigma_bar)
            for r in self.model.rows
        ])
        self._tracks = {t: _Track() for t in self.model.tags}
        self.steady_window_s = float(settings.steady_window_s)
        self._speed_history: deque[tuple[float, tuple[float, ...], tuple[bool, ...], float]] = deque()
        self.excluded: dict[str, Exclusion] = {}
        self.unisolable: set[str] = set()
        """Transmitters whose alarm could not be told apart from another's (reported, not excluded)."""
        self._theta: NDArray | None = None
        self._floor_bar = pipeline.atmospheric_pressure_bar
        self._inlet_bar = pipeline.inlet_pressure_bar
        self._boundaries = {station_tag(pipeline.stations[0].name, "suction_pressure_bar"), TANK_PRESSURE}
        """The supply tank and the tank farm hold these two: boundaries, never a slack line section."""
        self._tank_row = self.model.index[TANK_PRESSURE]
        self._tank_bar = pipeline.tank_pressure_bar
        nst = self.model.n_stations
        prior = np.zeros((nst, self.model.n_unknowns))
        prior_y = np.zeros(nst)
        prior_sigma = np.zeros(nst)
        prior[0, 1] = 1.0
        prior_y[0] = self._inlet_bar
        prior_sigma[0] = s.inlet_prior_sigma_bar
        for j in range(nst - 1):
            prior[j + 1, 2 + j] = -1.0
            prior[j + 1, 3 + j] = 1.0
            prior_sigma[j + 1] = s.gradient_continuity_sigma_bar_km
        self._prior, self._prior_y, self._prior_sigma = prior, prior_y, prior_sigma
        # The priors' constant parts of the normal equations, the same every iteration of every cycle.
        self._prior_w = 1.0 / prior_sigma**2
        self._prior_info = prior.T @ (prior * self._prior_w[:, None])

    @property
    def tags(self) -> list[str]:
        return self.model.tags

    def _sigma(self, i: int) -> float:
        tr = self._tracks[self.model.tags[i]]
        return float(self._sigma_base[i] * math.sqrt(tr.noise_scale_sq))

    def sigma(self, tag: str) -> float:
        """The noise of a transmitter as the detector has learned it (datasheet x online scale). [unit]"""
        return self._sigma(self.model.index[tag])

    def _initial_theta(self, y: dict[int, float], speeds, running) -> NDArray:
        flows = [v for i, v in y.items() if self.model.rows[i].kind == "flow"]
        q = float(np.median(flows)) if flows else 0.5
        theta = np.zeros(self.model.n_unknowns)
        theta[0] = max(q, 0.0)
        theta[1] = self._inlet_bar
        return theta

    def _fit(self, y: dict[int, float], speeds, running, theta0: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Gauss-Newton WLS: theta, its covariance, and the Jacobian and sigmas of the used rows."""
        rows = sorted(y)
        n_meas = len(rows)
        # The tank farm's configured back pressure as a weak pseudo-measurement of the line's end: with
        # the supply tank's, it fixes the gradient from the rises when no transmitter can.
        all_rows = [*rows, self._tank_row]
        obs = np.array([*(y[i] for i in rows), self._tank_bar])
        sig = np.array([*(self._sigma(i) for i in rows), self.settings.tank_prior_sigma_bar])
        theta = theta0.copy()
        info = np.eye(self.model.n_unknowns)
        jac = np.zeros((len(all_rows), self.model.n_unknowns))
        sel = self.model.selection(all_rows)
        w = 1.0 / sig**2
        wp = self._prior_w
        for _ in range(3):
            pred, jac = self.model.predict_selection(theta, speeds, running, sel)
            info = jac.T @ (jac * w[:, None]) + self._prior_info
            grad = jac.T @ (w * (obs - pred)) + self._prior.T @ (wp * (self._prior_y - self._prior @ theta))
            try:
                step = np.linalg.solve(info, grad)
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(info, grad, rcond=None)[0]
            theta = theta + step
            theta[0] = max(theta[0], 0.0)
            if float(np.max(np.abs(step))) < 1e-10:
                break
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(info)
        return theta, cov, jac[:n_meas], sig[:n_meas]

    def update(
        self,
        values: Mapping[str, float | None],
        usable: set[str] | frozenset[str],
        candidates: set[str] | frozenset[str],
        speeds: Sequence[float],
        running: Sequence[bool],
        t_s: float,
        detect: bool = True,
    ) -> Reconciliation:
        """One cycle: fit, detect, decide on candidates and exclusions.

        ``values`` are the raw readings; ``usable`` the tags that passed the
        validator's own checks this cycle; ``candidates`` the tags whose
        persistent jump waits for the others' agreement. ``detect=False``
        only fits (no statistics, no exclusions).
        """
        s = self.settings
        model = self.model
        speeds = tuple(float(v) for v in speeds)
        # A pump adds head while it turns, whatever its run command says: a tripped station's drive runs
        # down over several seconds. The rise follows the measured speed.
        running = tuple(bool(r) or v > 1e-6 for r, v in zip(running, speeds, strict=True))
        ok_value = {t: float(v) for t, v in values.items()
                    if t in model.index and v is not None and math.isfinite(float(v))}
        # A transmitter at the atmospheric floor reads a slack section, which the model does not describe.
        slack = {t for t, v in ok_value.items()
                 if t not in self._boundaries and model.rows[model.index[t]].kind == "pressure"
                 and v <= self._floor_bar + s.slack_margin_bar}
        fit_tags = [t for t in model.tags if t in usable and t in ok_value and t not in self.excluded
                    and t not in candidates and t not in slack]
        y = {model.index[t]: ok_value[t] for t in fit_tags}
        theta0 = self._theta if self._theta is not None else self._initial_theta(y, speeds, running)
        theta, cov, jac, sig = self._fit(y, speeds, running, theta0)
        self._theta = theta
        all_pred, all_jac = model.predict(theta, speeds, running)
        pred_var = np.maximum(np.einsum("ij,jk,ik->i", all_jac, cov, all_jac), 0.0)
        estimates = {t: float(all_pred[i]) for i, t in enumerate(model.tags)}
        sigmas = {t: float(math.sqrt(max(pred_var[i], 0.0))) for i, t in enumerate(model.tags)}
        determinate = bool(np.all(np.diag(cov)[:1] < s.flow_determinate_sigma_m3_s**2))
        # Normalised residuals of the rows in the fit: e / sqrt(sigma^2 - J C J^T).
        rows = sorted(y)
        z_fit: dict[str, float] = {}
        for i, r in enumerate(rows):
            tag = model.tags[r]
            v = sig[i] ** 2 - pred_var[r]
            e = y[r] - all_pred[r]
            z_fit[tag] = e / math.sqrt(v) if v > 1e-12 * sig[i] ** 2 else 0.0
        # Prediction residual of a value outside the fit: e / sqrt(sigma^2 + J C J^T).
        z_out: dict[str, float] = {}
        for t, v in ok_value.items():
            if t in z_fit:
                continue
            i = model.index[t]
            # At the floor where the full-line model predicts the floor or less: a slack section, as read.
            pred = max(float(all_pred[i]), self._floor_bar) if t in slack else float(all_pred[i])
            z_out[t] = (v - pred) / math.sqrt(self._sigma(i) ** 2 + pred_var[i])
        redundancy = len(rows) + len(self._prior_y) - model.n_unknowns
        median_flow = self._median_flow(ok_value, usable, speeds, running)
        steady = self._steady(speeds, running, median_flow, t_s)
        # At rest the check valves hold the column: a station's discharge is not its suction plus its rise.
        flowing = not median_flow < s.flowing_min_m3_s
        detecting = bool(detect and steady and flowing and determinate and redundancy >= 2)

        rejected: set[str] = set()
        for t in candidates:
            if t in z_out and abs(z_out[t]) > s.accept_z_max and detecting:
                rejected.add(t)
                if t not in self.excluded:
                    self._exclude(t, "bias", t_s, ok_value[t] - estimates[t])
        if detecting:
            self._detect(rows, y, z_fit, jac, sig, cov, t_s, estimates)
            self._readmit(z_out, estimates, ok_value)
        return Reconciliation(
            theta=theta, covariance=cov, estimates=estimates, sigmas=sigmas,
            residuals_z={**z_out, **z_fit}, used=frozenset(fit_tags), excluded=dict(self.excluded),
            rejected=frozenset(rejected), detecting=detecting, determinate=determinate,
            speeds=speeds, running=running,
        )

    def _median_flow(self, values: dict[str, float], usable, speeds, running) -> float:
        """The median of every flow source (meters, each running pump's curve): one bad transmitter barely moves it."""
        model = self.model
        flows = [v for t, v in values.items() if t in usable and model.rows[model.index[t]].kind == "flow"]
        rho_g = model._rho_g_bar_m
        for k, s in enumerate(model.pipeline.stations):
            d = values.get(station_tag(s.name, "discharge_pressure_bar"))
            p = values.get(station_tag(s.name, "suction_pressure_bar"))
            tags = (station_tag(s.name, "discharge_pressure_bar"), station_tag(s.name, "suction_pressure_bar"))
            if not running[k] or d is None or p is None or not all(t in usable for t in tags) or s.pump.a1_s2_m5 <= 0:
                continue
            q2 = (s.pump.a0_m * speeds[k] ** 2 - (d - p) / rho_g) / s.pump.a1_s2_m5
            if q2 > 0.0:
                flows.append(math.sqrt(q2))
        return float(np.median(flows)) if flows else math.nan

    def _steady(self, speeds: tuple[float, ...], running: tuple[bool, ...], flow: float, t_s: float) -> bool:
        """No speed (nor the flow) moved beyond its band and no station started or stopped over the window.

        The rigid-column model holds in a real line only once its pressure
        waves have died out; judging transmitters during a transient would
        blame them for the line's own dynamics.
        """
        if self.steady_window_s <= 0.0:
            return True
        hist = self._speed_history
        hist.append((t_s, speeds, running, flow))
        while hist and hist[0][0] < t_s - self.steady_window_s - 1e-9:
            hist.popleft()
        if len(hist) < 5:
            return False  # a few cycles of history before the first judgement
        band, q_band = self.settings.steady_speed_band, self.settings.steady_flow_band_m3_s
        return all(r == running and not abs(q - flow) > q_band
                   and max((abs(a - b) for a, b in zip(n, speeds, strict=True)), default=0.0) <= band
                   for _, n, r, q in hist)

    def _exclude(self, tag: str, reason: str, t_s: float, magnitude: float) -> None:
        self.excluded[tag] = Exclusion(tag, reason, t_s, float(magnitude))
        tr = self._tracks[tag]
        tr.cusum_hi = tr.cusum_lo = 0.0
        tr.recent = deque(maxlen=self.settings.readmit_cycles)

    def _detect(self, rows, y, z_fit, jac, sig, cov, t_s: float, estimates: dict[str, float]) -> None:
        s = self.settings
        model = self.model
        for t, z in z_fit.items():
            tr = self._tracks[t]
            zc = max(-s.z_clip, min(s.z_clip, z))
            tr.cusum_hi = max(0.0, tr.cusum_hi + zc - s.cusum_k)
            tr.cusum_lo = max(0.0, tr.cusum_lo - zc - s.cusum_k)
            tr.history.append(y[model.index[t]] - estimates[t])
            tr.z_recent.append(z)
            # Bounded online noise estimate (slow, on the clipped residual).
            tr.samples += 1
            alpha = max(1.0 / tr.samples, 1.0 / s.noise_window_cycles) if s.noise_adapt else 0.0
            if alpha:
                tr.noise_scale_sq *= 1.0 + alpha * (zc * zc - 1.0)
                tr.noise_scale_sq = min(max(tr.noise_scale_sq, s.noise_scale_min**2), s.noise_scale_max**2)
        warm = {t for t in z_fit if self._tracks[t].samples >= s.warmup_cycles}
        alarmed = [t for t in warm if max(self._tracks[t].cusum_hi, self._tracks[t].cusum_lo) > s.cusum_h]
        if not alarmed:
            return
        # Serial elimination by the largest normalised residual (the measurement test: a gross error
        # smears into the other residuals, but the faulty transmitter's own stays the largest),
        # averaged over the last cycles so that one noisy sample does not pick the wrong one.
        # The alarm says that something is wrong; the measurement test, over every judged transmitter,
        # says which (the first statistic over its threshold need not be the faulty one's).
        worst = max(warm, key=lambda t: abs(float(np.mean(self._tracks[t].z_recent))))
        if not self._isolable(worst, rows, jac, sig, cov):
            # The fault cannot be told apart from another transmitter's: report, exclude neither.
            tr = self._tracks[worst]
            tr.cusum_hi = tr.cusum_lo = 0.0
            self.unisolable.add(worst)
            return
        tr = self._tracks[worst]
        self._exclude(worst, _kind(np.asarray(tr.history, dtype=float), self._sigma(self.model.index[worst])), t_s,
                      float(np.mean(list(tr.history)[-5:])))
        for t in z_fit:  # the fit changes without it: the others start again
            other = self._tracks[t]
            other.cusum_hi = other.cusum_lo = 0.0

    def _isolable(self, tag: str, rows, jac, sig, cov) -> bool:
        """The residual signature of ``tag`` differs from every other transmitter's in the fit."""
        w = 1.0 / sig
        a = jac * w[:, None]
        proj = np.eye(len(rows)) - a @ cov @ a.T
        i = rows.index(self.model.index[tag])
        col = proj[:, i]
        norm_i = float(np.linalg.norm(col))
        if norm_i < 1e-9:
            return False
        for j in range(len(rows)):
            if j == i:
                continue
            other = proj[:, j]
            norm_j = float(np.linalg.norm(other))
            if norm_j > 1e-9 and abs(float(col @ other)) / (norm_i * norm_j) > self.settings.isolability_max_correlation:
                return False
        return True

    def _readmit(self, z_out: dict[str, float], estimates: dict[str, float], values: dict[str, float]) -> None:
        """Follow each excluded transmitter: name its fault, and take it back once it agrees again.

        Back in when the mean of its last ``readmit_cycles`` prediction
        residuals is within ``readmit_z_max / sqrt(cycles)`` (what noise alone
        gives) and none of them is an outlier: a small steady bias stays out.
        """
        s = self.settings
        for t in list(self.excluded):
            z = z_out.get(t)
            tr = self._tracks[t]
            if z is None:
                tr.recent.clear()
                continue
            tr.history.append(values[t] - estimates[t])
            tr.recent.append(z)
            tr.samples_out += 1
            if tr.samples_out % 10 == 0:
                kind = _kind(np.asarray(tr.history, dtype=float), self._sigma(self.model.index[t]))
                ex = self.excluded[t]
                self.excluded[t] = Exclusion(t, kind, ex.since_s, float(np.mean(list(tr.history)[-10:])))
            if len(tr.recent) >= s.readmit_cycles:
                window = np.asarray(tr.recent, dtype=float)
                if abs(float(window.mean())) <= s.readmit_z_max / math.sqrt(len(window)) and \
                        float(np.max(np.abs(window))) <= s.z_clip:
                    del self.excluded[t]
                    tr.recent.clear()
                    tr.cusum_hi = tr.cusum_lo = 0.0
                    tr.history.clear()

    def reset(self) -> None:
        """Forget every exclusion and statistic (a new run)."""
        self._tracks = {t: _Track() for t in self.model.tags}
        self.excluded.clear()
        self.unisolable.clear()
        self._theta = None
        self._speed_history.clear()


def _kind(residuals: NDArray, sigma: float) -> str:
    """``drift`` when the residuals grow (a slope explains them far better than a level), else ``bias``.

    Over the window, each model is zero before some instant and, after it,
    a constant (bias) or a straight line (drift); the line is chosen only
    when it lowers the sum of squares by more than 25 sigma^2 (a slope
    significant at about 5 sigma). Early on, a drift looks like a bias; the
    verdict is revised while the transmitter stays excluded.
    """
    h = np.asarray(residuals, dtype=float)
    n = len(h)
    if n < 8 or not sigma > 0.0:
        return "bias"
    i = np.arange(n, dtype=float)

    def suffix(v: NDArray) -> NDArray:
        return np.cumsum(v[::-1])[::-1]

    k = np.arange(0, n - 4)
    m = (n - k).astype(float)
    s1, s2, sih = suffix(h)[k], suffix(h * h)[k], suffix(i * h)[k]
    si, sii = suffix(i)[k], suffix(i * i)[k]
    head = np.concatenate([[0.0], np.cumsum(h * h)])[k]
    step_ss = head + s2 - s1 * s1 / m
    mean_i = si / m
    cross = sih - mean_i * s1
    spread = sii - m * mean_i * mean_i
    ramp_ss = step_ss - cross * cross / spread
    return "drift" if (float(step_ss.min()) - float(ramp_ss.min())) / sigma**2 > 25.0 else "bias"
