"""Online spiral tracker: extended Kalman filter with batch re-linearisation and detection.

Model (THEORY.md sections 7-8), probes j = 1..n of one machine section, one steady-speed
segment::

    z_j(t) = c_j + b_j exp(lambda (t - t0)),      lambda = alpha + i omega

tracked in its kinematic state form, regular where the vector only drifts (lambda -> 0)::

    p_j' = v_j,   v_j' = lambda v_j,   lambda' = 0          (p_j = z_j, v_j = lambda r_j)
    x = [Re p_1, Im p_1, Re v_1, Im v_1, ..., alpha, omega]  (4 n + 2 real states)

Over a step dt the transition is exact: p <- p + phi(lambda, dt) v, v <- exp(lambda dt) v
(:func:`monitor.tracking.batch.phi`); the measurement of a probe is linear, z_j = p_j + noise.
c_j = p_j - v_j / lambda and r_j = v_j / lambda = b_j exp(lambda (t - t0)) follow by the
delta method. filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` does the
predict/update (F, H the Jacobians below, R from the noise estimate, Q optional).

Around the filter (docs/tracker.md says why):

* samples are averaged in time bins of ``bin_s`` (default min period / 120, <= 3 degrees
  of rotation); the EKF updates once per bin with all probes;
* each sample is gated against the prediction (chi2, 2 dof); a run of consistent
  outliers on a probe is a step (a new centre), isolated ones are counted and dropped;
* the noise of each probe is estimated online, robustly, from second differences
  (median), with a floor;
* an EKF is a one-pass Gauss-Newton: early linearisation errors stay. The tracker keeps
  the bins of the current regime and refits them (variable projection,
  :func:`monitor.tracking.batch.fit_window`, onset time profiled) on a geometric schedule, then
  restarts the EKF from the refit (state and covariance at the last bin);
* a departure detector (mean of whitened innovations over dyadic windows, chi2) finds
  where the vector leaves the model: the onset of a spiral from a steady vector, a step,
  the end of a spiral;
* detection states are statistical tests with thresholds derived from false-alarm
  rates (:class:`TrackerConfig`).

>>> import numpy as np
>>> from monitor.io.records import Sample
>>> tr = SpiralTracker(TrackerConfig(noise_um=0.2))
>>> for t in np.arange(0.0, 2400.0, 10.0):     # a forward spiral, period 1200 s
...     z = 30 + 8 * np.exp(2j * np.pi * t / 1200)
...     est = tr.update(Sample.from_phasor(t, "X", z, 3600.0))
>>> est.state, est.direction, round(est.period_s)
('spiral confirmed', 'forward', 1200)
"""

from __future__ import annotations

import bisect
import cmath
import copy
import math
from dataclasses import asdict, dataclass, fields

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.special import gammaincc
from scipy.stats import chi2 as _chi2
from scipy.stats import norm as _norm

from spiralwatch_errors import SpiralwatchError

from monitor.tracking.batch import fit_drift, fit_window, lambda_grid, phi, profile_onset, refine_onset, reframe, screen

__all__ = ["Alarm", "Forecast", "SpiralEstimate", "SpiralTracker", "TrackerConfig", "TrackerError", "STATES",
           "ALARM_KINDS", "transition", "transition_jacobian"]

STATES = ("steady", "rotation suspected", "spiral confirmed")
STEADY, SUSPECTED, CONFIRMED = STATES
ALARM_KINDS = ("segment", "suspected", "confirmed", "cleared", "ended", "step", "probe", "limit")
STATE_VERSION = 1
_TINY_VAR = 1e-30  # variance of a frozen lambda (a steady vector): lambda is not estimated


class TrackerError(SpiralwatchError, ValueError):
    """A tracker was configured or restored with invalid values."""


