"""Results of the spiral tracker: :class:`SpiralEstimate`, :class:`Alarm`, :class:`Forecast`
(frozen values, JSON round trip)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Alarm", "Forecast", "SpiralEstimate", "ALARM_KINDS", "estimate_from_dict", "alarm_from_dict"]

ALARM_KINDS = ("segment", "suspected", "confirmed", "cleared", "ended", "step", "probe", "limit", "gap", "data")



def _ro(a):
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


def _ro_own(a):
    """Read-only, without the copy of :func:`_ro`: for an array just made by the caller
    and held by nobody else."""
    a.setflags(write=False)
    return a


_NAN_RO = {}


def _nan_ro(n):
    """A read-only array of n NaN (shared: nobody can write it)."""
    a = _NAN_RO.get(n)
    if a is None:
        a = _NAN_RO[n] = _ro(np.full(n, math.nan))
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
        "growing" or "decaying" once the confidence interval of alpha excludes zero,
        "limit cycle" when it lies within the tolerance of zero (the amplitude levelled
        off: once confirmed, judged on a fit of the last turn,
        :mod:`monitor.tracking.limitcycle`), "unknown" otherwise (also while alpha sits at
        its search bound), "none" for a steady vector.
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
    gap_s : float
        Length of the last dropout (no sample of any probe) in the segment, s (0 if none).
        The state holds through a dropout; the estimate is the filter's prediction.
    limit_cycle_um_pp : ndarray (n,)
        For ``growth == "limit cycle"``: the radius of the circle at each probe, 2 |r_j|
        (um pp, the peak-to-peak orbit of the 1x vector about its centre), from the fit of
        the last turn; NaN otherwise.
    limit_cycle_period_s : float
        The period on the limit cycle, s (that fit's); NaN unless a limit cycle.

    The governing probe of a limit cycle is the one with the largest radius
    (:attr:`limit_cycle_max_um_pp`).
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
    gap_s: float = 0.0
    limit_cycle_um_pp: np.ndarray | None = None
    limit_cycle_period_s: float = math.nan

    def __post_init__(self):
        if self.limit_cycle_um_pp is None:
            object.__setattr__(self, "limit_cycle_um_pp", _nan_ro(len(self.probes)))

    @classmethod
    def deferred(cls, fill, **fields):
        """An estimate of which the fields ``fields`` are given and the others are computed
        at the first access of any of them, by ``fill()`` (a dict of them). The tracker
        builds an estimate every bin and most callers read a few scalars of it: the arrays
        (centres, rotating parts and their standard deviations) cost most of the build.
        ``fill`` must depend only on values captured when it was made (copies of the
        filter's arrays), so the estimate is the value it would have been if computed
        at once. The fields with a default (``forecast`` and after it) are always given."""
        e = object.__new__(cls)
        d = e.__dict__
        d.update(fields)
        if "limit_cycle_um_pp" not in d or d["limit_cycle_um_pp"] is None:
            d["limit_cycle_um_pp"] = _nan_ro(len(d["probes"]))
        d["_fill"] = fill
        return e

    def _materialise(self):
        d = self.__dict__
        fill = d.get("_fill")
        if fill is not None:
            d.update(fill())
            d.pop("_fill", None)  # (two threads may both compute it: the same values)

    def __getattr__(self, name):
        # called only when the normal lookup fails: a field of a deferred estimate not yet computed
        if "_fill" not in self.__dict__:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        self._materialise()
        return getattr(self, name)

    def __getstate__(self):
        """Every field computed (pickle and copy never see the deferred part)."""
        self._materialise()
        return dict(self.__dict__)

    @property
    def limit_cycle_max_um_pp(self) -> float:
        """Radius of the limit cycle at its governing probe (the largest), um pp; NaN if none."""
        r = np.asarray(self.limit_cycle_um_pp, float)
        return float(np.nanmax(r)) if np.isfinite(r).any() else math.nan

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
            "forecast": self.forecast.to_dict() if self.forecast is not None else None, "gap_s": self.gap_s,
            "limit_cycle_um_pp": [_num(x) for x in self.limit_cycle_um_pp],
            "limit_cycle_period_s": _num(self.limit_cycle_period_s),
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


def _f(x):
    return math.nan if x is None else float(x)


def _fi(x):
    return math.inf if x is None else float(x)


def estimate_from_dict(d):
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
        forecast=fc, gap_s=float(d.get("gap_s", 0.0)),
        limit_cycle_um_pp=_ro([_f(x) for x in d["limit_cycle_um_pp"]]) if "limit_cycle_um_pp" in d else None,
        limit_cycle_period_s=_f(d.get("limit_cycle_period_s")))


def alarm_from_dict(d):
    return Alarm(t=d["t"], kind=d["kind"], state=d["state"], probes=tuple(d["probes"]), reason=d["reason"],
                 estimate=estimate_from_dict(d["estimate"]))
