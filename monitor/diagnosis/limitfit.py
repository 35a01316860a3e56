"""Saturation of the heat input from measured limit circles: h0 and s_sat of a candidate.

A rotating 1x vector that levels off on a circle (radius R_i at probe P_i, period T_i,
speed W_i) is a limit cycle of the candidate (hot spots x mechanism, model.limit):

    h0(W_i) f(s_i / s_sat) = h*_i,     h0(W) = h0_ref (W / W_ref)^(k+1)       (1)

(THEORY.md section 9: p and q are physical constants, so h scales as W^(k+1)). The
model gives, per observation, the threshold h*_i and the probe radius per unit hot-spot
orbit of the neutral mode, so R_i fixes the orbit s_i; T_i fixes q (at the threshold the
spiral rate is proportional to q: q = q_ref |omega*(q_ref)| T_i / 2 pi, iterated).

What the data identify:

* one circle: only the product (1), a one-parameter family h0(s_sat) = h* / f(s / s_sat),
  from h* (s_sat -> inf) upwards; the result says so and gives the family;
* one circle and the growth rate of the same spiral while it was still small (the linear
  part, ``growth_per_s``): h0 from alpha(h0) = growth, then s_sat = s / f^-1(h* / h0);
* circles at two or more speeds: (h0_ref, s_sat) by least squares on log R (exact
  model.limit.limit_cycle residuals), with a growth rate as one more residual if given.

Every estimate is checked by recomputing the limit cycle with it (``predicted``):
this is also what a report draws as the predicted circle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from model.errors import SpiralwatchError
from model.limit import SaturationLaw, mode_amplitudes, limit_cycle
from model.stability import thresholds_at
from model.thermal import ReducedProblem, mechanism_name, mechanism_order, shared_heat_ratio, thermal_modes

RPM = math.pi / 30.0


class LimitFitError(SpiralwatchError, ValueError):
    """Limit-circle observations that cannot be used (bad numbers, unknown probe)."""


class _NoCycle(Exception):
    """A trial (h0, s_sat, q) of the fit gives no limit cycle at some observation."""


@dataclass(frozen=True)
class LimitObservation:
    """A limit circle seen at one probe.

    Attributes
    ----------
    speed_rpm : float
    probe : str
        Probe name as in the machine file.
    radius_um_pp : float
        Radius of the circle the 1x vector runs on (um pp, the rotating part).
    period_s : float
        Time for one turn on the circle, s.
    direction : str, optional
        "forward" or "backward" if known (checked against the candidate).
    growth_per_s : float, optional
        Growth rate alpha (1/s) of the same spiral while it was still small (linear).
    """

    speed_rpm: float
    probe: str
    radius_um_pp: float
    period_s: float
    direction: str | None = None
    growth_per_s: float | None = None
    radius_std_um_pp: float | None = None
    period_std_s: float | None = None
    growth_std_per_s: float | None = None

    def __post_init__(self):
        for key, lo in (("speed_rpm", 0.0), ("radius_um_pp", 0.0), ("period_s", 0.0)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) \
                    or v <= lo:
                raise LimitFitError(f"limit circle at probe {self.probe!r}: {key}={v!r} must be finite and > {lo:g}")
        if self.direction not in (None, "forward", "backward"):
            raise LimitFitError(f"limit circle at probe {self.probe!r}: direction={self.direction!r} must be "
                                "'forward', 'backward' or None")
        for key in ("radius_std_um_pp", "period_std_s", "growth_std_per_s"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not math.isfinite(v) or v < 0):
                raise LimitFitError(f"limit circle at probe {self.probe!r}: {key}={v!r} must be finite and >= 0")
        g = self.growth_per_s
        if g is not None and (isinstance(g, bool) or not math.isfinite(g) or g <= 0):
            raise LimitFitError(f"limit circle at probe {self.probe!r}: growth_per_s={g!r} 1/s must be finite and > 0 "
                                "(the spiral grew before it levelled off)")


@dataclass(frozen=True)
class SaturationFit:
    """h0 and s_sat of one candidate from limit circles (:func:`fit_saturation`).

    Attributes
    ----------
    status : str
        "identified", "family" (one circle without a growth rate: only h0 f(s/s_sat) = h*
        is known) or "inconsistent" (the candidate cannot make these circles).
    message : str
    mechanism, law_kind : str
    hotspots : tuple of str
    reference_speed_rpm : float
        Speed at which ``h0`` is given (the first observation's).
    h0 : float
        Small-amplitude heat ratio at the reference speed (NaN unless identified).
    s_sat_um_pp : float
        Saturation orbit (NaN unless identified).
    q_per_s : float
        Dissipation rate: fitted with h0 and s_sat to the periods (the mean of
        ``q_each`` for a family).
    q_each : ndarray
        q from each observation's period alone, at the threshold (they should agree
        for one candidate).
    h_star : ndarray
        Threshold at each observation's speed.
    orbit_um_pp : ndarray
        Largest hot-spot orbit implied by each observation's radius.
    family_s_sat_um_pp, family_h0 : ndarray
        For "family": h0 at the reference speed against s_sat (each pair fits).
    predicted_radius_um_pp, predicted_period_s : ndarray
        The limit cycle recomputed with the estimate at each observation (NaN unless
        identified).
    diagnostics : dict
    """

    status: str
    message: str
    mechanism: str
    law_kind: str
    hotspots: tuple
    reference_speed_rpm: float
    h0: float
    s_sat_um_pp: float
    q_per_s: float
    q_each: np.ndarray
    h_star: np.ndarray
    orbit_um_pp: np.ndarray
    family_s_sat_um_pp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    family_h0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    predicted_radius_um_pp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    predicted_period_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    diagnostics: dict = field(default_factory=dict)
    h0_factor: float = math.nan      # 1-sigma multiplicative uncertainty (x/) of h0 (identified only)
    s_sat_factor: float = math.nan   # the same for s_sat
    q_factor: float = math.nan
    probes: tuple = ()               # probe of each observation (the predicted radii are at these)
    speeds_rpm: tuple = ()

    @property
    def law(self) -> SaturationLaw | None:
        """The identified law (None unless identified)."""
        return SaturationLaw(self.law_kind, self.s_sat_um_pp) if self.status == "identified" else None

    def to_dict(self) -> dict:
        def f(x):
            return float(x) if np.isfinite(x) else None

        return {
            "status": self.status, "message": self.message, "mechanism": self.mechanism, "law": self.law_kind,
            "hotspots": list(self.hotspots), "reference_speed_rpm": self.reference_speed_rpm,
            "h0": f(self.h0), "s_sat_um_pp": f(self.s_sat_um_pp), "q_per_s": f(self.q_per_s),
            "h0_factor": f(self.h0_factor), "s_sat_factor": f(self.s_sat_factor), "q_factor": f(self.q_factor),
            "probes": list(self.probes), "speeds_rpm": [float(v) for v in self.speeds_rpm],
            "q_each": [f(v) for v in self.q_each], "h_star": [f(v) for v in self.h_star],
            "orbit_um_pp": [f(v) for v in self.orbit_um_pp],
            "family": [{"s_sat_um_pp": f(a), "h0": f(b)} for a, b in zip(self.family_s_sat_um_pp, self.family_h0)],
            "predicted_radius_um_pp": [f(v) for v in self.predicted_radius_um_pp],
            "predicted_period_s": [f(v) for v in self.predicted_period_s],
            "diagnostics": {k: v for k, v in self.diagnostics.items() if isinstance(v, (int, float, str, bool))},
        }


def _threshold(system, W, names, mechanism, q, prob=None):
    """(h*, omega*, probe radius per unit largest orbit) of the governing mode at W.

    ``prob``: the ReducedProblem at W of ``names`` to use (it does not depend on q), or None."""
    prob = ReducedProblem(system, W, names) if prob is None else prob
    h, om, shapes, _ = thresholds_at(prob, mechanism, q)
    if not math.isfinite(h[0]):
        return math.nan, math.nan, None
    C = np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))
    sigma, _, z = mode_amplitudes(prob, C, 1j * (W + om[0]), shapes[0])
    return float(h[0]), float(om[0]), np.abs(z) / np.max(np.abs(sigma))


def _q_from_period(system, W, names, mechanism, period_s, q0=1e-3):
    """q for which the neutral mode at W turns with ``period_s`` (omega* ~ q at fixed h*)."""
    q = q0
    prob = ReducedProblem(system, W, names)  # one per speed: only q changes between the iterations
    for _ in range(20):
        h, om, ratio = _threshold(system, W, names, mechanism, q, prob)
        if ratio is None or om == 0:
            return math.nan, h, om, ratio
        q_new = q * 2 * math.pi / (abs(om) * period_s)  # the period scales as 1 / q
        if abs(q_new - q) <= 1e-10 * q:
            return q_new, h, om, ratio
        q = q_new
    return q, h, om, ratio


# model errors added in quadrature to the measured ones (relative): the radius of the rotating
# part at a probe (the pattern test's 10 %), the period and the growth rate (the 3 % eigenvalue
# model error of the diagnosis)
RADIUS_MODEL_ERROR = 0.10
PERIOD_MODEL_ERROR = 0.03
GROWTH_MODEL_ERROR = 0.03


def _factors(J, obs, growth):
    """1-sigma multiplicative factors of (h0, s_sat, q) from the residual Jacobian in logs.

    Residual order as in fit_saturation: (ln R, ln T) per circle, then the relative growth
    errors. Weights: measured relative errors (``*_std`` of the observations) and the model
    errors above in quadrature; cov(x) = (J^T S^-1 J)^-1 in x = (ln h0, ln s_sat, ln q).
    """
    sd = []
    for o in obs:
        rr = (o.radius_std_um_pp or 0.0) / o.radius_um_pp
        rt = (o.period_std_s or 0.0) / o.period_s
        sd += [math.hypot(rr, RADIUS_MODEL_ERROR), math.hypot(rt, PERIOD_MODEL_ERROR)]
    for i, g in growth:
        sd.append(math.hypot((obs[i].growth_std_per_s or 0.0) / g, GROWTH_MODEL_ERROR))
    Jw = J / np.array(sd)[:, None]
    try:
        cov = np.linalg.pinv(Jw.T @ Jw)
    except np.linalg.LinAlgError:
        return np.full(3, math.nan)
    return np.exp(np.sqrt(np.maximum(np.diag(cov), 0.0)))


def _family(law_kind, s, h_star, n=25):
    s_sat = s * np.logspace(-1.0, 1.0, n)
    law_f = np.array([SaturationLaw(law_kind, v).factor(s) for v in s_sat])
    return s_sat, h_star / law_f


def fit_saturation(system, observations, mechanism: str, *, hotspots=None, law: str = "rational") -> SaturationFit:
    """Estimate h0 (at the first observation's speed) and s_sat from limit circles.

    Parameters
    ----------
    system : RotorSystem
        The machine of the candidate.
    observations : sequence of LimitObservation
        One or more limit circles (module docstring: what one, one with a growth rate,
        and several speeds identify).
    mechanism : str
        The candidate's heat-input mechanism.
    hotspots : sequence of str, optional
        The candidate's hot spots (default: all the machine declares).
    law : {"rational", "tanh"}
        The saturation law assumed (the simulator's laws).

    Returns
    -------
    SaturationFit
    """
    obs = list(observations)
    if not obs:
        raise LimitFitError("no limit circles given: need at least one (speed, probe, radius, period)")
    if law not in ("rational", "tanh"):
        raise LimitFitError(f"law {law!r}: use 'rational' or 'tanh'")
    mechanism = mechanism_name(mechanism)
    k = mechanism_order(mechanism)
    names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
    for nm in names:
        system.hotspot(nm)
    probes = [p.name for p in system.probes]
    for o in obs:
        if o.probe not in probes:
            raise LimitFitError(f"limit circle at probe {o.probe!r}: machine {system.name!r} has no such probe "
                                f"(have: {', '.join(probes) or 'none'})")
    W = np.array([o.speed_rpm * RPM for o in obs])
    W_ref = W[0]
    common = dict(mechanism=mechanism, law_kind=law, hotspots=tuple(names), reference_speed_rpm=float(obs[0].speed_rpm),
                  probes=tuple(o.probe for o in obs), speeds_rpm=tuple(float(o.speed_rpm) for o in obs))
    q_each, h_star, orbit, omega = [], [], [], []
    for o, w in zip(obs, W):
        q, h, om, ratio = _q_from_period(system, w, names, mechanism, o.period_s)
        q_each.append(q), h_star.append(h), omega.append(om)
        orbit.append(o.radius_um_pp / ratio[probes.index(o.probe)] if ratio is not None else math.nan)
    q_each, h_star, orbit = np.array(q_each), np.array(h_star), np.array(orbit)
    arrays = dict(q_each=q_each, h_star=h_star, orbit_um_pp=orbit)
    bad = [f"{o.speed_rpm:g} rpm" for o, h in zip(obs, h_star) if not math.isfinite(h)]
    wrong = [f"{o.speed_rpm:g} rpm ({o.direction})" for o, om in zip(obs, omega)
             if o.direction is not None and math.isfinite(om) and (om > 0) != (o.direction == "forward")]
    if bad or wrong:
        why = (f"no thermal mode of {', '.join(names)} can grow at {', '.join(bad)}" if bad else
               f"the candidate turns the other way at {', '.join(wrong)}")
        return SaturationFit(status="inconsistent", message=f"{mechanism} at {', '.join(names)}: {why}: it cannot "
                             "make these limit circles", h0=math.nan, s_sat_um_pp=math.nan, q_per_s=math.nan,
                             **common, **arrays)
    q = float(np.mean(q_each))
    growth = [(i, o.growth_per_s) for i, o in enumerate(obs) if o.growth_per_s is not None]
    speeds_distinct = len({round(o.speed_rpm, 6) for o in obs})
    diag = {"q_spread": float((q_each.max() - q_each.min()) / q)}
    if speeds_distinct < 2 and not growth:
        fs, fh = _family(law, orbit[0], h_star[0])
        return SaturationFit(status="family", message=(
            f"one limit circle identifies only h0 f(s / s_sat) = h* = {h_star[0]:.4g} at an orbit of {orbit[0]:.4g} "
            f"um pp ({law} law): h0 > {h_star[0]:.4g}, and h0 -> h* as s_sat grows; give the growth rate of the "
            "spiral while it was small, or circles at another speed"),
            h0=math.nan, s_sat_um_pp=math.nan, q_per_s=q, family_s_sat_um_pp=fs, family_h0=fh, diagnostics=diag,
            **common, **arrays)

    scale = (W / W_ref) ** (k + 1)  # h0(W_i) = h0 scale_i
    R = np.array([o.radius_um_pp for o in obs])
    T = np.array([o.period_s for o in obs])
    T_star = 2 * math.pi / np.abs(np.array(omega))  # period at the threshold for q = q_each
    shape = SaturationLaw(law, 1.0)

    # residuals in x = (ln h0, ln s_sat, ln q): ln radius, ln period per circle, relative growth error
    def approx(x):
        """Quasi-static, equal orbit ratios (no eigenvalue solve): alpha = q (h / h* - 1)."""
        h0, s_sat, qq = (math.exp(v) for v in x)
        y = np.minimum(h_star / (h0 * scale), 1.0)
        orb = s_sat * np.array([shape.inverse_r(v) for v in y])
        out = list(np.column_stack([np.log(np.maximum(orb, 1e-9 * s_sat) / orbit),
                                    np.log(T_star * q_each / qq / T)]).ravel())  # same order as exact()
        out += [(qq * (h0 * scale[i] / h_star[i] - 1.0) - g) / g for i, g in growth]
        return np.array(out)

    cycles = []  # the limit cycles of the last exact() evaluation (the prediction at the estimate)

    def exact(x):
        """model.limit.limit_cycle and the exact thermal growth rate.

        The orbits to 1e-6 relative (``tol``): ten times finer than the Gauss-Newton stop below
        (1e-5 in the logs) and far below the percent-level measurement errors."""
        h0, s_sat, qq = (math.exp(v) for v in x)
        out = []
        cycles.clear()
        for o, w, sc in zip(obs, W, scale):
            lc = limit_cycle(system, w, mechanism, h0 * sc, SaturationLaw(law, s_sat), q=qq, hotspots=names, tol=1e-6)
            if not lc.exists:
                raise _NoCycle(f"{o.speed_rpm:g} rpm: {lc.message}")
            cycles.append(lc)
            out += [math.log(lc.radius(o.probe) / o.radius_um_pp), math.log(lc.period_s / o.period_s)]
        for i, g in growth:
            inputs = shared_heat_ratio(system, W[i], mechanism, h0 * scale[i], qq, names)
            out.append((float(np.max(thermal_modes(system, W[i], inputs).alpha_per_s)) - g) / g)
        return np.array(out)

    h0_guess = (1.0 + growth[0][1] / q) * h_star[growth[0][0]] / scale[growth[0][0]] if growth else \
        2.0 * float(np.max(h_star / scale))
    s_guess = orbit[0] / max(shape.inverse_r(min(h_star[0] / (h0_guess * scale[0]), 1.0)), 1e-6)
    try:
        st1 = least_squares(approx, [math.log(h0_guess), math.log(s_guess), math.log(q)], method="trf",
                            xtol=1e-12, ftol=1e-12)
    except (OverflowError, FloatingPointError, ValueError) as err:
        return SaturationFit(status="inconsistent", message=f"{mechanism} at {', '.join(names)}: the quasi-static "
                             f"start of the fit failed ({err})", h0=math.nan, s_sat_um_pp=math.nan, q_per_s=q,
                             diagnostics=diag, **common, **arrays)
    # Gauss-Newton on the exact residuals with the Jacobian of the approximate ones (they differ
    # by O(q / W) and by the unequal orbits of the hot spots: a smooth, nearly constant offset)
    # (stops when the next step is below 1e-5 in the logs: the estimate is then the point just
    # evaluated, whose cycles are the prediction; the measurement errors are percent-level)
    x = st1.x.copy()
    steps = 0
    try:
        for steps in range(1, 31):
            r = exact(x)
            J = least_squares(approx, x, max_nfev=1).jac
            dx = np.linalg.lstsq(J, -r, rcond=None)[0]
            if not np.all(np.isfinite(dx)):
                raise _NoCycle("the Gauss-Newton step is not finite")
            if float(np.max(np.abs(dx))) < 1e-5:
                break
            x = x + dx * min(1.0, 2.0 / float(np.max(np.abs(dx))))  # at most a factor e^2 per step
        else:
            exact(x)
    except (_NoCycle, SpiralwatchError, OverflowError, FloatingPointError, np.linalg.LinAlgError) as err:
        return SaturationFit(status="inconsistent", message=f"{mechanism} at {', '.join(names)}: no parameters make "
                             f"these limit circles ({err})", h0=math.nan, s_sat_um_pp=math.nan, q_per_s=q,
                             diagnostics=diag, **common, **arrays)
    J_all = least_squares(approx, x, max_nfev=1).jac
    J = J_all[:, :2]
    cond = float(np.linalg.cond(J)) if np.all(np.isfinite(J)) else math.inf
    factors = _factors(J_all, obs, growth)
    diag.update({"gauss_newton_steps": steps, "approx_nfev": int(st1.nfev), "jacobian_condition": cond})
    h0, s_sat, q = (float(v) for v in np.exp(x))
    pred_r = np.array([lc.radius(o.probe) for lc, o in zip(cycles, obs)])
    pred_t = np.array([lc.period_s for lc in cycles])
    rms = float(np.sqrt(np.mean(np.log(pred_r / R) ** 2)))
    diag.update({"radius_rms_log_error": rms, "period_rms_log_error": float(np.sqrt(np.mean(np.log(pred_t / T) ** 2)))})
    if not np.isfinite(cond) or cond > 1e8:
        status, msg = "family", (f"the circles do not separate h0 from s_sat (Jacobian condition {cond:.3g}): "
                                 "only h0 f(s / s_sat) = h* is known")
    else:
        status = "identified"
        msg = (f"{mechanism} at {', '.join(names)}: h0 = {h0:.4g} at {obs[0].speed_rpm:g} rpm, s_sat = {s_sat:.4g} "
               f"um pp ({law} law), q = {q:.3g} 1/s; radii reproduced to {100 * rms:.2g} % rms")
    if status == "identified" and np.all(np.isfinite(factors)):
        msg += f"; 1-sigma factors h0 x/{factors[0]:.3g}, s_sat x/{factors[1]:.3g}"
    ok = status == "identified"
    return SaturationFit(status=status, message=msg, h0=h0 if ok else math.nan,
                         s_sat_um_pp=s_sat if ok else math.nan, q_per_s=q,
                         h0_factor=factors[0] if ok else math.nan, s_sat_factor=factors[1] if ok else math.nan,
                         q_factor=factors[2] if ok else math.nan,
                         predicted_radius_um_pp=pred_r, predicted_period_s=pred_t, diagnostics=diag,
                         **common, **arrays)


def saturation_from_observations(system, observations, mechanism: str, hotspots, *, law: str = "rational"):
    """h0 and s_sat of a diagnosed candidate from the limit circles among its observations.

    Every heat-on :class:`~monitor.diagnosis.candidates.SegmentObservation` labelled
    ``limit_circle`` becomes a :class:`LimitObservation` at its largest probe known to the
    model: radius 2 |b_j| um pp (b is the 0-peak phasor of the rotating part, THEORY.md
    section 7) with 2 b_std_j, period 2 pi / |omega| with its error from omega_std, the
    direction; the growth rate of a growing observation at the same speed that ends before
    the circle (the early part of the same spiral) is attached to it. Returns None when
    there is no limit circle, else :func:`fit_saturation`'s result (the law is assumed:
    the data do not tell the rational from the tanh law).
    """
    known = {p.name for p in system.probes}
    lobs, used_growth = [], set()
    for o in observations:
        if not o.heat_input or o.growth_label != "limit_circle" or not o.omega_rad_s:
            continue
        js = [j for j, p in enumerate(o.probes) if p in known]
        if not js:
            continue
        j = max(js, key=lambda i: abs(o.b[i]))
        per = 2 * math.pi / abs(o.omega_rad_s)
        early = [e for e in observations if e.heat_input and e.growth_label == "growing" and e.alpha_per_s > 0
                 and abs(e.speed_rpm - o.speed_rpm) < 1e-6 and e.t_end <= o.t_start + 1e-6
                 and round(e.speed_rpm, 6) not in used_growth]
        g = max(early, key=lambda e: e.t_end) if early else None
        if g is not None:
            used_growth.add(round(g.speed_rpm, 6))
        lobs.append(LimitObservation(
            speed_rpm=float(o.speed_rpm), probe=o.probes[j], radius_um_pp=2 * abs(o.b[j]), period_s=per,
            direction=o.direction if o.direction in ("forward", "backward") else None,
            growth_per_s=float(g.alpha_per_s) if g is not None else None,
            radius_std_um_pp=2 * float(o.b_std[j]), period_std_s=per * o.omega_std / abs(o.omega_rad_s),
            growth_std_per_s=float(g.alpha_std) if g is not None else None))
    if not lobs:
        return None
    return fit_saturation(system, lobs, mechanism, hotspots=list(hotspots), law=law)