# =========================================================================== configuration


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`SpiralTracker`. Times in s, amplitudes in um.

    Detection thresholds are derived, not tuned: a test is looked at once per bin, so a
    false-alarm *rate* r (per day or year) gives a per-look probability
    p = r x bin_s / (period of the rate) (Bonferroni over looks, conservative), and the
    threshold is the normal or chi2 quantile of p.

    Attributes
    ----------
    min_period_s, max_period_s : float
        Range of spiral periods expected (20 min and 5 h). The shortest sets the bin
        width and the largest |omega| searched (twice as fast); the longest the window.
        A spiral is confirmed only with a period compatible with this range (95 %
        interval of omega); twice the range may raise a suspicion.
    bin_s : float or None
        Averaging bin, default min_period_s / 120.
    max_window_s : float or None
        Longest stretch of a regime kept for refits, default 1.6 max_period_s.
    window_turns : float
        A regime with a known period keeps at most this many turns.
    noise_um : float or None
        Known complex noise std per sample, um (E|w|^2 = noise^2); None: estimated.
    noise_floor_um_pp, phase_noise_floor_deg : float
        Floor of the noise: amplitude noise (um pp) and phase noise (deg) mapped to
        complex noise on z, sigma^2 >= (a/2)^2 + (|z| phi)^2.
    speed_tol_frac, speed_tol_rpm : float
        A sample whose speed differs from the segment's by more than
        max(frac x speed, rpm) starts a new segment.
    gate_probability : float
        Per-sample probability of rejecting a good sample (chi2 gate, 2 dof).
    step_run : int
        Consecutive, mutually consistent outliers on a probe that make a step.
    change_probability : float
        Per-look false-alarm probability of the departure detector (a false departure
        costs a refit, not an alarm).
    motion_probability : float
        Significance of motion (a velocity or a slow misfit) that makes a regime moving.
    suspect_false_per_day, confirm_false_per_year : float
        False-alarm rates of ``rotation suspected`` and ``spiral confirmed``.
    min_turn_confirm : float
        Turns observed (|omega| x time since onset) before confirming (physical guard:
        THEORY.md section 8, centre and rotation separate after about a quarter turn).
    max_misfit : float
        Largest slow-misfit power, as a fraction of the rotating power, of a confirmed
        spiral (a vector oscillating along a line leaves 100 %).
    growth_confidence : float
        Confidence of the growth classification.
    limit_circle_tol : float
        |growth per turn - 1| below which a spiral is a limit circle.
    amplitude_limit_um_pp : float or None
        Trip or zone limit for the forecast, um pp.
    limit_warning_s : float
        A ``limit`` alarm is raised when the forecast median is closer than this.
    forecast_horizon_s : float
    forecast_draws : int
        Monte Carlo draws for the forecast interval.
    refit_growth : float
        Refit when the regime's bins have grown by this factor.
    q_lambda : float
        Random-walk density of alpha and omega, 1/s per sqrt(s) (0: constant).
    q_centre_um : float
        Random-walk density of the positions, um per sqrt(s) (0: none).
    probes : tuple of str or None
        Probes of this machine section (others rejected); None accepts any.
    seed : int
        Seed of the forecast draws.
    """

    min_period_s: float = 1200.0
    max_period_s: float = 18000.0
    bin_s: float | None = None
    max_window_s: float | None = None
    window_turns: float = 3.0
    noise_um: float | None = None
    noise_floor_um_pp: float = 0.2
    phase_noise_floor_deg: float = 0.05
    speed_tol_frac: float = 0.01
    speed_tol_rpm: float = 20.0
    gate_probability: float = 1e-4
    step_run: int = 4
    change_probability: float = 1e-7
    motion_probability: float = 1e-3
    suspect_false_per_day: float = 1.0
    confirm_false_per_year: float = 0.1
    min_turn_confirm: float = 0.125
    max_misfit: float = 0.25
    growth_confidence: float = 0.99
    limit_circle_tol: float = 0.1
    amplitude_limit_um_pp: float | None = None
    limit_warning_s: float = 8 * 3600.0
    forecast_horizon_s: float = 30 * 86400.0
    forecast_draws: int = 200
    refit_growth: float = 1.25
    q_lambda: float = 0.0
    q_centre_um: float = 0.0
    probes: tuple | None = None
    seed: int = 0

    def __post_init__(self):
        def need(name, ok, bound):
            if not ok:
                raise TrackerError(f"TrackerConfig: {name}={getattr(self, name)!r} must be {bound}")

        need("min_period_s", self.min_period_s > 0, "> 0 s")
        need("max_period_s", self.max_period_s > self.min_period_s, "> min_period_s")
        need("bin_s", self.bin_s is None or 0 < self.bin_s <= self.min_period_s / 8, "> 0 and <= min_period_s / 8")
        need("max_window_s", self.max_window_s is None or self.max_window_s > 0, "> 0 s")
        need("window_turns", self.window_turns >= 1.0, ">= 1")
        need("noise_um", self.noise_um is None or self.noise_um > 0, "> 0 um or None")
        need("noise_floor_um_pp", self.noise_floor_um_pp >= 0, ">= 0")
        need("phase_noise_floor_deg", self.phase_noise_floor_deg >= 0, ">= 0")
        need("speed_tol_frac", self.speed_tol_frac >= 0, ">= 0")
        need("speed_tol_rpm", self.speed_tol_rpm >= 0, ">= 0")
        for name in ("gate_probability", "change_probability", "motion_probability"):
            need(name, 0 < getattr(self, name) < 0.5, "in (0, 0.5)")
        need("step_run", isinstance(self.step_run, int) and self.step_run >= 2, "an integer >= 2")
        need("suspect_false_per_day", self.suspect_false_per_day > 0, "> 0")
        need("confirm_false_per_year", self.confirm_false_per_year > 0, "> 0")
        need("min_turn_confirm", 0 <= self.min_turn_confirm <= 1, "in [0, 1]")
        need("max_misfit", self.max_misfit > 0, "> 0")
        need("growth_confidence", 0.5 < self.growth_confidence < 1, "in (0.5, 1)")
        need("limit_circle_tol", self.limit_circle_tol > 0, "> 0")
        need("amplitude_limit_um_pp", self.amplitude_limit_um_pp is None or self.amplitude_limit_um_pp > 0,
             "> 0 um pp or None")
        need("forecast_draws", isinstance(self.forecast_draws, int) and self.forecast_draws >= 10, "an integer >= 10")
        need("refit_growth", 1.01 <= self.refit_growth <= 4, "in [1.01, 4]")
        need("q_lambda", self.q_lambda >= 0, ">= 0")
        need("q_centre_um", self.q_centre_um >= 0, ">= 0")
        if self.probes is not None:
            object.__setattr__(self, "probes", tuple(str(p) for p in self.probes))
        if self.suspect_false_per_day / 86400.0 < self.confirm_false_per_year / (365.25 * 86400.0):
            raise TrackerError("TrackerConfig: suspect_false_per_day must allow more alarms than confirm_false_per_year")

    # ---- derived values
    @property
    def bin(self) -> float:
        return float(self.bin_s if self.bin_s is not None else self.min_period_s / 120.0)

    @property
    def window(self) -> float:
        return float(self.max_window_s if self.max_window_s is not None else 1.6 * self.max_period_s)

    @property
    def omega_max(self) -> float:
        """Largest |omega| searched: twice as fast as the shortest period, rad/s."""
        return 2.0 * (2 * math.pi / self.min_period_s)

    @property
    def alpha_max(self) -> float:
        """Largest decay rate -alpha, 1/s (also covers fast exponential drifts along a line)."""
        return self.omega_max

    @property
    def alpha_grow_max(self) -> float:
        """Largest growth rate alpha, 1/s: a factor 8 over the shortest period. Without this
        bound a fast growing spiral that starts far back in the window can mimic a steady
        vector that starts to move."""
        return math.log(8.0) / self.min_period_s

    @property
    def p_suspect(self) -> float:
        """Per-look false-alarm probability of ``rotation suspected``."""
        return self.suspect_false_per_day * self.bin / 86400.0

    @property
    def p_confirm(self) -> float:
        """Per-look false-alarm probability of ``spiral confirmed``."""
        return self.confirm_false_per_year * self.bin / (365.25 * 86400.0)

    @property
    def k_suspect(self) -> float:
        """|omega| / std(omega) for ``rotation suspected`` (two-sided normal quantile)."""
        return float(_norm.isf(self.p_suspect / 2))

    @property
    def k_confirm(self) -> float:
        return float(_norm.isf(self.p_confirm / 2))

    @property
    def gate(self) -> float:
        """chi2 (2 dof) gate of a sample: -2 ln(gate_probability)."""
        return -2.0 * math.log(self.gate_probability)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["probes"] = list(self.probes) if self.probes is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrackerConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise TrackerError(f"TrackerConfig: unknown keys {sorted(unknown)}")
        d = dict(d)
        if d.get("probes") is not None:
            d["probes"] = tuple(d["probes"])
        return cls(**d)


# =========================================================================== results


def _ro(a):
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _cx(a):
    return [[_num(float(np.real(x))), _num(float(np.imag(x)))] for x in a]


def _num(x):
    """A float for JSON: None for NaN and +-inf."""
    return float(x) if x is not None and math.isfinite(x) else None


@dataclass(frozen=True)
class Forecast:
    """When the 1x amplitude of a growing spiral reaches ``limit_um_pp``.

    Times are absolute (s since epoch); ``t_lo_s``, ``t_hi_s`` bound a 90 % interval
    (5 % and 95 % of the Monte Carlo draws from the estimate's covariance; inf beyond
    the horizon). ``p_within_horizon`` is the fraction of draws that reach the limit
    within ``horizon_s`` of ``t_from``.
    """

    limit_um_pp: float
    probe: str
    t_s: float
    t_lo_s: float
    t_hi_s: float
    p_within_horizon: float
    t_from: float
    horizon_s: float

    def to_dict(self) -> dict:
        return {"limit_um_pp": self.limit_um_pp, "probe": self.probe, "t_s": _num(self.t_s),
                "t_lo_s": _num(self.t_lo_s), "t_hi_s": _num(self.t_hi_s), "p_within_horizon": self.p_within_horizon,
                "t_from": self.t_from, "horizon_s": self.horizon_s}


@dataclass(frozen=True, eq=False)
class SpiralEstimate:
    """What the tracker knows at time ``t`` (a value; arrays are read-only).

    Complex standard deviations are sqrt(E|d|^2), um. Values that are not estimated
    (a steady vector has no rotation rate) are NaN, with an infinite std.

    Attributes
    ----------
    t : float
        Time of the estimate (last bin), s since epoch.
    state : str
        One of :data:`STATES`.
    direction : str
        "forward" (omega > 0, phase lag decreasing), "backward" or "none".
    direction_probability : float
        Probability that the sign of omega is right, Phi(z_omega) (NaN when not estimated).
    omega_rad_s, omega_std : float
        Rotation rate of the 1x vector, rad/s.
    period_s : float
        2 pi / |omega|, s; ``period_interval_s`` its 95 % interval.
    alpha_per_s, alpha_std : float
        Growth rate, 1/s; ``growth_per_turn`` = exp(2 pi alpha / |omega|).
    growth : str
        "growing", "decaying", "limit circle", "undetermined" or "none".
    probes : tuple of str
    position_um : ndarray complex (n,)
        Filtered 1x vector z_j(t).
    centre_um, centre_std_um : ndarray
        c_j.
    rotating_um, rotating_std_um : ndarray
        Rotating part now, r_j(t) = z_j(t) - c_j.
    b_um, b_std_um : ndarray
        Rotating part at t0 (the onset): b_j = r_j(t) exp(-lambda (t - t0)).
    t0 : float
        Onset of the current regime (fitted), s.
    turned_rad : float
        |omega| (t - t0).
    z_omega : float
        |omega| / std(omega), the rotation test statistic.
    rotating_chi2 : float
        sum_j |r_j|^2 / var(r_j), the significance of the rotating part.
    misfit_ratio : float
        Slow misfit of the last refit over the rotating power.
    noise_um : ndarray (n,)
        Noise per probe (complex std), um.
    segment : int
        Steady-speed segment id (0, 1, ...); ``speed_rpm`` its speed.
    n_samples, n_outliers, n_rejected : int
        In the segment (samples tracked, gated out, refused as invalid or not "good").
    forecast : Forecast or None
    """

    t: float
    state: str
    direction: str
    direction_probability: float
    omega_rad_s: float
    omega_std: float
    period_s: float
    period_interval_s: tuple
    alpha_per_s: float
    alpha_std: float
    growth_per_turn: float
    growth: str
    probes: tuple
    position_um: np.ndarray
    centre_um: np.ndarray
    centre_std_um: np.ndarray
    rotating_um: np.ndarray
    rotating_std_um: np.ndarray
    b_um: np.ndarray
    b_std_um: np.ndarray
    t0: float
    turned_rad: float
    z_omega: float
    rotating_chi2: float
    misfit_ratio: float
    noise_um: np.ndarray
    segment: int
    speed_rpm: float
    n_samples: int
    n_outliers: int
    n_rejected: int
    forecast: Forecast | None = None

    @property
    def omega_interval(self) -> tuple:
        """95 % interval of omega, rad/s."""
        return (self.omega_rad_s - 1.96 * self.omega_std, self.omega_rad_s + 1.96 * self.omega_std)

    def to_dict(self) -> dict:
        return {
            "t": self.t, "state": self.state, "direction": self.direction,
            "direction_probability": _num(self.direction_probability), "omega_rad_s": _num(self.omega_rad_s),
            "omega_std": _num(self.omega_std), "period_s": _num(self.period_s),
            "period_interval_s": [_num(x) for x in self.period_interval_s], "alpha_per_s": _num(self.alpha_per_s),
            "alpha_std": _num(self.alpha_std), "growth_per_turn": _num(self.growth_per_turn), "growth": self.growth,
            "probes": list(self.probes), "position_um": _cx(self.position_um), "centre_um": _cx(self.centre_um),
            "centre_std_um": [_num(x) for x in self.centre_std_um], "rotating_um": _cx(self.rotating_um),
            "rotating_std_um": [_num(x) for x in self.rotating_std_um], "b_um": _cx(self.b_um),
            "b_std_um": [_num(x) for x in self.b_std_um], "t0": self.t0, "turned_rad": _num(self.turned_rad),
            "z_omega": _num(self.z_omega), "rotating_chi2": _num(self.rotating_chi2),
            "misfit_ratio": _num(self.misfit_ratio), "noise_um": [_num(x) for x in self.noise_um],
            "segment": self.segment, "speed_rpm": self.speed_rpm, "n_samples": self.n_samples,
            "n_outliers": self.n_outliers, "n_rejected": self.n_rejected,
            "forecast": self.forecast.to_dict() if self.forecast is not None else None,
        }


@dataclass(frozen=True, eq=False)
class Alarm:
    """A state change or event: ``kind`` in :data:`ALARM_KINDS`, ``state`` after it."""

    t: float
    kind: str
    state: str
    probes: tuple
    reason: str
    estimate: SpiralEstimate | None = None

    def to_dict(self) -> dict:
        return {"t": self.t, "kind": self.kind, "state": self.state, "probes": list(self.probes),
                "reason": self.reason, "estimate": self.estimate.to_dict() if self.estimate is not None else None}


# =========================================================================== filter mathematics


def _phi1(lam, tau):
    """Scalar phi(lambda, tau) = (e^(lambda tau) - 1) / lambda (pure Python, hot path)."""
    x = lam * tau
    if abs(x) < 1e-4:
        return tau * (1 + x * (0.5 + x * (1 / 6 + x / 24)))
    return (cmath.exp(x) - 1) / lam


def _dphi1(lam, tau):
    """Scalar d phi / d lambda = tau^2 (x e^x - e^x + 1) / x^2, x = lambda tau."""
    x = lam * tau
    if abs(x) < 0.02:
        return tau * tau * (0.5 + x * (1 / 3 + x * (1 / 8 + x * (1 / 30 + x * (1 / 144 + x / 840)))))
    return tau * tau * (cmath.exp(x) * (x - 1) + 1) / (x * x)


def _cm(w):
    """2 x 2 real matrix of multiplication by the complex number w."""
    return np.array([[w.real, -w.imag], [w.imag, w.real]])


def transition(x, dt, n):
    """f(x): the exact state transition over dt (p <- p + phi v, v <- e^(lambda dt) v)."""
    lam = complex(x[-2], x[-1])
    E = cmath.exp(lam * dt)
    F1 = _phi1(lam, dt)
    s = x[: 4 * n].reshape(n, 4)
    p = s[:, 0] + 1j * s[:, 1]
    v = s[:, 2] + 1j * s[:, 3]
    p = p + F1 * v  # p(t + dt) = p + phi(lambda, dt) v
    v = E * v  # v(t + dt) = exp(lambda dt) v
    out = np.empty_like(x)
    out[: 4 * n] = np.column_stack([p.real, p.imag, v.real, v.imag]).ravel()
    out[-2:] = x[-2:]
    return out


def transition_jacobian(x, dt, n):
    """F = df/dx at x (real (4n+2) x (4n+2))."""
    lam = complex(x[-2], x[-1])
    E = cmath.exp(lam * dt)
    F1 = _phi1(lam, dt)
    F2 = _dphi1(lam, dt)  # d phi / d lambda
    m = 4 * n + 2
    F = np.eye(m)
    A1, A2 = _cm(F1), _cm(E)
    s = x[: 4 * n].reshape(n, 4)
    v = s[:, 2] + 1j * s[:, 3]
    dp = v * F2  # d p(t+dt) / d lambda
    dv = v * dt * E  # d v(t+dt) / d lambda
    for j in range(n):
        k = 4 * j
        F[k : k + 2, k + 2 : k + 4] = A1
        F[k + 2 : k + 4, k + 2 : k + 4] = A2
        F[k : k + 2, m - 2] = dp[j].real, dp[j].imag  # d/d alpha
        F[k : k + 2, m - 1] = -dp[j].imag, dp[j].real  # d/d omega = i d/d alpha
        F[k + 2 : k + 4, m - 2] = dv[j].real, dv[j].imag
        F[k + 2 : k + 4, m - 1] = -dv[j].imag, dv[j].real
    return F


def residual(z, h):
    """Innovation z - h(x). The state and measurements are Cartesian (Re, Im) phasor
    components, so no phase wrap arises; this is the one place it would be handled."""
    return z - h


def _real_cov(C):
    """Real covariance of (Re u_1, Im u_1, ...) for a proper complex vector u with
    E[du du^H] = C (and E[du du^T] = 0)."""
    m = C.shape[0]
    R = np.empty((2 * m, 2 * m))
    R[0::2, 0::2] = C.real / 2
    R[1::2, 1::2] = C.real / 2
    R[0::2, 1::2] = -C.imag / 2
    R[1::2, 0::2] = C.imag / 2
    return R


def _complex_cov(P, ia, ib):
    """E[du_a conj(du_b)] of two complex state components whose real parts sit at ia, ib."""
    return complex(P[ia, ib] + P[ia + 1, ib + 1], P[ia + 1, ib] - P[ia, ib + 1])


def _psd(P):
    """Symmetric positive semi-definite part of P (eigenvalues clipped at 0): a covariance
    assembled from a fit with an ill-conditioned Fisher matrix may lose a little of it."""
    P = 0.5 * (P + P.T)
    d = np.diag(P)
    if np.all(d >= 0):
        try:
            np.linalg.cholesky(P + np.eye(P.shape[0]) * (1e-12 * max(d.max(), 1e-300)))
            return P
        except np.linalg.LinAlgError:
            pass
    w, V = np.linalg.eigh(P)
    return (V * np.clip(w, 0.0, None)) @ V.T


class SpiralEKF(ExtendedKalmanFilter):
    """filterpy EKF with the exact spiral transition (:func:`transition`) as f(x)."""

    def __init__(self, n_probes: int):
        super().__init__(dim_x=4 * n_probes + 2, dim_z=2 * n_probes)
        self.n = n_probes
        self.dt = 0.0

    def predict_x(self, u=0):
        self.x = transition(self.x, self.dt, self.n)  # x = f(x, dt)

    def step(self, dt, Q):
        """Predict over dt: F at the prior x, then x = f(x), P = F P F^T + Q (filterpy)."""
        self.F = transition_jacobian(self.x, dt, self.n)
        self.dt = dt
        self.Q = Q
        self.predict()


def _hx(x, probes, deltas):
    """h(x): bin means z_j at t_b + delta_j, z_j = p_j + phi(lambda, delta_j) v_j."""
    lam = complex(x[-2], x[-1])
    out = np.empty(2 * len(probes))
    for i, (j, dl) in enumerate(zip(probes, deltas)):
        k = 4 * j
        p = complex(x[k], x[k + 1])
        v = complex(x[k + 2], x[k + 3])
        z = p + _phi1(lam, dl) * v if dl else p
        out[2 * i], out[2 * i + 1] = z.real, z.imag
    return out


def _H(x, probes, deltas):
    """H = dh/dx."""
    lam = complex(x[-2], x[-1])
    m = x.size
    H = np.zeros((2 * len(probes), m))
    for i, (j, dl) in enumerate(zip(probes, deltas)):
        k = 4 * j
        H[2 * i, k] = H[2 * i + 1, k + 1] = 1.0
        if dl:
            f = _phi1(lam, dl)
            H[2 * i : 2 * i + 2, k + 2 : k + 4] = _cm(f)
            d = complex(x[k + 2], x[k + 3]) * _dphi1(lam, dl)
            H[2 * i : 2 * i + 2, m - 2] = d.real, d.imag
            H[2 * i : 2 * i + 2, m - 1] = -d.imag, d.real
    return H


# =========================================================================== the tracker


def _new_regime(t_start, fresh=True):
    return {
        "t_start": float(t_start),  # first bin time of the regime
        "moving": False,  # a refit found motion
        "onset": float(t_start),  # fitted onset (start of motion), s
        "lam": None,  # [re, im] of the last refit
        "rows_at_refit": 0,  # rows in the window at the last refit
        "search": True,  # next moving refit profiles the onset widely
        "hints": [],  # candidate onset times (departures, events)
        "misfit": 0.0,
        "adequate": False,
        "fresh": bool(fresh),
        "limit_alarm": False,
        "refit_bin": -1,  # bin count of the last refit
        "z_lr": 0.0,  # signed-root likelihood ratio of omega != 0 (last refit)
        "lam0": None,  # lambda of the omega = 0 fit
        "onset0": None,
        "onset_h": None,  # step of the onset refinement (H1, H0)
        "onset0_h": None,
        "post_at_refit": 0,  # rows since the onset at the last refit
        "sign": 0,  # direction of omega at the last moving refit, and at the one before
        "prev_sign": 0,
        "misfit_um2": [],  # slow misfit power per probe of the last refit (widens the gate)
        "dep_hold": -1,
    }


class SpiralTracker:
    """Streaming spiral tracker for the probes of one machine section.

    ``update(sample)`` consumes one :class:`monitor.io.records.Sample` and returns the
    current :class:`SpiralEstimate` (also :attr:`estimate`); alarms accumulate in
    :attr:`alarms` (:meth:`pop_alarms` hands them over). ``predict(t)`` advances time
    without data (an explicit dropout). ``event(e)`` passes a machine event (brushes in or
    out, a load change) whose time becomes a candidate onset. ``to_dict``/``from_dict``
    checkpoint the whole state exactly (JSON-serialisable), ``clone`` copies it,
    ``reset`` forgets everything but the configuration.
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        if not isinstance(self.config, TrackerConfig):
            raise TrackerError(f"config must be a TrackerConfig, not {type(self.config).__name__}")
        self._thr_cache = {}
        self._bin_s = self.config.bin  # derived values used in the hot path
        self._gate = self.config.gate
        self.reset()

    # ------------------------------------------------------------------ lifecycle

    def reset(self):
        """Forget all data (keeps the configuration)."""
        self._probes = []  # names, in state order
        self._pidx = {}
        self._noise = []  # per probe: dict(ring, pos, n, sigma2, last=[(t, z), (t, z)], stale)
        self._pool_s2 = None  # noise variance pooled over the probes (while they have few values)
        self._alarms = []
        self._segments = []
        self._counts = {"samples": 0, "outliers": 0, "rejected": {}, "steps": 0, "segments": 0, "refits": 0,
                        "departures": 0}
        self._events = []
        self._t_last = None
        self._seg = None
        self._start_segment_state()
        self._version = 0
        self._est_cache = None
        self._fit_cache = None  # (fit, T, Z, W) of the last moving refit; transient, used within one bin

    def _start_segment_state(self):
        n = len(self._probes)
        self._bin = None  # open bin: {"t0": start, "cells": {j: [n, sum_t, sum_re, sum_im]}}
        self._rows_t = []  # bin mean time per row
        self._rows_start = []  # bin start per row
        self._cells = []  # per row: dict j -> [n, t_mean, re, im]
        self._ekf = None
        self._in_ekf = [False] * n
        self._t_x = None
        self._frozen = True
        self._reg = None
        self._state = STEADY
        self._direction = "none"
        self._suspect_dir = 0
        self._confirmed_period = None
        self._dep = self._new_detector()
        self._pending = [[] for _ in range(n)]  # gated samples (t, z) per probe
        self._pending_step = None  # {"t": t_first, "probes": [...]} awaiting the other probes
        self._last_seen = [None] * n
        self._last_good = [None] * n  # last sample that passed the gate, per probe
        self._lost = [False] * n  # probe silent while others report (dropped from the filter)
        self._dt_typ = None  # typical time between bins (EWMA), s
        self._forced_departure = None  # a run of outliers that is a continuous departure (time)
        self._gate_cache = [None] * n
        self._nbins = 0
        self._forecast = None
        self._seg_counts = {"samples": 0, "outliers": 0, "rejected": 0}
        self._snap = dict(self._seg_counts)  # counts at the last state change (in the estimate)

    def _touch(self):
        """The state changed: the next estimate is rebuilt, with the counts as of now."""
        self._version += 1
        self._snap = dict(self._seg_counts)

    def clone(self) -> "SpiralTracker":
        """An independent copy (same state, same future)."""
        return SpiralTracker.from_dict(self.to_dict())

    # ------------------------------------------------------------------ public queries

    @property
    def alarms(self) -> tuple:
        return tuple(self._alarms)

    def pop_alarms(self) -> list:
        """The alarms raised since the last call (and forget them)."""
        out, self._alarms = self._alarms, []
        return out

    @property
    def segments(self) -> tuple:
        """Final estimate of each finished steady-speed segment."""
        return tuple(self._segments)

    @property
    def counters(self) -> dict:
        """Totals: samples, outliers, rejected (by reason), steps, segments, refits, departures."""
        c = copy.deepcopy(self._counts)
        c["outliers_by_probe"] = {p: int(self._noise[i]["outliers"]) for i, p in enumerate(self._probes)}
        return c

    @property
    def probes(self) -> tuple:
        return tuple(self._probes)

    @property
    def estimate(self) -> SpiralEstimate | None:
        """The current estimate (None before the first bin of a segment closes)."""
        if self._est_cache is not None and self._est_cache[0] == self._version:
            return self._est_cache[1]
        est = self._build_estimate()
        self._est_cache = (self._version, est)
        return est

    # ------------------------------------------------------------------ input

    def _reject(self, reason):
        r = self._counts["rejected"]
        r[reason] = r.get(reason, 0) + 1
        self._seg_counts["rejected"] += 1
        return self.estimate

    def update(self, sample) -> SpiralEstimate | None:
        """Consume one sample; return the current estimate."""
        cfg = self.config
        t = sample.t
        if sample.quality != "good":
            return self._reject(f"quality {sample.quality}")
        A, ph = sample.amplitude_um_pp, sample.phase_lag_deg
        if not (math.isfinite(t) and math.isfinite(A) and math.isfinite(ph) and math.isfinite(sample.speed_rpm)):
            return self._reject("nan")
        if A < 0:
            return self._reject("negative amplitude")
        if self._t_last is not None and t < self._t_last - 1e-6:
            return self._reject("time backwards")
        name = sample.probe
        j = self._pidx.get(name)
        if j is None:
            if cfg.probes is not None and name not in cfg.probes:
                return self._reject("unknown probe")
            j = self._add_probe(name)
        # ---- speed segment
        spd = sample.speed_rpm
        if self._seg is None or abs(spd - self._seg["speed_rpm"]) > max(cfg.speed_tol_frac * abs(self._seg["speed_rpm"]),
                                                                        cfg.speed_tol_rpm):
            self._new_segment(t, spd, name)
        t_prev = self._t_last
        self._t_last = t
        ang = math.radians(ph)
        z = complex(0.5 * A * math.cos(ang), -0.5 * A * math.sin(ang))  # z = (A/2) exp(-i phi)
        if self._ekf is not None and t_prev is not None and t - t_prev > self._gap_threshold():
            self._gap_restart(t_prev, t)
        # ---- bins
        b = self._bin
        if b is not None and t >= b["t0"] + self._bin_s:
            self._close_bin()
            b = None
        if b is None:
            b = self._bin = {"t0": t, "cells": {}}
        self._seg_counts["samples"] += 1
        self._counts["samples"] += 1
        self._last_seen[j] = t
        if self._lost[j]:
            self._probe_back(j, t)
        # ---- gate
        if self._in_ekf[j]:
            d2 = self._gate_d2(j, t, z)
            if d2 > self._gate:
                self._outlier(j, t, z)
                return self.estimate
            self._last_good[j] = t
            if self._pending[j]:
                self._drop_pending(j)
            if self._pending_step is not None:
                self._pending_step_seen(j, t)
        self._noise_update(j, t, z)
        c = b["cells"].get(j)
        if c is None:
            b["cells"][j] = [1, t, z.real, z.imag]
        else:
            c[0] += 1
            c[1] += t
            c[2] += z.real
            c[3] += z.imag
        return self.estimate

    def predict(self, t) -> SpiralEstimate | None:
        """Advance to time t without data (explicit dropout: predict only)."""
        if self._bin is not None and t >= self._bin["t0"]:
            self._close_bin()
        if self._ekf is not None and t > self._t_x:
            self._ekf_predict(t)
            self._update_gates()
            self._touch()
        self._t_last = t if self._t_last is None else max(self._t_last, t)
        return self.estimate

    def event(self, event):
        """A machine event (:class:`monitor.io.records.Event`): its time becomes a candidate onset
        of the current regime (brushes in or out, load, heat ratio, field current)."""
        self._events.append({"t": float(event.t), "kind": str(event.kind)})
        if len(self._events) > 1000:
            self._events = self._events[-1000:]
        if self._reg is not None and event.kind in ("brushes_in", "brushes_out", "load", "heat_ratio", "field_current"):
            self._reg["hints"].append(float(event.t))
            self._reg["search"] = True

    # ------------------------------------------------------------------ probes, segments

    def _add_probe(self, name):
        j = len(self._probes)
        self._probes.append(name)
        self._pidx[name] = j
        self._noise.append({"ring": [], "pos": 0, "n": 0, "sigma2": None, "last": [], "new": 0, "outliers": 0})
        self._in_ekf.append(False)
        self._pending.append([])
        self._last_seen.append(None)
        self._last_good.append(None)
        self._lost.append(False)
        self._gate_cache.append(None)
        return j

    def _new_segment(self, t, speed, probe):
        if self._seg is not None:
            if self._bin is not None:
                self._close_bin()
            est = self.estimate
            if est is not None:
                self._segments.append(est)
                if len(self._segments) > 1000:
                    self._segments = self._segments[-1000:]
            old = self._seg["speed_rpm"]
            sid = self._seg["id"] + 1
        else:
            old, sid = None, 0
        self._seg = {"id": sid, "speed_rpm": float(speed), "t_start": float(t)}
        self._counts["segments"] += 1
        self._start_segment_state()
        self._touch()
        if old is not None:
            self._alarm(t, "segment", (probe,), f"speed {old:.0f} -> {speed:.0f} rpm: new steady-speed segment "
                                                f"{sid}, tracking restarts")

    # ------------------------------------------------------------------ noise

    def _sigma2(self, j):
        """Complex noise variance of probe j, um^2 (estimate or configured, with the floor)."""
        cfg = self.config
        nz = self._noise[j]
        if cfg.noise_um is not None:
            s2 = cfg.noise_um**2
        else:
            s2 = nz["sigma2"]
            pool = self._pool_s2
            if pool is not None and nz["n"] < 32:
                # few values of its own: shrink towards the pooled estimate of all probes
                s2 = pool if s2 is None else (nz["n"] * s2 + 16 * pool) / (nz["n"] + 16)
            if s2 is None:
                s2 = 1.0  # no estimate yet: 1 um (detection waits for the estimate, see _noise_ready)
        amp = abs(self._pos(j)) if self._in_ekf[j] else 0.0
        floor = (0.5 * cfg.noise_floor_um_pp) ** 2 + (amp * math.radians(cfg.phase_noise_floor_deg)) ** 2
        return max(s2, floor, 1e-12)

    def _noise_ready(self):
        if self.config.noise_um is not None:
            return True
        ns = [self._noise[j]["n"] for j in range(len(self._probes)) if self._in_ekf[j]]
        return bool(ns) and sum(ns) >= 16 and min(ns) >= 3

    def _noise_update(self, j, t, z):
        nz = self._noise[j]
        last = nz["last"]
        if len(last) == 2:
            (t0, z0), (t1, z1) = last
            h1, h2 = t1 - t0, t - t1
            if h1 > 0 and h2 > 0 and (t - t0) <= self.config.min_period_s / 8:
                a = h2 / (h1 + h2)
                e = z1 - (a * z0 + (1 - a) * z)
                u = (e.real * e.real + e.imag * e.imag) / (1 + a * a + (1 - a) * (1 - a))
                ring = nz["ring"]
                if len(ring) < 255:
                    ring.append(u)
                else:
                    ring[nz["pos"]] = u
                    nz["pos"] = (nz["pos"] + 1) % 255
                nz["n"] += 1
                nz["new"] += 1
                early = nz["n"] < 32
                if nz["new"] >= 32 or early:
                    nz["sigma2"] = float(np.median(ring)) / math.log(2.0)
                    nz["new"] = 0
                if early:  # pooled estimate over the probes, while some have few values
                    allv = [u for n2 in self._noise for u in n2["ring"]]
                    self._pool_s2 = float(np.median(allv)) / math.log(2.0)
            last.pop(0)
        last.append((t, z))

    # ------------------------------------------------------------------ gating and steps

    def _pos(self, j):
        x = self._ekf.x
        return complex(x[4 * j], x[4 * j + 1])

    def _update_gates(self):
        """Cache, per probe in the filter, the prediction and the inverse innovation covariance."""
        x, P = self._ekf.x, self._ekf.P
        lam = complex(x[-2], x[-1])
        for j in range(len(self._probes)):
            if not self._in_ekf[j]:
                continue
            k = 4 * j
            mis = self._reg["misfit_um2"][j] if self._reg is not None and j < len(self._reg["misfit_um2"]) else 0.0
            s2 = (self._sigma2(j) + mis) / 2  # noise, and the slow misfit of the model (last refit)
            a, b, d = P[k, k] + s2, P[k, k + 1], P[k + 1, k + 1] + s2
            self._gate_cache[j] = (complex(x[k], x[k + 1]), complex(x[k + 2], x[k + 3]), lam, a, b, d,
                                   0.5 * (P[k + 2, k + 2] + P[k + 3, k + 3]))

    def _gate_d2(self, j, t, z):
        """Mahalanobis distance^2 (2 dof) of a sample from the prediction of its probe."""
        p, v, lam, a, b, d, pvv = self._gate_cache[j]
        tau = t - self._t_x
        if tau > 8 * self._bin_s:
            return self._gate_d2_full(j, tau, z)
        if tau:
            p = p + _phi1(lam, tau) * v
            g = pvv * tau * tau  # growth of the position variance with the velocity's
            a, d = a + g, d + g
        yr, yi = z.real - p.real, z.imag - p.imag
        return (d * yr * yr - 2 * b * yr * yi + a * yi * yi) / (a * d - b * b)

    def _gate_d2_full(self, j, tau, z):
        """d2 with the covariance propagated over a long gap (J P J^T)."""
        x, P = self._ekf.x, self._ekf.P
        H = _H(x, [j], [tau])
        mis = self._reg["misfit_um2"][j] if j < len(self._reg["misfit_um2"]) else 0.0
        S = H @ P @ H.T + np.eye(2) * ((self._sigma2(j) + mis) / 2)
        y = z - complex(*_hx(x, [j], [tau]))
        yv = np.array([y.real, y.imag])
        return float(yv @ np.linalg.solve(S, yv))

    def _outlier(self, j, t, z):
        nz = self._noise[j]
        nz["outliers"] += 1
        self._counts["outliers"] += 1
        self._seg_counts["outliers"] += 1
        pend = self._pending[j]
        pend.append((t, z))
        run = self.config.step_run
        if len(pend) < run:
            return
        if self._reg is not None and self._reg["moving"] and all(
                len(self._pending[k]) >= run or self._last_good[k] is None or self._last_good[k] <= pend[0][0]
                for k in self._active_probes(t)):
            # the vector moves and the model has lost it (a young fit, a changed spiral): the run
            # is data, and the regime is refitted with it (a jump becomes a new regime there)
            self._depart_with_pending(pend[0][0])
            return
        # consistent run: a straight line through the run explains it within the gate
        ts = np.array([p[0] for p in pend])
        zs = np.array([p[1] for p in pend])
        tm = ts.mean()
        A = np.column_stack([np.ones_like(ts), ts - tm])
        coef = np.linalg.lstsq(A, zs, rcond=None)[0]
        r = zs - A @ coef
        s2 = self._sigma2(j)
        if np.max(np.abs(r) ** 2) * 2 / s2 > self._gate:
            pend.pop(0)  # not a step: the oldest was a plain outlier
            return
        # a departure (the run itself moves: the vector left continuously) or a step (the run
        # sits at a new level, its spread is noise)?
        q = float(np.sum(np.abs(zs - zs.mean()) ** 2)) / s2
        moves = gammaincc(ts.size - 1, q) < self.config.motion_probability
        # the jump: the run's mean against the prediction there, in units of the gate radius
        p, v, lam = self._gate_cache[j][:3]
        jump = abs(zs.mean() - (p + _phi1(lam, tm - self._t_x) * v)) / math.sqrt(self._gate * s2 / 2)
        if moves or jump < 3.0 or self._forced_departure is not None:
            # the vector left the model continuously, or by too little to call it a step: the
            # run is data; the refit decides (a small step is a fast exponential approach)
            self._depart_with_pending(ts[0])
            return
        # a step: of this probe alone (an offset, a re-gapped probe) when the others still follow
        # the model, of the vector otherwise (resolved in _resolve_step)
        self._step_candidate(j)

    def _depart_with_pending(self, t_first):
        """The vector left the model continuously: every probe's run of gated samples is data
        (a step under way is part of the same departure), and the next bin handles the departure."""
        self._forced_departure = t_first if self._forced_departure is None else min(self._forced_departure, t_first)
        self._pending_step = None
        for k in range(len(self._pending)):
            if self._pending[k]:
                self._pending_to_bin(k)

    def _drop_pending(self, j):
        self._pending[j] = []

    def _active_probes(self, t):
        """Probes seen within the last 4 bins or 4 of their own sample intervals."""
        win = 8 * self._bin_s
        return [k for k in range(len(self._probes)) if self._in_ekf[k] and self._last_seen[k] is not None
                and t - self._last_seen[k] <= win]

    def _step_candidate(self, j):
        t_first = self._pending[j][0][0]
        ps = self._pending_step
        if ps is None:
            ps = self._pending_step = {"t": t_first, "stepped": [], "clean": []}
        if j not in ps["stepped"]:
            ps["stepped"].append(j)
        ps["t"] = min(ps["t"], t_first)
        self._resolve_step()

    def _pending_step_seen(self, j, t):
        ps = self._pending_step
        if j not in ps["stepped"] and j not in ps["clean"] and t > ps["t"]:
            ps["clean"].append(j)
            self._resolve_step()

    def _resolve_step(self):
        ps = self._pending_step
        t = self._t_last
        active = self._active_probes(t)
        undecided = [k for k in active if k not in ps["stepped"] and k not in ps["clean"]]
        if undecided and t - ps["t"] < 8 * self._bin_s:
            return
        self._pending_step = None
        stepped = ps["stepped"]
        names = tuple(self._probes[k] for k in stepped)
        self._counts["steps"] += 1
        if ps["clean"]:
            # a subset of probes stepped: re-initialise their positions, keep the regime
            for k in stepped:
                self._reinit_probe(k)
            self._alarm(t, "step", names, f"step on {', '.join(names)} at t={ps['t']:.0f} s: new centre for "
                                          f"{'this probe' if len(names) == 1 else 'these probes'}")
        else:
            self._regime_step(ps["t"], stepped)
            self._alarm(t, "step", names, f"step at t={ps['t']:.0f} s on all probes: new regime (vector moved "
                                          "abruptly, not a rotation)")

    def _pending_to_bin(self, k):
        """Move probe k's pending (gated) samples into the open bin as data."""
        b = self._bin
        for (t, z) in self._pending[k]:
            c = b["cells"].get(k)
            if c is None:
                b["cells"][k] = [1, t, z.real, z.imag]
            else:
                c[0] += 1
                c[1] += t
                c[2] += z.real
                c[3] += z.imag
            self._noise_update(k, t, z)
            self._noise[k]["outliers"] -= 1
            self._counts["outliers"] -= 1
            self._seg_counts["outliers"] -= 1
        self._pending[k] = []

    def _reinit_probe(self, k):
        """New centre for probe k: drop its past cells, reset its position in the filter."""
        t_first = self._pending[k][0][0] if self._pending[k] else self._t_last
        for cells in self._cells:
            cells.pop(k, None)
        zs = [z for (_, z) in self._pending[k]]
        z0 = sum(zs) / len(zs) if zs else self._pos(k)
        x, P = self._ekf.x, self._ekf.P
        i = 4 * k
        P[i : i + 2, :] = 0.0
        P[:, i : i + 2] = 0.0
        P[i, i] = P[i + 1, i + 1] = 1e4
        x[i], x[i + 1] = z0.real, z0.imag
        self._pending_to_bin(k)
        self._update_gates()
        self._reg["rows_at_refit"] = 0  # refit at the next bin
        self._reg["hints"].append(t_first)

    def _regime_step(self, t_first, stepped):
        """All probes stepped at t_first: a fresh regime starts there; the gated samples are its data."""
        self._new_regime_at(t_first, reason="step")
        for k in stepped:
            zs = [z for (_, z) in self._pending[k]]
            if zs:
                z0 = sum(zs) / len(zs)
                i = 4 * k
                self._ekf.x[i], self._ekf.x[i + 1] = z0.real, z0.imag
                self._ekf.x[i + 2] = self._ekf.x[i + 3] = 0.0
            self._pending_to_bin(k)
        self._update_gates()

    # ------------------------------------------------------------------ bins and the filter

    def _close_bin(self):
        b = self._bin
        self._bin = None
        cells = b["cells"]
        if not cells:
            return
        rows = {}
        ntot, stot = 0, 0.0
        for j, (n, st, sr, si) in cells.items():
            rows[j] = [n, st / n, sr / n, si / n]
            ntot += n
            stot += st
        tb = stot / ntot
        if self._rows_t and tb <= self._rows_t[-1]:
            tb = self._rows_t[-1] + 1e-6  # rows stay ordered (re-inserted step samples may be older)
        if self._rows_t:
            d = tb - self._rows_t[-1]
            self._dt_typ = d if self._dt_typ is None else 0.95 * self._dt_typ + 0.05 * min(d, 10 * self._dt_typ)
        self._rows_t.append(tb)
        self._rows_start.append(b["t0"])
        self._cells.append(rows)
        self._nbins += 1
        if self._ekf is None:
            self._init_filter(tb, rows)
        else:
            new = [j for j in rows if not self._in_ekf[j]]
            if new:
                self._augment(new, rows)
            x = self._ekf.x
            dt = tb - self._t_x
            if not self._frozen and (abs(x[-2]) * dt > 2.0 or abs(x[-1]) * dt > 0.5 * math.pi):
                # a gap too long for one linearised step (e^(alpha dt) or a quarter turn):
                # the filter restarts from a refit of the regime's bins, this one included
                self._t_x = tb
                self._trim_window()
                if not self._refit("gap"):
                    self._new_regime_at(tb, reason="gap")
                self._after_bin(refitted=True)
                self._update_gates()
                self._touch()
                return
            self._ekf_predict(tb)
            try:
                self._ekf_update(tb, rows)
            except np.linalg.LinAlgError:
                # a singular innovation covariance (a degenerate restart): restart from a refit
                self._counts["filter_restarts"] = self._counts.get("filter_restarts", 0) + 1
                if not self._refit("singular"):
                    self._new_regime_at(tb, reason="singular")
        self._trim_window()
        self._after_bin()
        self._check_probes(tb)
        self._update_gates()
        self._touch()

    def _gap_threshold(self):
        """A gap without any sample longer than this restarts the regime: a rotation must be
        seen, not inferred across a gap (a spiral fit can turn inside it). An eighth of the
        period (of the shortest period while none is estimated), at least 5 typical sample
        intervals and 4 bins."""
        reg = self._reg
        per = self.config.min_period_s
        if reg is not None and reg["moving"] and reg["lam"] is not None and reg["lam"][1] != 0:
            per = min(max(per, 2 * math.pi / abs(reg["lam"][1])), self.config.max_period_s)
        return max(per / 8, 5 * (self._dt_typ or 0.0), 4 * self._bin_s)

    def _gap_restart(self, t_prev, t):
        """Fresh regime after a gap: the filter restarts from the first bin after it."""
        if self._bin is not None:
            self._close_bin()
        self._counts["gaps"] = self._counts.get("gaps", 0) + 1
        self._ekf = None
        self._in_ekf = [False] * len(self._probes)
        self._pending = [[] for _ in self._probes]
        self._pending_step = None
        self._forced_departure = None
        self._lost = [False] * len(self._probes)
        self._dep = self._new_detector()
        self._frozen = True
        self._touch()

    def _probe_timeout(self):
        return 0.5 * self.config.min_period_s

    def _check_probes(self, t):
        """A probe silent for half the shortest period while others report is dropped from
        the filter (its covariance would grow without bound); it re-enters when it returns."""
        tmo = self._probe_timeout()
        live = [k for k in range(len(self._probes)) if self._in_ekf[k] and self._last_seen[k] is not None
                and t - self._last_seen[k] <= tmo]
        if not live:
            return  # everything is silent: a gap, handled when data returns
        for k in range(len(self._probes)):
            if self._in_ekf[k] and k not in live:
                self._in_ekf[k] = False
                self._lost[k] = True
                i = 4 * k
                x, P = self._ekf.x, self._ekf.P
                P[i : i + 4, :] = 0.0
                P[:, i : i + 4] = 0.0
                P[i, i] = P[i + 1, i + 1] = 1e4
                P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
                x[i + 2] = x[i + 3] = 0.0
                self._pending[k] = []
                self._alarm(t, "probe", (self._probes[k],), f"probe {self._probes[k]} lost: no sample for "
                                                            f"{t - self._last_seen[k]:.0f} s, tracking goes on without it")

    def _probe_back(self, j, t):
        """A lost probe reports again: its old cells are dropped (it may come back with an
        offset), it re-enters the filter from its first bin."""
        self._lost[j] = False
        for cells in self._cells:
            cells.pop(j, None)
        self._alarm(t, "probe", (self._probes[j],), f"probe {self._probes[j]} back: re-initialised from its new samples")

    def _init_filter(self, tb, rows):
        n = len(self._probes)
        self._ekf = SpiralEKF(n)
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        for j in range(n):
            i = 4 * j
            if j in rows:
                _, _, re, im = rows[j]
                x[i], x[i + 1] = re, im
                P[i, i] = P[i + 1, i + 1] = self._sigma2(j) / (2 * rows[j][0])
                self._in_ekf[j] = True
            else:
                P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        self._ekf.x, self._ekf.P = x, P
        self._frozen = True
        self._t_x = tb
        self._reg = _new_regime(tb)
        self._reg["born"] = self._nbins

    def _v_prior(self):
        """Variance of a velocity component with no information: (1 um/s)^2."""
        return 1.0

    def _augment(self, new, rows):
        """Add probes seen for the first time (their p from this bin, v unknown)."""
        old = self._ekf
        n = len(self._probes)
        m_old = old.x.size
        n_old = (m_old - 2) // 4
        x = np.zeros(4 * n + 2)
        P = np.zeros((4 * n + 2, 4 * n + 2))
        x[: 4 * n_old] = old.x[: 4 * n_old]
        x[-2:] = old.x[-2:]
        idx = list(range(4 * n_old)) + [4 * n, 4 * n + 1]
        P[np.ix_(idx, idx)] = old.P
        for j in range(n_old, n):
            i = 4 * j
            P[i, i] = P[i + 1, i + 1] = 1e4
            P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
        ekf = SpiralEKF(n)
        ekf.x, ekf.P = x, P
        self._ekf = ekf
        while len(self._in_ekf) < n:
            self._in_ekf.append(False)
        for j in new:
            i = 4 * j
            _, _, re, im = rows[j]
            # the prediction of a new probe is its first bin (its p is otherwise unknown)
            x[i], x[i + 1] = re, im
            self._in_ekf[j] = True
        self._reg["rows_at_refit"] = 0

    def _Q(self, dt):
        """Process noise: the configured random walks, plus a random walk of the positions
        whose variance over a refit block equals the slow misfit of the last refit (a
        vector the model does not describe is followed instead of being gated out)."""
        cfg = self.config
        m = self._ekf.x.size
        Q = np.zeros((m, m))
        q = self._reg.get("q_walk") if self._reg is not None else None
        for j in range(self._ekf.n):
            qj = cfg.q_centre_um**2 + (q[j] if q and j < len(q) else 0.0)
            if qj > 0:
                Q[4 * j, 4 * j] = Q[4 * j + 1, 4 * j + 1] = qj * dt / 2
        if cfg.q_lambda > 0 and not self._frozen:
            Q[-2, -2] = Q[-1, -1] = cfg.q_lambda**2 * dt
        return Q

    def _ekf_predict(self, t):
        dt = t - self._t_x
        if dt > 0:
            self._ekf.step(dt, self._Q(dt))
            self._t_x = t

    def _ekf_update(self, tb, rows):
        ekf = self._ekf
        probes = sorted(rows)
        deltas = [rows[j][1] - tb for j in probes]
        z = np.empty(2 * len(probes))
        Rd = np.empty(2 * len(probes))
        for i, j in enumerate(probes):
            n, _, re, im = rows[j]
            z[2 * i], z[2 * i + 1] = re, im
            Rd[2 * i] = Rd[2 * i + 1] = self._sigma2(j) / (2 * n)  # R: sigma^2 / (2 n) per component
        ekf.update(z, _H, _hx, R=np.diag(Rd), args=(probes, deltas), hx_args=(probes, deltas), residual=residual)
        P = ekf.P
        ekf.P = 0.5 * (P + P.T)
        if not self._frozen:
            self._clip_lambda()
        # whitened innovations for the departure detector (prior y and S from filterpy)
        y, S = ekf.y, ekf.S
        e = {}
        for i, j in enumerate(probes):
            s11, s12, s22 = S[2 * i, 2 * i], S[2 * i, 2 * i + 1], S[2 * i + 1, 2 * i + 1]
            l11 = math.sqrt(max(s11, 1e-300))
            l21 = s12 / l11
            l22 = math.sqrt(max(s22 - l21 * l21, 1e-300))
            e1 = y[2 * i] / l11
            e[j] = complex(e1, (y[2 * i + 1] - l21 * e1) / l22)
        self._detector_push(e)

    def _clip_lambda(self):
        x = self._ekf.x
        cfg = self.config
        x[-2] = min(max(x[-2], -cfg.alpha_max), cfg.alpha_grow_max)
        x[-1] = min(max(x[-1], -cfg.omega_max), cfg.omega_max)

    def _trim_window(self):
        """Drop rows older than the window of the current regime."""
        w = self._window_s()
        t_cut = self._rows_t[-1] - w
        k = bisect.bisect_left(self._rows_t, t_cut)
        if k > 0:
            del self._rows_t[:k], self._rows_start[:k], self._cells[:k]
            if self._reg is not None and self._reg["t_start"] < self._rows_t[0]:
                self._reg["t_start"] = self._rows_t[0]
                self._reg["onset"] = max(self._reg["onset"], self._rows_t[0])

    def _window_s(self):
        cfg = self.config
        w = cfg.window
        if self._reg is not None and self._reg["moving"] and self._state != STEADY and self._reg["lam"] is not None:
            om = abs(self._reg["lam"][1])
            if om > 0:
                w = min(w, max(cfg.window_turns * 2 * math.pi / om, 8 * self._bin_s))
        return w

    # ------------------------------------------------------------------ departure detector

    _DEP_L = 1024

    def _new_detector(self):
        return {"rows": 0, "cum": [], "cnt": []}  # cumulative sums per row: {j: complex}, {j: count}

    def _detector_push(self, e):
        d = self._dep
        last_c = d["cum"][-1] if d["cum"] else {}
        last_n = d["cnt"][-1] if d["cnt"] else {}
        c = dict(last_c)
        n = dict(last_n)
        for j, v in e.items():
            c[j] = c.get(j, 0j) + v
            n[j] = n.get(j, 0) + 1
        d["cum"].append(c)
        d["cnt"].append(n)
        d["rows"] += 1
        if len(d["cum"]) > self._DEP_L + 1:
            del d["cum"][0], d["cnt"][0]

    def _chi2_thr(self, p, dof):
        key = (p, dof)
        v = self._thr_cache.get(key)
        if v is None:
            v = self._thr_cache[key] = float(_chi2.isf(p, dof))
        return v

    def _departure(self):
        """(True, t_change) when whitened innovations have a significant mean over a window."""
        d = self._dep
        L = len(d["cum"])
        if L < 5:
            return False, None
        c_now, n_now = d["cum"][-1], d["cnt"][-1]
        best, t_best = 0.0, None
        m = 4
        p = self.config.change_probability
        while m < L:
            c0, n0 = d["cum"][-1 - m], d["cnt"][-1 - m]
            T, k = 0.0, 0
            for j, cj in c_now.items():
                cnt = n_now[j] - n0.get(j, 0)
                if cnt > 0:
                    s = cj - c0.get(j, 0j)
                    T += (s.real * s.real + s.imag * s.imag) / cnt
                    k += 1
            if k:
                r = T / self._chi2_thr(p, 2 * k)
                if r > 1 and r > best:
                    best, t_best = r, self._rows_t[-m] if m <= len(self._rows_t) else self._rows_t[0]
            m *= 2
        return best > 1, t_best

    # ------------------------------------------------------------------ regimes and refits

    def _new_regime_at(self, t_start, reason):
        """A fresh regime from t_start: older rows are no longer fitted with the new one."""
        k = bisect.bisect_left(self._rows_t, t_start)
        tb = self._rows_t[k] if k < len(self._rows_t) else t_start
        self._reg = _new_regime(tb)
        self._reg["born"] = self._nbins
        self._reg["rows_at_refit"] = 0
        self._dep = self._new_detector()
        # the filter restarts from its current positions with unknown velocities
        x, P = self._ekf.x, self._ekf.P
        n = self._ekf.n
        for j in range(n):
            i = 4 * j
            pv = P[i : i + 2, i : i + 2].copy()
            P[i : i + 4, :] = 0.0
            P[:, i : i + 4] = 0.0
            P[i : i + 2, i : i + 2] = pv + np.eye(2) * self._sigma2(j)
            P[i + 2, i + 2] = P[i + 3, i + 3] = self._v_prior()
            x[i + 2] = x[i + 3] = 0.0
        P[-2:, :] = 0.0
        P[:, -2:] = 0.0
        P[-2, -2] = P[-1, -1] = _TINY_VAR
        x[-2:] = 0.0
        self._frozen = True

    def _window_arrays(self, t_from):
        """(T, Z, W, rows) of the rows from t_from on (W = n / sigma^2, 0 for empty cells)."""
        k0 = bisect.bisect_left(self._rows_t, t_from - 1e-9)
        rows = self._cells[k0:]
        n = len(self._probes)
        K = len(rows)
        T = np.zeros((K, n))
        Z = np.zeros((K, n), complex)
        N = np.zeros((K, n))
        for r, cells in enumerate(rows):
            for j, (cnt, tm, re, im) in cells.items():
                T[r, j] = tm
                Z[r, j] = complex(re, im)
                N[r, j] = cnt
        tb = np.asarray(self._rows_t[k0:])
        T = np.where(N > 0, T, tb[:, None])
        s2 = np.array([self._sigma2(j) for j in range(n)])
        return T, Z, N / s2[None, :], K

    def _refit_due(self):
        """Geometric schedule: refit when the rows since the onset (moving regime) or since the
        regime start (steady) have grown by ``refit_growth`` (a third of that while a rotation
        is suspected), and at least every tenth of the window."""
        reg = self._reg
        n_rows = len(self._rows_t)
        K = n_rows - bisect.bisect_left(self._rows_t, reg["t_start"] - 1e-9)
        if K < 6:
            return False
        if self._state == CONFIRMED and self._confirmed_period:
            # the end of a confirmed spiral becomes decidable when the regime has seen a quarter
            # of the period (the hysteresis in _detect): look then, not at the next geometric refit
            t_end = reg["t_start"] + 0.25 * self._confirmed_period
            if reg.get("refit_t", math.inf) < t_end <= self._rows_t[-1]:
                return True
        last = reg["rows_at_refit"]
        if last == 0 or K - last >= max(16, int(0.1 * self._window_s() / self._bin_s)):
            return True
        g = self.config.refit_growth
        if self._state == SUSPECTED:
            g = 1.0 + (g - 1.0) / 3  # denser while a decision is near
        if reg["moving"]:
            post = n_rows - bisect.bisect_left(self._rows_t, reg["onset"])
            return post >= reg.get("post_at_refit", 0) * g + 1
        return K >= last * g

    def _refit(self, reason=""):
        """Refit the regime's bins; restart the filter from the fit; update the tests.

        1. straight-line drift (lambda = 0): is there motion at all (velocity or slow misfit
           significant at ``motion_probability``)? If not, the regime is steady.
        2. the spiral model with the onset profiled (H1) and the same with omega = 0 (H0: the
           vector moves along a line, exponentially or linearly), both by variable
           projection. The signed root of the likelihood ratio, sqrt(2 (RSS0 - RSS1) /
           inflation), is the rotation statistic (N(0, 1) without rotation).
        """
        cfg = self.config
        reg = self._reg
        self._fit_cache = None
        n_rows = len(self._rows_t)
        K_all = n_rows - bisect.bisect_left(self._rows_t, reg["t_start"] - 1e-9)
        reg["rows_at_refit"] = K_all
        reg["refit_bin"] = self._nbins
        reg["refit_t"] = self._rows_t[-1] if n_rows else reg["t_start"]
        reg["post_at_refit"] = n_rows - bisect.bisect_left(self._rows_t, reg["onset"])
        if K_all < 6:
            return False
        self._counts["refits"] += 1
        t_end = self._rows_t[-1]
        wide = reg["search"] or not reg["moving"] or reg["lam"] is None
        t_from = reg["t_start"]
        if not wide:
            # the steady stretch before the onset only pins the start point: twice the moving
            # stretch is plenty, and keeps refits cheap after a long steady time
            t_from = max(t_from, reg["onset"] - max(2.0 * (t_end - reg["onset"]), 0.25 * cfg.min_period_s))
        T, Z, W, K = self._window_arrays(t_from)
        drift = fit_drift(T, Z, W, t_ref=t_from)
        moving = drift.p_motion < cfg.motion_probability or drift.p_block < cfg.motion_probability
        if not self._noise_ready():
            moving = False  # the tests need the noise level: until it is known, the vector is steady
        if not moving:
            self._from_drift(drift)
            reg.update(moving=False, lam=None, lam0=None, search=True, misfit=0.0, adequate=False, z_lr=0.0,
                       misfit_um2=[], q_walk=[])
            return True
        bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
        bounds0 = (-cfg.alpha_max, cfg.alpha_grow_max, 0.0)  # H0 is H1 with omega = 0 (nested)
        starts = []
        if reg["lam"] is not None:
            starts.append(complex(*reg["lam"]))
        if not self._frozen:
            lam_x = complex(self._ekf.x[-2], self._ekf.x[-1])
            if not starts or abs(lam_x - starts[0]) > 1e-3 * abs(starts[0]):
                starts.append(lam_x)
        last = t_end - 3 * self._bin_s
        if wide or not starts:
            span = t_end - reg["t_start"]
            grid = lambda_grid(max(span, self._bin_s), cfg.omega_max, n_max=60)
            u = np.array([1.0, 0.6, 0.36, 0.22, 0.13, 0.08])
            cand = list(t_end - u * span) + [h for h in reg["hints"] if reg["t_start"] <= h < t_end]
            cand = [c for c in cand if c <= last] or [reg["t_start"]]
            fit = profile_onset(T, Z, W, cand, starts=starts, bounds=bounds, grid=grid, n_grid_best=2)
            st0 = [complex(fit.lam.real, 0.0), 0j, complex(-1.0 / max(span, 1.0), 0.0), complex(-4.0 / max(span, 1.0))]
            fit0 = profile_onset(T, Z, W, cand, starts=st0, bounds=bounds0)
            reg["search"] = False
            reg["hints"] = []
            h = max(0.02 * (t_end - fit.onset), self._bin_s)
            reg["onset_h"], reg["onset0_h"] = h, h
        else:
            lo = t_from
            on = min(max(reg["onset"], lo), last)
            if self._state == STEADY:  # not yet locked on: also try the best of a coarse grid
                starts += screen(lambda_grid(max(t_end - on, self._bin_s), cfg.omega_max, n_max=60), T, Z, W, on, 2)
            fit, reg["onset_h"] = refine_onset(T, Z, W, on, reg.get("onset_h") or self._bin_s, starts=starts,
                                               bounds=bounds, lo=lo, hi=last, h_min=0.1 * self._bin_s)
            z_wald = abs(fit.lam.imag) / max(fit.std_omega, 1e-300)
            if z_wald > 3 * self._thresholds()[1] and fit.inflation == 1.0:
                # far beyond the confirmation threshold with a good fit: the Wald statistic
                # |omega| / std equals the likelihood ratio to a few percent, H0 is not refitted
                self._set_fit(fit, z_wald, None, T, Z, W)
                return True
            if z_wald < 1.0:
                # far below any threshold: no H0 fit (reporting the smaller Wald value can only
                # delay a detection, never make one)
                self._set_fit(fit, z_wald, None, T, Z, W)
                self._settled(fit, z_wald, t_end)
                return True
            on0 = min(max(reg.get("onset0") or on, lo), last)
            st0 = [complex(*reg["lam0"])] if reg.get("lam0") else [complex(fit.lam.real, 0.0), 0j]
            fit0, reg["onset0_h"] = refine_onset(T, Z, W, on0, reg.get("onset0_h") or self._bin_s, starts=st0,
                                                 bounds=bounds0, lo=lo, hi=last, h_min=0.1 * self._bin_s)
        infl = max(fit.inflation, 1.0)
        z_lr = math.sqrt(max(2.0 * (fit0.rss - fit.rss), 0.0) / infl)
        self._set_fit(fit, z_lr, fit0, T, Z, W)
        self._settled(fit, z_lr, t_end)
        return True

    def _settled(self, fit, z, t_end):
        """A vector that moved along a line and has come to rest (exponential approach done)
        starts a new steady regime where the remaining motion is below half the noise."""
        if self._state != STEADY or z >= self._thresholds()[0] or fit.lam.real >= 0:
            return
        a = -fit.lam.real
        t_set = fit.onset
        for j in range(fit.v.size):
            if fit.active[j]:
                d = abs(fit.v[j]) / a  # displacement still to come at the onset, um
                s = 0.5 * math.sqrt(self._sigma2(j))
                if d > s:
                    t_set = max(t_set, fit.onset + math.log(d / s) / a)
        if t_set > fit.onset and t_end - t_set >= 8 * self._bin_s:
            self._new_regime_at(t_set, reason="settled")
            self._refit("settled")

    _SPLIT_CANDIDATES = 16  # change times tried by _split_time (Bonferroni factor of its test)

    def _split_time(self, t_c):
        """Where the regime's model, just refitted, stops explaining the data; None if it does.

        A likelihood-ratio test of one model over the window against the same model with a
        second, free copy (own p_j, v_j, lambda) from a change time t_k on. The refit's
        residual sum of squares on the rows from t_k, less that of a separate fit of those
        rows, is a lower bound of the likelihood ratio (the rows before t_k keep the joint
        fit). Without a change it is at most chi2 with 2 (2 n + 1) real degrees of freedom.
        t_k is tried at times geometric back from now to the fitted onset and at the
        departure time t_c; the test is at ``change_probability`` / 16 (Bonferroni over the
        candidates), deflated by the separate fit's own misfit. Only a refit whose misfit is
        significant is tested: a model that explains all the data needs no new regime. A
        significant change is dated by maximum likelihood (the rows before t_k refitted too,
        onset kept; coarse, then around the best), and the new regime starts there once the
        date is interior and the same as at the previous look (else the next bin looks again,
        at most 12 times). The departure detector alone does not date such a change: it
        restarts after each departure, so its windows only reach back to the last one.

        This finds the end of a spiral when the vector then moves on a line (the heat input
        stops, the bow decays without turning): a large spiral absorbs such a return in a
        slow misfit far below ``max_misfit`` of its rotating power, so the misfit guard alone
        finds the end only after the return.
        """
        fc, self._fit_cache = self._fit_cache, None
        reg = self._reg
        if fc is None or not reg["moving"] or not reg.get("inflated"):
            return None
        cfg = self.config
        fit, T, Z, W = fc
        K = T.shape[0]
        rows_t = self._rows_t[-K:]
        k_lo = bisect.bisect_right(rows_t, fit.onset) + 1  # the change comes after the onset
        k_hi = K - 4  # at least 4 rows for the separate fit
        if k_hi < k_lo:
            return None
        res = np.where(W > 0, Z - fit.p[None, :] - fit.v[None, :] * phi(fit.lam, np.maximum(T - fit.onset, 0.0)), 0.0)
        r2 = (W * np.abs(res) ** 2).sum(axis=1)
        tail = np.cumsum(r2[::-1])[::-1]  # joint RSS from row k on
        cnt = np.cumsum((W > 0)[::-1], axis=0)[::-1]  # cells per probe from row k on
        p = cfg.change_probability / self._SPLIT_CANDIDATES
        bounds = (-cfg.alpha_max, cfg.alpha_grow_max, cfg.omega_max)
        post, full = {}, {}

        def sep(k):  # the separate fit of the rows from k on
            if k not in post:
                Tp, Zp, Wp = T[k:], Z[k:], W[k:]
                t_on = min(float(rows_t[k]), float(Tp[Wp > 0].min()))
                span = max(rows_t[-1] - t_on, self._bin_s)
                starts = [fit.lam, complex(-2.0 / span, 0.0)] + [f.lam for f in post.values()][-1:]
                post[k] = fit_window(Tp, Zp, Wp, onset=t_on, starts=starts, bounds=bounds)
            return post[k]

        def lower(k):  # test: the bound with the joint fit kept before k, over its threshold
            n_act = int((cnt[k] >= 3).sum())
            if not n_act:
                return 0.0
            thr = self._chi2_thr(p, 2 * (2 * n_act + 1))
            if 2.0 * tail[k] <= thr:
                return 0.0  # the separate fit cannot gain enough
            f = sep(k)
            return 2.0 * max(tail[k] - f.rss, 0.0) / max(f.inflation, 1.0) / thr

        def gain(k):  # dating: the full ratio, the rows before k refitted too (onset kept)
            if k not in full:
                f = sep(k)
                pre = fit_window(T[:k], Z[:k], W[:k], onset=fit.onset, starts=[fit.lam], bounds=bounds)
                full[k] = (tail[0] - pre.rss - f.rss) / max(f.inflation, pre.inflation, 1.0)
            return full[k]

        cand = {K - max(int(round((K - k_lo) / 2.0**j)), 4) for j in range(1, 9)}
        cand.add(bisect.bisect_left(rows_t, t_c - 1e-9))
        cand = sorted(k for k in cand if k_lo <= k <= k_hi)
        if not cand or not any(lower(k) > 1.0 for k in reversed(cand)):  # latest (smallest) first
            reg["split_waits"], reg["split_at"] = 0, None
            return None
        # the change is significant: date it by maximum likelihood (coarse, then around the best)
        g = [gain(k) for k in cand]
        i = int(np.argmax(g))
        lo, hi = cand[max(i - 1, 0)], cand[min(i + 1, len(cand) - 1)]
        for k in np.unique(np.linspace(lo, hi, 9).round().astype(int)):
            gain(int(k))
        k_best = max(full, key=lambda k: full[k])
        t_best, t_prev = float(rows_t[k_best]), reg.get("split_at")
        reg["split_at"] = t_best
        stable = t_prev is not None and abs(t_best - t_prev) <= 1.5 * self._bin_s
        if (k_best >= k_hi - 1 or not stable) and reg.get("split_waits", 0) < 12:
            # dated at the last possible row (the change may be later still: the separate fit
            # needs 4 rows after it), or not where the last look dated it: with few rows after
            # the change its date is poorly determined, and a new regime that starts too early
            # holds a piece of the old motion. Look again at the next bin.
            reg["split_waits"] = reg.get("split_waits", 0) + 1
            reg["split_retry"] = t_c
            return None
        return t_best

    def _set_fit(self, fit, z, fit0, T, Z, W):
        reg = self._reg
        self._fit_cache = (fit, T, Z, W)
        reg["prev_sign"] = reg.get("sign", 0)
        reg["sign"] = 1 if fit.lam.imag > 0 else -1
        reg["post_at_refit"] = len(self._rows_t) - bisect.bisect_left(self._rows_t, fit.onset)
        reg["misfit_um2"] = [float(m) if math.isfinite(m) else 0.0 for m in fit.misfit_um2]
        reg["inflated"] = bool(fit.inflation > 1.0)  # the model misfits significantly
        span = max(self._rows_t[-1] - self._rows_t[max(0, bisect.bisect_left(self._rows_t, reg["t_start"]))], 1.0)
        t_blk = span / 16.0
        reg["q_walk"] = [m / t_blk if reg["inflated"] else 0.0 for m in reg["misfit_um2"]]  # um^2/s
        reg.update(moving=True, lam=[fit.lam.real, fit.lam.imag], onset=fit.onset, misfit=fit.misfit_ratio,
                   adequate=fit.misfit_ratio <= self.config.max_misfit, z_lr=z)
        if fit0 is not None:
            reg.update(lam0=[fit0.lam.real, 0.0], onset0=fit0.onset)
        self._from_fit(reframe(T, Z, W, fit, self._t_x))

    def _from_drift(self, drift):
        """Restart the filter from a straight-line fit (lambda frozen at 0)."""
        x, P = self._ekf.x, self._ekf.P
        n = self._ekf.n
        tx = self._t_x
        xn = x.copy()
        Pn = np.zeros_like(P)
        for j in range(n):
            i = 4 * j
            if j < drift.p.size and drift.active[j]:
                tau = tx - drift.t_ref
                G = np.array([[1.0, tau], [0.0, 1.0]])
                C = G @ drift.cov_pv[j] @ G.T  # complex variances of (p(t_x), v)
                p = drift.p[j] + drift.v[j] * tau
                xn[i : i + 4] = p.real, p.imag, drift.v[j].real, drift.v[j].imag
                Pn[i : i + 4, i : i + 4] = _real_cov(C.astype(complex))
            else:
                Pn[i : i + 4, i : i + 4] = P[i : i + 4, i : i + 4]
                Pn[i + 2, i + 2] = Pn[i + 3, i + 3] = self._v_prior()
                xn[i + 2 : i + 4] = 0.0
        xn[-2:] = 0.0
        Pn[-2, -2] = Pn[-1, -1] = _TINY_VAR
        self._ekf.x, self._ekf.P = xn, _psd(Pn)
        self._frozen = True

    def _from_fit(self, fit):
        """Restart the filter from a window fit: state and covariance at the last bin."""
        x, P = self._ekf.x, self._ekf.P
        n = self._ekf.n
        lam = fit.lam
        tau = max(self._t_x - fit.t_ref, 0.0)  # 0 after reframe(): the fit is already at t_x
        E = cmath.exp(lam * tau)
        F1 = _phi1(lam, tau)
        F2 = _dphi1(lam, tau)
        m = fit.cov.shape[0]
        il = fit.index["lam"]
        # complex Jacobian G of u = (p_1(t), v_1(t), ..., lambda) w.r.t. theta = (p_j, v_j, lambda)
        G = np.zeros((2 * n + 1, m), complex)
        u = np.zeros(2 * n + 1, complex)
        keep = []
        for j in range(n):
            if j >= fit.p.size or j not in fit.index["p"]:
                keep.append(j)
                continue
            ip = fit.index["p"][j]
            u[2 * j] = fit.p[j] + F1 * fit.v[j]
            u[2 * j + 1] = E * fit.v[j]
            G[2 * j, ip] = 1.0
            if fit.active[j]:
                iv = fit.index["v"][j]
                G[2 * j, iv] = F1
                G[2 * j, il] = fit.v[j] * F2
                G[2 * j + 1, iv] = E
                G[2 * j + 1, il] = fit.v[j] * tau * E
            else:
                keep.append(j)
        u[2 * n] = lam
        G[2 * n, il] = 1.0
        cov = fit.cov
        cap = self.config.omega_max**2  # lambda unidentified (no motion): its spread is the search box
        if not cov[il, il].real <= cap:
            s = math.sqrt(cap / cov[il, il].real) if cov[il, il].real > 0 else 0.0
            D = np.ones(m)
            D[il] = s
            cov = cov * np.outer(D, D)  # D C D stays positive semi-definite
        C = G @ cov @ G.conj().T
        xn = np.empty_like(x)
        xn[0::2] = u.real
        xn[1::2] = u.imag
        Pn = _real_cov(C)
        for j in keep:  # probes without data in the window (or without motion data): keep, uncoupled
            i = 4 * j
            Pn[i : i + 4, :] = 0.0
            Pn[:, i : i + 4] = 0.0
            if j >= fit.p.size or j not in fit.index["p"]:
                xn[i : i + 2] = x[i : i + 2]
                Pn[i : i + 2, i : i + 2] = P[i : i + 2, i : i + 2] + np.eye(2) * 1e2
            else:
                Pn[i : i + 2, i : i + 2] = np.eye(2) * C[2 * j, 2 * j].real / 2
            xn[i + 2 : i + 4] = 0.0
            Pn[i + 2, i + 2] = Pn[i + 3, i + 3] = self._v_prior()
        self._ekf.x, self._ekf.P = xn, _psd(Pn)
        self._frozen = False

    # ------------------------------------------------------------------ after each bin: detection

    def _after_bin(self, refitted=False):
        reg = self._reg
        if reg is None:
            return
        if refitted:
            self._detect()
            return
        dep, t_c = self._departure()
        if dep and self._nbins < reg.get("dep_hold", -1):
            dep = False  # a departure was just handled: let the data accumulate a little
        if self._forced_departure is not None:
            dep = True
            t_c = self._forced_departure if t_c is None else min(t_c, self._forced_departure)
            self._forced_departure = None
        if reg.get("split_retry") is not None:  # a change dated at the last row: look again now
            dep = True
            t_c = reg["split_retry"] if t_c is None else min(t_c, reg["split_retry"])
            reg["split_retry"] = None
        if dep:
            self._counts["departures"] += 1
            self._dep = self._new_detector()
            post = len(self._rows_t) - bisect.bisect_left(self._rows_t, reg["onset"])
            # a model known not to fit makes non-white innovations: look again later
            reg["dep_hold"] = self._nbins + max(4, int((0.25 if reg["moving"] and reg.get("inflated") else 0.05) * post))
            if reg["moving"]:
                # re-linearise first; a fresh regime only if the refit cannot explain the recent data
                refitted = self._refit("departure")
                young = self._nbins - reg.get("born", -10**9) < 16
                t_new = None
                if not young and t_c is not None and t_c > reg["t_start"]:
                    # the misfit guard, or a change in the recent data that the refit cannot absorb
                    t_new = t_c if not reg["adequate"] else self._split_time(t_c)
                if t_new is not None:
                    self._new_regime_at(t_new, reason="departure")
                    refitted = self._refit("departure")
            else:
                reg["search"] = True
                if t_c is not None:
                    reg["hints"].append(t_c)
                refitted = self._refit("departure")
        elif self._refit_due():
            refitted = self._refit("schedule")
        if refitted:
            self._detect()
        elif self._state == CONFIRMED:
            self._check_limit()

    def _stats(self):
        """Test statistics: z (likelihood ratio, last refit), rotating chi2, turned angle, n probes."""
        x = self._ekf.x
        if self._frozen:
            return 0.0, 0.0, 0.0, 0
        lam = complex(x[-2], x[-1])
        chi, k = 0.0, 0
        for j in range(self._ekf.n):
            if not self._in_ekf[j]:
                continue
            r, vr = self._rotating(j)
            if vr > 0 and math.isfinite(vr):
                chi += abs(r) ** 2 / vr
                k += 1
        turned = abs(lam.imag) * max(self._t_x - self._reg["onset"], 0.0)
        return self._reg["z_lr"], chi, turned, k

    def _rotating(self, j):
        """r_j = v_j / lambda and its complex variance (delta method)."""
        x, P = self._ekf.x, self._ekf.P
        m = x.size
        lam = complex(x[-2], x[-1])
        if lam == 0:
            return 0j, math.inf
        i = 4 * j + 2
        v = complex(x[i], x[i + 1])
        g_v, g_l = 1 / lam, -v / lam**2
        cvv = _complex_cov(P, i, i)
        cll = _complex_cov(P, m - 2, m - 2)
        cvl = _complex_cov(P, i, m - 2)
        var = (abs(g_v) ** 2 * cvv.real + abs(g_l) ** 2 * cll.real + 2 * (g_v * cvl * g_l.conjugate()).real)
        return v / lam, var

    def _thresholds(self):
        th = self._thr_cache.get("k")
        if th is None:
            cfg = self.config
            th = self._thr_cache["k"] = (cfg.k_suspect, cfg.k_confirm)
        return th

    def _detect(self):
        """Detection state machine, evaluated after each refit."""
        cfg = self.config
        t = self._t_x
        k_s, k_c = self._thresholds()
        z_w, chi, turned, k = self._stats()
        om = self._ekf.x[-1]
        sgn = 1 if om > 0 else -1
        # physical plausibility: a period within twice the configured range, and some of a
        # turn seen (half the confirmation angle, at most 1/16 turn) before suspecting a rotation
        plausible = (abs(om) >= math.pi / cfg.max_period_s
                     and turned >= math.pi * min(cfg.min_turn_confirm, 0.125))
        ready = self._noise_ready() and k > 0 and self._reg["moving"] and plausible
        suspect = ready and z_w >= k_s and chi >= self._chi2_thr(cfg.p_suspect, 2 * k)
        # a confirmed period must be compatible (95 %) with the configured period range
        sd_w = math.sqrt(max(self._ekf.P[-1, -1], 0.0))
        in_range = (abs(om) + 1.96 * sd_w >= 2 * math.pi / cfg.max_period_s
                    and abs(om) - 1.96 * sd_w <= 2 * math.pi / cfg.min_period_s)
        confirm = (suspect and self._reg["adequate"] and z_w >= k_c and chi >= self._chi2_thr(cfg.p_confirm, 2 * k)
                   and turned >= 2 * math.pi * cfg.min_turn_confirm and in_range)
        consistent = self._reg.get("prev_sign", 0) == sgn  # same direction at the previous refit
        if self._state == STEADY and suspect:
            self._state, self._suspect_dir = SUSPECTED, sgn
            self._direction = "forward" if sgn > 0 else "backward"
            self._alarm(t, "suspected", self._probe_names(), self._reason("rotation suspected", z_w, turned))
        st = self._state
        if st == STEADY:
            pass
        elif st == SUSPECTED:
            if confirm and sgn == self._suspect_dir and consistent:
                self._state = CONFIRMED
                self._confirmed_period = 2 * math.pi / abs(om)
                self._update_forecast()
                self._alarm(t, "confirmed", self._probe_names(), self._reason("spiral confirmed", z_w, turned))
            elif suspect and sgn != self._suspect_dir:
                self._suspect_dir = sgn  # direction changed: the suspicion starts over
                self._direction = "forward" if sgn > 0 else "backward"
                self._touch()
            elif not (ready and z_w >= k_s * 0.75):
                self._state, self._direction, self._suspect_dir = STEADY, "none", 0
                self._alarm(t, "cleared", self._probe_names(), f"rotation no longer significant "
                                                               f"(likelihood-ratio z = {z_w:.1f})")
        else:  # CONFIRMED
            if confirm and consistent and sgn != (1 if self._direction == "forward" else -1):
                self._direction = "forward" if sgn > 0 else "backward"
                self._confirmed_period = 2 * math.pi / abs(om)
                self._update_forecast()
                self._alarm(t, "confirmed", self._probe_names(), self._reason("spiral direction changed", z_w, turned))
            elif suspect and sgn == (1 if self._direction == "forward" else -1):
                if confirm:  # the period that sets the hysteresis below only from a fit that would confirm
                    self._confirmed_period = 2 * math.pi / abs(om)
                self._update_forecast()
            else:
                # hysteresis: the regime must have seen a quarter of the last period without rotation
                age = t - self._reg["t_start"]
                if age >= 0.25 * (self._confirmed_period or 0.0) or not self._reg["moving"]:
                    self._state, self._direction, self._suspect_dir = STEADY, "none", 0
                    self._forecast = None
                    self._alarm(t, "ended", self._probe_names(), "spiral ended: the vector no longer turns "
                                                                 f"(likelihood-ratio z = {z_w:.1f})")
            self._check_limit()

    def _check_limit(self):
        cfg = self.config
        f = self._forecast
        if self._state != CONFIRMED or f is None or self._reg["limit_alarm"]:
            return
        t = self._t_x
        if f["t_s"] is not None and f["t_s"] - t <= cfg.limit_warning_s:
            self._reg["limit_alarm"] = True
            self._alarm(t, "limit", (f["probe"],), f"{f['probe']} forecast to reach {f['limit']:.0f} um pp in "
                                                   f"{max(f['t_s'] - t, 0.0) / 3600:.1f} h "
                                                   f"(90 % interval {self._fmt_h(f['t_lo_s'], t)} to "
                                                   f"{self._fmt_h(f['t_hi_s'], t)} h)")

    @staticmethod
    def _fmt_h(x, t):
        return "inf" if x is None else f"{max(x - t, 0.0) / 3600:.1f}"

    def _probe_names(self):
        return tuple(self._probes[j] for j in range(len(self._probes)) if self._in_ekf[j])

    def _reason(self, what, z_w, turned):
        x = self._ekf.x
        om, al = x[-1], x[-2]
        per = 2 * math.pi / abs(om) if om else math.inf
        return (f"{what}: {'forward' if om > 0 else 'backward'}, period {per / 60:.1f} min, growth per turn "
                f"{math.exp(min(2 * math.pi * al / abs(om), 700)) if om else float('nan'):.2f}, "
                f"likelihood-ratio z {z_w:.1f}, "
                f"turned {turned / (2 * math.pi):.2f} turn")

    # ------------------------------------------------------------------ forecast

    def _update_forecast(self):
        cfg = self.config
        self._forecast = None
        if cfg.amplitude_limit_um_pp is None or self._frozen:
            return
        x, P = self._ekf.x, self._ekf.P
        if x[-2] <= 0:
            return
        rng = np.random.default_rng([cfg.seed, self._nbins])
        D = cfg.forecast_draws
        try:
            Lc = np.linalg.cholesky(P + np.eye(P.shape[0]) * 1e-18)
        except np.linalg.LinAlgError:
            w, V = np.linalg.eigh(P)
            Lc = V * np.sqrt(np.clip(w, 0, None))
        X = x[None, :] + rng.standard_normal((D, x.size)) @ Lc.T
        X[0] = x  # draw 0 is the point estimate
        lam = X[:, -2] + 1j * X[:, -1]
        L = cfg.amplitude_limit_um_pp / 2  # 0-peak limit of |z|
        H = cfg.forecast_horizon_s
        best_t = np.full(D, np.inf)
        best_probe = np.full(D, -1)
        for j in range(self._ekf.n):
            if not self._in_ekf[j]:
                continue
            i = 4 * j
            p = X[:, i] + 1j * X[:, i + 1]
            v = X[:, i + 2] + 1j * X[:, i + 3]
            r = v / lam
            c = p - r
            al = lam.real
            # earliest time the envelope |c| + |r| e^(alpha tau) can reach L; the crossing lies within a turn after it
            with np.errstate(divide="ignore", invalid="ignore"):
                te = np.where(abs(c) >= L, 0.0, np.log(np.maximum(L - abs(c), 1e-300) / abs(r)) / al)
            te = np.where((al > 0) & np.isfinite(te), np.maximum(te, 0.0), np.inf)
            per = 2 * math.pi / np.maximum(np.abs(lam.imag), 1e-12)
            s = np.linspace(0.0, 1.0, 65)[None, :]
            ok = np.isfinite(te) & (te <= H)
            tt = np.where(ok[:, None], te[:, None] + s * np.minimum(per, H)[:, None], 0.0)
            zz = c[:, None] + r[:, None] * np.exp(lam[:, None] * tt)
            hit = (np.abs(zz) >= L) & ok[:, None]
            first = np.where(hit.any(1), tt[np.arange(D), hit.argmax(1)], np.inf)
            if abs(p[0]) >= L:
                first[0] = 0.0
            better = first < best_t
            best_t = np.where(better, first, best_t)
            best_probe = np.where(better, j, best_probe)
        t = self._t_x
        if not np.isfinite(best_t[0]) and not np.isfinite(best_t).any():
            return
        srt = np.sort(best_t)  # inf (never within the horizon) sorts last; quantiles by rank
        q = [float(srt[min(int(round(f * (D - 1))), D - 1)]) for f in (0.05, 0.5, 0.95)]
        j0 = int(best_probe[0]) if best_probe[0] >= 0 else int(np.bincount(best_probe[best_probe >= 0]).argmax())
        self._forecast = {"limit": float(cfg.amplitude_limit_um_pp), "probe": self._probes[j0], "t_s": _num(t + float(q[1])),
                          "t_lo_s": _num(t + float(q[0])), "t_hi_s": _num(t + float(q[2])),
                          "p": float(np.mean(np.isfinite(best_t))), "t_from": t, "horizon": H}

    # ------------------------------------------------------------------ estimate and alarms

    def _alarm(self, t, kind, probes, reason):
        self._touch()
        self._alarms.append(Alarm(t=float(t), kind=kind, state=self._state, probes=tuple(probes), reason=reason,
                                  estimate=self.estimate))
        if len(self._alarms) > 10000:
            self._alarms = self._alarms[-10000:]

    def _build_estimate(self):
        if self._ekf is None or self._seg is None:
            return None
        cfg = self.config
        x, P = self._ekf.x, self._ekf.P
        n = self._ekf.n
        m = x.size
        lam = complex(x[-2], x[-1])
        frozen = self._frozen
        names = tuple(self._probes[:n])
        pos = np.array([complex(x[4 * j], x[4 * j + 1]) for j in range(n)])
        noise = np.array([math.sqrt(self._sigma2(j)) for j in range(n)])
        onset = self._reg["onset"] if self._reg is not None else self._t_x
        if frozen or lam == 0:
            nan_c = np.full(n, complex(math.nan, math.nan))
            cstd = np.array([math.sqrt(max(P[4 * j, 4 * j] + P[4 * j + 1, 4 * j + 1], 0.0)) for j in range(n)])
            return SpiralEstimate(
                t=self._t_x, state=self._state, direction=self._direction, direction_probability=math.nan,
                omega_rad_s=math.nan, omega_std=math.inf,
                period_s=math.nan, period_interval_s=(math.nan, math.nan), alpha_per_s=math.nan, alpha_std=math.inf,
                growth_per_turn=math.nan, growth="none", probes=names, position_um=_ro(pos), centre_um=_ro(pos),
                centre_std_um=_ro(cstd), rotating_um=_ro(np.zeros(n, complex)),
                rotating_std_um=_ro(np.full(n, math.inf)), b_um=_ro(nan_c), b_std_um=_ro(np.full(n, math.inf)),
                t0=onset, turned_rad=0.0, z_omega=0.0, rotating_chi2=0.0, misfit_ratio=self._reg["misfit"],
                noise_um=_ro(noise), segment=self._seg["id"], speed_rpm=self._seg["speed_rpm"],
                n_samples=self._snap["samples"], n_outliers=self._snap["outliers"],
                n_rejected=self._snap["rejected"], forecast=None)
        sd_w = math.sqrt(max(P[m - 1, m - 1], 0.0))
        sd_a = math.sqrt(max(P[m - 2, m - 2], 0.0))
        om, al = lam.imag, lam.real
        per = 2 * math.pi / abs(om) if om else math.inf
        lo_w, hi_w = abs(om) - 1.96 * sd_w, abs(om) + 1.96 * sd_w
        per_iv = (2 * math.pi / hi_w if hi_w > 0 else math.inf, 2 * math.pi / lo_w if lo_w > 0 else math.inf)
        gpt = math.exp(min(2 * math.pi * al / abs(om), 700.0)) if om else math.nan
        kg = self._thr_cache.get("kg")
        if kg is None:
            kg = self._thr_cache["kg"] = float(_norm.isf((1 - cfg.growth_confidence) / 2))
        if self._state == STEADY:
            growth = "none"
        elif al - kg * sd_a > 0:
            growth = "growing"
        elif al + kg * sd_a < 0:
            growth = "decaying"
        elif om and abs(al) + kg * sd_a < math.log(1 + cfg.limit_circle_tol) * abs(om) / (2 * math.pi):
            growth = "limit circle"
        else:
            growth = "undetermined"
        # complex covariance of u = (p_1, v_1, ..., lambda) from the real P, then the delta method
        C = (P[0::2, 0::2] + P[1::2, 1::2]) + 1j * (P[1::2, 0::2] - P[0::2, 1::2])
        ip, iv, il = np.arange(n) * 2, np.arange(n) * 2 + 1, 2 * n
        v = x[2 : 4 * n : 4] + 1j * x[3 : 4 * n : 4]
        rot = v / lam
        g_v, g_l = 1 / lam, -v / lam**2
        cvv, cvl, cll = C[iv, iv].real, C[iv, il], C[il, il].real
        vr = abs(g_v) ** 2 * cvv + np.abs(g_l) ** 2 * cll + 2 * (g_v * cvl * g_l.conj()).real
        # c = p - r: var = var p + var r - 2 Re cov(p, r), cov(p, r) = conj(g_v) C_pv + conj(g_l) C_pl
        cpr = C[ip, iv] * np.conj(g_v) + C[ip, il] * g_l.conj()
        vc = C[ip, ip].real + vr - 2 * cpr.real
        rstd = np.sqrt(np.maximum(vr, 0.0))
        cen = pos - rot
        cstd = np.sqrt(np.maximum(vc, 0.0))
        shift = cmath.exp(-lam * (self._t_x - onset)) if abs(lam * (self._t_x - onset)) < 700 else 0j
        z_w, chi, turned, _ = self._stats()
        fc = None
        f = self._forecast
        if f is not None and self._state == CONFIRMED:
            fc = Forecast(limit_um_pp=f["limit"], probe=f["probe"], t_s=_fi(f["t_s"]), t_lo_s=_fi(f["t_lo_s"]),
                          t_hi_s=_fi(f["t_hi_s"]), p_within_horizon=f["p"], t_from=f["t_from"], horizon_s=f["horizon"])
        return SpiralEstimate(
            t=self._t_x, state=self._state, direction=self._direction,
            direction_probability=0.5 * math.erfc(-z_w / math.sqrt(2.0)), omega_rad_s=om, omega_std=sd_w, period_s=per,
            period_interval_s=per_iv, alpha_per_s=al, alpha_std=sd_a, growth_per_turn=gpt, growth=growth,
            probes=names, position_um=_ro(pos), centre_um=_ro(cen), centre_std_um=_ro(cstd), rotating_um=_ro(rot),
            rotating_std_um=_ro(rstd), b_um=_ro(rot * shift), b_std_um=_ro(rstd * abs(shift)), t0=onset,
            turned_rad=turned, z_omega=z_w, rotating_chi2=chi, misfit_ratio=self._reg["misfit"], noise_um=_ro(noise),
            segment=self._seg["id"], speed_rpm=self._seg["speed_rpm"], n_samples=self._snap["samples"],
            n_outliers=self._snap["outliers"], n_rejected=self._snap["rejected"], forecast=fc)

    # ------------------------------------------------------------------ checkpoint

    def to_dict(self) -> dict:
        """The whole state as plain JSON-serialisable values (exact round trip)."""
        cxl = lambda z: [z.real, z.imag]  # noqa: E731

        def cells(c):
            return {str(j): [v[0], v[1], v[2], v[3]] for j, v in c.items()}

        ekf = None
        if self._ekf is not None:
            ekf = {"n": self._ekf.n, "x": self._ekf.x.tolist(), "P": self._ekf.P.tolist()}
        return {
            "schema": "spiralwatch.tracker/1", "version": STATE_VERSION, "config": self.config.to_dict(),
            "probes": list(self._probes),
            "noise": [{"ring": list(nz["ring"]), "pos": nz["pos"], "n": nz["n"], "sigma2": nz["sigma2"],
                       "last": [[t, cxl(z)] for (t, z) in nz["last"]], "new": nz["new"], "outliers": nz["outliers"]}
                      for nz in self._noise],
            "pool_s2": self._pool_s2, "counts": copy.deepcopy(self._counts), "events": copy.deepcopy(self._events), "t_last": self._t_last,
            "seg": copy.deepcopy(self._seg), "bin": None if self._bin is None else
            {"t0": self._bin["t0"], "cells": cells(self._bin["cells"])},
            "rows_t": list(self._rows_t), "rows_start": list(self._rows_start), "cells": [cells(c) for c in self._cells],
            "ekf": ekf, "in_ekf": list(self._in_ekf), "t_x": self._t_x, "frozen": self._frozen,
            "reg": copy.deepcopy(self._reg), "state": self._state, "direction": self._direction,
            "suspect_dir": self._suspect_dir, "confirmed_period": self._confirmed_period,
            "dep": {"rows": self._dep["rows"],
                    "cum": [{str(j): cxl(v) for j, v in c.items()} for c in self._dep["cum"]],
                    "cnt": [{str(j): v for j, v in c.items()} for c in self._dep["cnt"]]},
            "pending": [[[t, cxl(z)] for (t, z) in p] for p in self._pending],
            "pending_step": copy.deepcopy(self._pending_step), "last_seen": list(self._last_seen),
            "last_good": list(self._last_good), "forced_departure": self._forced_departure,
            "lost": list(self._lost), "dt_typ": self._dt_typ,
            "nbins": self._nbins, "forecast": copy.deepcopy(self._forecast), "seg_counts": dict(self._seg_counts), "snap": dict(self._snap),
            "alarms": [a.to_dict() for a in self._alarms], "segments": [s.to_dict() for s in self._segments],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SpiralTracker":
        """Restore a tracker saved by :meth:`to_dict`."""
        if d.get("schema") != "spiralwatch.tracker/1":
            raise TrackerError(f"not a tracker state (schema {d.get('schema')!r}, expected 'spiralwatch.tracker/1')")
        if d.get("version") != STATE_VERSION:
            raise TrackerError(f"tracker state version {d.get('version')!r} is not {STATE_VERSION}")
        tr = cls(TrackerConfig.from_dict(d["config"]))
        cz = lambda v: complex(v[0], v[1])  # noqa: E731

        def cells(c):
            return {int(j): [v[0], v[1], v[2], v[3]] for j, v in c.items()}

        tr._probes = list(d["probes"])
        tr._pidx = {p: i for i, p in enumerate(tr._probes)}
        tr._noise = [{"ring": list(nz["ring"]), "pos": nz["pos"], "n": nz["n"], "sigma2": nz["sigma2"],
                      "last": [(t, cz(z)) for (t, z) in nz["last"]], "new": nz["new"], "outliers": nz["outliers"]}
                     for nz in d["noise"]]
        tr._counts = copy.deepcopy(d["counts"])
        tr._pool_s2 = d["pool_s2"]
        tr._events = copy.deepcopy(d["events"])
        tr._t_last = d["t_last"]
        tr._seg = copy.deepcopy(d["seg"])
        tr._bin = None if d["bin"] is None else {"t0": d["bin"]["t0"], "cells": cells(d["bin"]["cells"])}
        tr._rows_t = list(d["rows_t"])
        tr._rows_start = list(d["rows_start"])
        tr._cells = [cells(c) for c in d["cells"]]
        if d["ekf"] is not None:
            tr._ekf = SpiralEKF(d["ekf"]["n"])
            tr._ekf.x = np.array(d["ekf"]["x"], float)
            tr._ekf.P = np.array(d["ekf"]["P"], float)
        tr._in_ekf = list(d["in_ekf"])
        tr._t_x = d["t_x"]
        tr._frozen = d["frozen"]
        tr._reg = copy.deepcopy(d["reg"])
        tr._state = d["state"]
        tr._direction = d["direction"]
        tr._suspect_dir = d["suspect_dir"]
        tr._confirmed_period = d["confirmed_period"]
        tr._dep = {"rows": d["dep"]["rows"], "cum": [{int(j): cz(v) for j, v in c.items()} for c in d["dep"]["cum"]],
                   "cnt": [{int(j): v for j, v in c.items()} for c in d["dep"]["cnt"]]}
        tr._pending = [[(t, cz(z)) for (t, z) in p] for p in d["pending"]]
        tr._pending_step = copy.deepcopy(d["pending_step"])
        tr._last_seen = list(d["last_seen"])
        tr._last_good = list(d["last_good"])
        tr._forced_departure = d["forced_departure"]
        tr._lost = list(d["lost"])
        tr._dt_typ = d["dt_typ"]
        tr._gate_cache = [None] * len(tr._probes)
        tr._nbins = d["nbins"]
        tr._forecast = copy.deepcopy(d["forecast"])
        tr._seg_counts = dict(d["seg_counts"])
        tr._snap = dict(d["snap"])
        tr._alarms = [_alarm_from_dict(a) for a in d["alarms"]]
        tr._segments = [_estimate_from_dict(s) for s in d["segments"]]
        if tr._ekf is not None:
            tr._update_gates()
        return tr


def _f(x):
    return math.nan if x is None else float(x)


def _fi(x):
    return math.inf if x is None else float(x)


def _estimate_from_dict(d):
    if d is None:
        return None
    ca = lambda v: np.array([complex(_f(a), _f(b)) for a, b in v], complex)  # noqa: E731
    fa = lambda v: np.array([_fi(a) for a in v])  # noqa: E731
    f = d["forecast"]
    fc = None if f is None else Forecast(limit_um_pp=f["limit_um_pp"], probe=f["probe"], t_s=_fi(f["t_s"]),
                                         t_lo_s=_fi(f["t_lo_s"]), t_hi_s=_fi(f["t_hi_s"]),
                                         p_within_horizon=f["p_within_horizon"], t_from=f["t_from"],
                                         horizon_s=f["horizon_s"])
    return SpiralEstimate(
        t=d["t"], state=d["state"], direction=d["direction"], direction_probability=_f(d["direction_probability"]),
        omega_rad_s=_f(d["omega_rad_s"]),
        omega_std=_fi(d["omega_std"]), period_s=_f(d["period_s"]),
        period_interval_s=tuple(_f(x) for x in d["period_interval_s"]), alpha_per_s=_f(d["alpha_per_s"]),
        alpha_std=_fi(d["alpha_std"]), growth_per_turn=_f(d["growth_per_turn"]), growth=d["growth"],
        probes=tuple(d["probes"]), position_um=_ro(ca(d["position_um"])), centre_um=_ro(ca(d["centre_um"])),
        centre_std_um=_ro(fa(d["centre_std_um"])), rotating_um=_ro(ca(d["rotating_um"])),
        rotating_std_um=_ro(fa(d["rotating_std_um"])), b_um=_ro(ca(d["b_um"])), b_std_um=_ro(fa(d["b_std_um"])),
        t0=d["t0"], turned_rad=_f(d["turned_rad"]), z_omega=_f(d["z_omega"]), rotating_chi2=_f(d["rotating_chi2"]),
        misfit_ratio=_f(d["misfit_ratio"]), noise_um=_ro(fa(d["noise_um"])), segment=d["segment"],
        speed_rpm=d["speed_rpm"], n_samples=d["n_samples"], n_outliers=d["n_outliers"], n_rejected=d["n_rejected"],
        forecast=fc)


def _alarm_from_dict(d):
    return Alarm(t=d["t"], kind=d["kind"], state=d["state"], probes=tuple(d["probes"]), reason=d["reason"],
                 estimate=_estimate_from_dict(d["estimate"]))


