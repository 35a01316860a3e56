"""Limit cycles of saturating hot spots: where a growing spiral stops, and at what amplitude.

Heat input that saturates with vibration (Eckert et al., section 4.3: the heat ratio
"decreases with increasing vibration level due to non-linear friction and thus
stabilises at a high vibration level")::

    h_j = h0 f(s_j / s_sat),     f(0) = 1,  f non-increasing,                  (1)

    rational:  f(r) = 1 / (1 + r^2)      tanh:  f(r) = tanh(r) / r      or a table

where s_j = 2 |sigma_j| is the forward 1x orbit of hot spot j (um peak to peak) and
sigma_j its forward (rotor-fixed) part (``model.response``). These are the laws of the
slow-time simulator (``saturation_um_pp`` = s_sat, docs/scenario.md).

*Limit cycle.* A bow turning at a constant rate with a constant amplitude,
x_T,HS(t) = Re(a x exp(i nu t)), has constant orbits s_j and so constant heat ratios
h_j; it solves the thermal equation (THEORY.md section 4) exactly when, with those
heat ratios frozen, the thermal eigenproblem (THEORY.md section 6, exact reduced form)

    [(lam I + Q) - diag(h_j q (lam / W)^k) S H(lam) K_R T] x = 0,   lam = i nu   (2)

has a neutral mode (alpha = Re lam = 0) whose own orbits give back the h_j. The
governing mode is the one with the largest growth rate: at the limit cycle every other
thermal mode decays. :func:`limit_cycle` solves (1)-(2) for the orbits s_j by Newton's
method on log s_j (residuals: alpha / q and the mode's orbit ratios against those of
s), started from the threshold shape with f(s / s_sat) = h* / h0 (exact for equal
orbits); a bracketed fixed point (root of alpha_max(s_max) = 0 at fixed orbit ratios,
then new ratios from the eigenvector) is the fallback and the second method the tests
compare against.

*Stability.* For one hot spot the averaged bow equation reads dR/dt = alpha(R) R for
the bow amplitude R (the phase drops out), so the cycle is stable exactly when
d alpha / d s < 0; for several hot spots the same derivative (orbit ratios held) is
the amplitude part of the stability, the criterion the issue asks for.

*Quasi-static closed form* (one hot spot, THEORY.md section 6): alpha(s) =
q (h0 f(s/s_sat) Re G_k - 1), so f(s/s_sat) = h* / h0 with h* = 1 / Re G_k and the
period at the limit cycle is 2 pi / |q Im G_k / Re G_k|; with the rational law
s = s_sat sqrt(h0 / h* - 1). The exact solution here agrees with it to O(q / W).

Amplitudes at the probes are the radius of the limit circle, 2 |z_p| (um pp, the
rotating part of the 1x vector; the measured vector adds the unbalance response, the
centre of the circle). Pure numerics; SI units inside, um pp for orbits and radii.

Examples
--------
>>> from model import load_machine
>>> system = load_machine("tg450")
>>> lc = limit_cycle(system, 3600 * np.pi / 30, "velocity", 6.64, SaturationLaw("rational", 20.0))
>>> lc.status, round(float(lc.heat_ratio_eff[0] / lc.h_star), 2)          # doctest: +SKIP
('limit_cycle', 1.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from .errors import ModelError, SolverError, SpiralwatchError
from .stability import thresholds_at
from .system import RotorSystem
from .system import _readonly as _ro
from .thermal import HeatInput, ReducedProblem, _thermal_reduced, mechanism_name, mechanism_order, thermal_modes

LAWS = ("rational", "tanh", "table")
STATUSES = ("limit_cycle", "below_threshold", "no_threshold", "unbounded", "solver_failed")
RPM = math.pi / 30.0


# ----------------------------------------------------------------------------- the law


@dataclass(frozen=True)
class SaturationLaw:
    """Heat-ratio saturation f(r), r = s / s_sat (Eq. 1 of the module docstring).

    Attributes
    ----------
    kind : {"rational", "tanh", "table"}
        rational: f = 1 / (1 + r^2); tanh: f = tanh(r) / r (the simulator's laws);
        table: piecewise linear through (table_r, table_f), held at its last value
        beyond the last row.
    s_sat_um_pp : float
        s_sat, um pp (> 0): the orbit at which f = 1/2 (rational) or tanh(1) (tanh).
    table_r, table_f : tuple of float
        Only for ``kind="table"``: r strictly increasing from 0, f(0) = 1, f
        non-increasing, >= 0 and below 1 at the end.
    source : str
        Where the law came from (named in error messages).

    Examples
    --------
    >>> SaturationLaw("rational", 20.0).factor(20.0)
    0.5
    """

    kind: str = "rational"
    s_sat_um_pp: float = 20.0
    table_r: tuple = ()
    table_f: tuple = ()
    source: str = ""

    def __post_init__(self):
        where = f" ({self.source})" if self.source else ""
        if self.kind not in LAWS:
            raise ModelError(f"saturation law {self.kind!r}: use one of {', '.join(LAWS)}{where}")
        s = self.s_sat_um_pp
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) or not math.isfinite(s) \
                or s <= 0:
            raise ModelError(f"saturation orbit s_sat={s!r} um pp must be finite and > 0{where}")
        object.__setattr__(self, "s_sat_um_pp", float(s))
        if self.kind != "table":
            if len(self.table_r) or len(self.table_f):
                raise ModelError(f"saturation law {self.kind!r} takes no table{where}")
            return
        r = np.asarray(self.table_r, float)
        f = np.asarray(self.table_f, float)
        if r.ndim != 1 or r.shape != f.shape or len(r) < 2:
            raise ModelError(f"saturation table: need at least 2 rows of (r, f) with as many r as f "
                             f"(got {r.size} r and {f.size} f){where}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(f))):
            raise ModelError(f"saturation table: every r and f must be finite{where}")
        if r[0] != 0:
            raise ModelError(f"saturation table: the first row must be r = 0 (got r = {r[0]:g}){where}")
        if f[0] != 1:
            raise ModelError(f"saturation table: f(0) = {f[0]:g} must be 1 (h0 is the heat ratio at small "
                             f"amplitude){where}")
        bad = np.flatnonzero(np.diff(r) <= 0)
        if bad.size:
            i = int(bad[0])
            raise ModelError(f"saturation table: r must strictly increase, but r = {r[i + 1]:g} (row {i + 2}) "
                             f"follows r = {r[i]:g}{where}")
        rise = np.flatnonzero(np.diff(f) > 0)
        if rise.size:
            i = int(rise[0])
            raise ModelError(f"saturation table: f rises from {f[i]:g} at r = {r[i]:g} to {f[i + 1]:g} at "
                             f"r = {r[i + 1]:g} (row {i + 2}): a saturation law must not increase with "
                             f"amplitude{where}")
        if f[-1] < 0:
            raise ModelError(f"saturation table: f = {f[-1]:g} at r = {r[-1]:g} must be >= 0{where}")
        if f[-1] >= 1:
            raise ModelError(f"saturation table: f stays 1 up to r = {r[-1]:g}: the law does not decrease, so it "
                             f"cannot stop a growing spiral{where}")
        object.__setattr__(self, "table_r", tuple(float(v) for v in r))
        object.__setattr__(self, "table_f", tuple(float(v) for v in f))

    @classmethod
    def table(cls, r, f, s_sat_um_pp: float, source: str = "") -> "SaturationLaw":
        """A tabulated law through (r, f), r = s / s_sat (validated, see the class)."""
        return cls("table", s_sat_um_pp, tuple(np.asarray(r, float).ravel()), tuple(np.asarray(f, float).ravel()),
                   source)

    def factor_r(self, r):
        """f(r) (array or scalar), r = s / s_sat >= 0."""
        r = np.asarray(r, float)
        if self.kind == "rational":
            out = 1.0 / (1.0 + r * r)
        elif self.kind == "tanh":
            small = r < 1e-8
            out = np.where(small, 1.0 - r * r / 3.0, np.tanh(r) / np.where(small, 1.0, r))
        else:
            out = np.interp(r, self.table_r, self.table_f)
        return float(out) if out.ndim == 0 else out

    def factor(self, s_um_pp):
        """f(s / s_sat) for an orbit s in um pp."""
        return self.factor_r(np.asarray(s_um_pp, float) / self.s_sat_um_pp)

    @property
    def floor(self) -> float:
        """inf_r f(r): 0 for rational and tanh, the last table value for a table."""
        return self.table_f[-1] if self.kind == "table" else 0.0

    def inverse_r(self, y: float) -> float:
        """The smallest r with f(r) = y, for floor < y <= 1 (inf when y <= floor)."""
        if not (y <= 1.0):
            raise ModelError(f"saturation factor {y:g} must be <= 1")
        if y <= self.floor:
            return math.inf
        if y == 1.0:
            return 0.0
        if self.kind == "rational":
            return math.sqrt(1.0 / y - 1.0)
        if self.kind == "tanh":  # tanh(r)/r falls from 1 to 0; f(1/y) = y tanh(1/y) < y
            return float(brentq(lambda r: self.factor_r(r) - y, 0.0, 1.0 / y, xtol=1e-14, rtol=1e-14))
        r, f = np.asarray(self.table_r), np.asarray(self.table_f)
        i = int(np.flatnonzero(f <= y)[0])  # first row at or below y (exists: y > floor = f[-1])
        if f[i] == y:
            j = i
            while j > 0 and f[j - 1] == y:
                j -= 1
            return float(r[j])
        return float(r[i - 1] + (f[i - 1] - y) / (f[i - 1] - f[i]) * (r[i] - r[i - 1]))

    def describe(self) -> str:
        law = {"rational": "f = 1/(1 + r^2)", "tanh": "f = tanh(r)/r",
               "table": f"tabulated f(r), {len(self.table_r)} rows"}[self.kind]
        return f"{self.kind} ({law}, r = s / s_sat, s_sat = {self.s_sat_um_pp:g} um pp)"

    def to_dict(self) -> dict:
        d = {"law": self.kind, "s_sat_um_pp": self.s_sat_um_pp}
        if self.kind == "table":
            d["table"] = {"r": list(self.table_r), "f": list(self.table_f)}
        return d


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class LimitCycle:
    """The limit cycle of the governing thermal mode at one speed (or why there is none).

    Attributes
    ----------
    speed_rad_s : float
    status : str
        "limit_cycle"; "below_threshold" (h0 <= h*: the spiral decays to the unbalance
        response); "no_threshold" (no thermal mode grows for any h up to ``h_max``);
        "unbounded" (a table law whose floor keeps h above h*: the spiral keeps growing);
        "solver_failed" (only from :func:`limit_cycles`: the eigensolver failed at that
        speed; the message says why).
    message : str
        One line saying what was found, with the numbers.
    mechanism : str
    h0 : float
        Small-amplitude heat ratio at this speed.
    h_star : float
        Threshold of the governing mode (shared h, Eq. 2 at alpha = 0); NaN if none.
    law : SaturationLaw
    q_per_s : float
    hotspots, probes : tuple of str
    orbit_um_pp : ndarray (m,)
        Forward 1x orbit 2 |sigma_j| of each hot spot on the limit cycle, um pp.
    heat_ratio_eff : ndarray (m,)
        h0 f(s_j / s_sat) on the limit cycle.
    bow_um : ndarray (m,)
        Thermal bow amplitude |w_j| at each hot spot, um (0-peak, rotor axes).
    probe_radius_um_pp : ndarray (n_probes,)
        Radius of the limit circle at each probe, 2 |z_p|, um pp.
    probe_phase_lag_diff_deg : ndarray (n_probes,)
        Phase lag of each probe's rotating part minus that of the largest, deg in (-180, 180].
    eigenvalue : complex
        lambda_T = alpha + i nu of the governing mode on the limit cycle (alpha ~ 0), 1/s.
    omega_rad_s, period_s : float
        Spiral rate nu - W (> 0 forward) and period 2 pi / |omega| on the limit cycle.
    direction : str
        "forward", "backward" or "none".
    dalpha_ds : float
        d alpha / d s_max (1/s per um pp), orbit ratios held.
    stable : bool
        dalpha_ds < 0.
    diagnostics : dict
        Iterations, thermal eigenvalue evaluations, residual alpha, threshold notes.
    """

    speed_rad_s: float
    status: str
    message: str
    mechanism: str
    h0: float
    h_star: float
    law: SaturationLaw
    q_per_s: float
    hotspots: tuple
    probes: tuple
    orbit_um_pp: np.ndarray
    heat_ratio_eff: np.ndarray
    bow_um: np.ndarray
    probe_radius_um_pp: np.ndarray
    probe_phase_lag_diff_deg: np.ndarray
    eigenvalue: complex = complex(math.nan, math.nan)
    omega_rad_s: float = math.nan
    period_s: float = math.nan
    direction: str = "none"
    dalpha_ds: float = math.nan
    stable: bool = False
    diagnostics: dict = field(default_factory=dict)

    @property
    def exists(self) -> bool:
        return self.status == "limit_cycle"

    @property
    def speed_rpm(self) -> float:
        return self.speed_rad_s / RPM

    def radius(self, probe: str) -> float:
        """Limit-circle radius at ``probe`` (um pp); NaN without a limit cycle."""
        if probe not in self.probes:
            raise ModelError(f"probe {probe!r} is not a probe of this result (have: {', '.join(self.probes)})")
        return float(self.probe_radius_um_pp[self.probes.index(probe)])

    def to_dict(self) -> dict:
        def f(x):
            return float(x) if np.isfinite(x) else None

        ok = self.exists
        return {
            "speed_rpm": float(f"{self.speed_rpm:.10g}"),
            "status": self.status,
            "message": self.message,
            "h0": self.h0,
            "h_star": f(self.h_star),
            "orbit_um_pp": {h: f(v) for h, v in zip(self.hotspots, self.orbit_um_pp)},
            "heat_ratio_eff": {h: f(v) for h, v in zip(self.hotspots, self.heat_ratio_eff)},
            "bow_um": {h: f(v) for h, v in zip(self.hotspots, self.bow_um)},
            "probes": {p: {"radius_um_pp": f(r), "phase_lag_diff_deg": f(d)}
                       for p, r, d in zip(self.probes, self.probe_radius_um_pp, self.probe_phase_lag_diff_deg)},
            "alpha_per_s": f(self.eigenvalue.real) if ok else None,
            "omega_rad_s": f(self.omega_rad_s) if ok else None,
            "period_s": f(self.period_s) if ok else None,
            "direction": self.direction if ok else None,
            "dalpha_ds_per_s_per_um_pp": f(self.dalpha_ds) if ok else None,
            "stable": bool(self.stable) if ok else None,
            "diagnostics": {k: v for k, v in self.diagnostics.items() if isinstance(v, (int, float, str, bool))},
        }


@dataclass(frozen=True)
class LimitCycleSweep:
    """Limit cycles over speeds (:func:`limit_cycles`): one :class:`LimitCycle` per speed."""

    speeds_rad_s: np.ndarray
    cycles: tuple
    machine: str
    mechanism: str
    law: SaturationLaw
    q_per_s: float
    hotspots: tuple
    probes: tuple
    h_reference_rpm: float | None = None

    def radius(self, probe: str) -> np.ndarray:
        """Limit-circle radius at ``probe`` over the speeds (um pp; NaN where none)."""
        return np.array([c.radius(probe) for c in self.cycles])

    @property
    def max_orbit_um_pp(self) -> np.ndarray:
        return np.array([np.max(c.orbit_um_pp) if len(c.orbit_um_pp) else math.nan for c in self.cycles])

    def to_dict(self) -> dict:
        return {
            "machine": self.machine,
            "mechanism": self.mechanism,
            "saturation": self.law.to_dict(),
            "q_per_s": self.q_per_s,
            "hotspots": list(self.hotspots),
            "probes": list(self.probes),
            "h_reference_rpm": self.h_reference_rpm,
            "results": [c.to_dict() for c in self.cycles],
        }


@dataclass(frozen=True)
class LimitCycleComparison:
    """Limit cycle before and after a modification at one speed (:func:`compare_limit_cycles`).

    Attributes
    ----------
    before, after : LimitCycle
    orbit_ratio : float
        Largest hot-spot orbit after / before; 0 when the modification puts h below the
        threshold (no limit cycle after: the thermal part decays), NaN when undefined.
    probe_ratio : dict probe -> float
        Limit-circle radius after / before at each probe the two machines share.
    message : str
    """

    before: LimitCycle
    after: LimitCycle
    orbit_ratio: float
    probe_ratio: dict
    message: str

    def to_dict(self) -> dict:
        def f(x):
            return float(x) if np.isfinite(x) else None

        return {"before": self.before.to_dict(), "after": self.after.to_dict(), "orbit_ratio": f(self.orbit_ratio),
                "probe_ratio": {k: f(v) for k, v in self.probe_ratio.items()}, "message": self.message}


# ----------------------------------------------------------------------------- numerics


def mode_amplitudes(prob: ReducedProblem, probe_c: np.ndarray, lam: complex, x: np.ndarray):
    """(sigma, w, z) of a thermal shape x at lam: hot-spot forward orbits, bows, probe phasors.

    x_rot = H(lam) K_R T x; sigma_j = (1/2) [1, i] S_j x_rot; w_j = (1/2) [1, i] x_j;
    z_p = c_p^T x_rot (complex 0-peak amplitudes per unit shape, model.response).
    """
    E, _, Y = prob.E(lam, derivative=False)
    hs = E @ x
    sigma = 0.5 * (hs[0::2] + 1j * hs[1::2])
    w = 0.5 * (x[0::2] + 1j * x[1::2])
    z = probe_c @ (Y @ x) if len(probe_c) else np.zeros(0, complex)
    return sigma, w, z


class _Problem:
    """The governing thermal mode at one speed with every hot spot's h saturated by its orbit."""

    def __init__(self, system, prob, probe_c, mechanism, h0, law, q):
        self.system, self.prob, self.probe_c = system, prob, probe_c
        self.W, self.names = prob.speed, prob.names
        self.mech, self.k, self.h0, self.law, self.q = mechanism, mechanism_order(mechanism), h0, law, q
        self.evaluations = 0

    def heat(self, orbits):
        """h_j = h0 f(s_j / s_sat) (Eq. 1)."""
        return self.h0 * np.atleast_1d(np.asarray(self.law.factor(orbits), float))

    def mode(self, orbits):
        """(alpha, lam, sigma, w, z) of the governing mode for hot-spot orbits ``orbits`` (um pp)."""
        scale = self.q / self.W ** (self.k + 1)
        inputs = [HeatInput(nm, self.mech, self.q, float(hj) * scale) for nm, hj in zip(self.names, self.heat(orbits))]
        self.evaluations += 1
        tm = _thermal_reduced(self.system, self.W, tuple(inputs), prob=self.prob)  # shares prob's LU cache
        i = int(np.argmax(tm.alpha_per_s))
        lam = complex(tm.eigenvalues[i])
        sigma, w, z = mode_amplitudes(self.prob, self.probe_c, lam, np.asarray(tm.hotspot_shape[i]))
        return lam.real, lam, sigma, w, z

    def alpha(self, s_max, ratios):
        return self.mode(s_max * ratios)[0]


def _bracket(fun, s0, s_hi_limit):
    """(lo, hi) with fun(lo) > 0 >= fun(hi), searching geometrically from s0; None if fun stays > 0."""
    if fun(s0) > 0:
        lo, s = s0, s0
        while s < s_hi_limit:
            s = min(s * 1.6, s_hi_limit)
            if fun(s) <= 0:
                return lo, s
            lo = s
        return None
    hi, s = s0, s0
    for _ in range(200):
        s /= 1.6
        if fun(s) > 0:
            return s, hi
        hi = s
    raise SpiralwatchError(f"limit cycle: the growth rate stays <= 0 down to an orbit of {s:.3g} um pp "
                           "although h0 exceeds the threshold")


def _solve_newton(pr: _Problem, ratios, s_guess, tol, maxit=25):
    """Newton on log s_j: alpha / q = 0 and the orbit ratios of the mode = those of s.

    Unknowns x_j = log s_j (m); residuals R_0 = alpha(s) / q and, for j != j0 (the
    largest hot spot), R_j = (x_j - x_j0) - log(|sigma_j| / |sigma_j0|). Jacobian by
    forward differences (m + 1 evaluations per step). Returns (s_max, ratios, steps) or
    None when it does not converge (the caller falls back to the fixed point).
    """
    m = len(ratios)
    j0 = int(np.argmax(ratios))
    others = [j for j in range(m) if j != j0]

    def residual(x):
        alpha, _, sigma, _, _ = pr.mode(np.exp(x))
        ls = np.log(np.abs(sigma))
        return np.array([alpha / pr.q] + [(x[j] - x[j0]) - (ls[j] - ls[j0]) for j in others])

    x = np.log(s_guess * ratios)
    R = residual(x)
    for it in range(1, maxit + 1):
        J = np.empty((m, m))
        dx = 1e-6
        for j in range(m):
            e = np.zeros(m)
            e[j] = dx
            J[:, j] = (residual(x + e) - R) / dx
        try:
            step = -np.linalg.solve(J, R)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(step)):
            return None
        step *= min(1.0, 0.5 / max(float(np.max(np.abs(step))), 1e-300))  # at most a factor e^0.5 per step
        for _ in range(8):  # backtrack while the residual grows
            Rn = residual(x + step)
            if np.linalg.norm(Rn) < np.linalg.norm(R) or np.linalg.norm(Rn) < 1e-12:
                break
            step *= 0.5
        else:
            return None
        x, R = x + step, Rn
        if float(np.max(np.abs(step))) <= tol and float(np.max(np.abs(R))) <= max(tol, 1e-10):
            s = np.exp(x)
            return float(np.max(s)), s / np.max(s), it
    return None


def _solve_fixed_point(pr: _Problem, ratios, s_guess, tol, s_limit):
    """Root of alpha(s_max) = 0 at fixed orbit ratios (bracketed), then new ratios; repeat.

    Robust (each inner solve is bracketed) but linearly convergent. Returns (s_max,
    ratios, updates) or None when alpha stays > 0 up to ``s_limit`` (no limit cycle).
    """
    for outer in range(1, 101):
        fun = lambda s: pr.alpha(s, ratios)  # noqa: E731
        br = _bracket(fun, s_guess, s_limit / max(float(np.min(ratios)), 1e-12))
        if br is None:
            return None
        s = float(brentq(fun, br[0], br[1], xtol=tol * br[0], rtol=max(tol, 4 * np.finfo(float).eps)))
        sigma = pr.mode(s * ratios)[2]
        new = np.abs(sigma) / np.max(np.abs(sigma))
        change = float(np.max(np.abs(new - ratios)))
        ratios, s_guess = new, s
        if change <= tol:
            return s, ratios, outer
    raise SpiralwatchError(f"limit cycle at {pr.W / RPM:.6g} rpm: the orbit ratios between hot spots did not "
                           f"settle after 100 updates (last change {change:.3g})")


def _nan_result(status, message, *, speed, mechanism, h0, h_star, law, q, names, probes, diagnostics):
    m, npr = len(names), len(probes)
    nan_m, nan_p = _ro(np.full(m, np.nan)), _ro(np.full(npr, np.nan))
    return LimitCycle(speed_rad_s=float(speed), status=status, message=message, mechanism=mechanism, h0=float(h0),
                      h_star=float(h_star), law=law, q_per_s=float(q), hotspots=tuple(names), probes=tuple(probes),
                      orbit_um_pp=nan_m, heat_ratio_eff=nan_m, bow_um=nan_m, probe_radius_um_pp=nan_p,
                      probe_phase_lag_diff_deg=nan_p, diagnostics=diagnostics)


def limit_cycle(system: RotorSystem, speed: float, mechanism: str, h0: float, law: SaturationLaw, *,
                q: float = 1e-3, hotspots=None, h_max: float = 1e4, tol: float = 1e-9,
                method: str = "newton") -> LimitCycle:
    """Limit cycle of the governing thermal mode for h = h0 f(s / s_sat) at spin speed W.

    Solves Eqs. 1-2 of the module docstring: the amplitude at which the largest thermal
    growth rate, with every hot spot's heat ratio saturated by its own orbit, is zero.

    Parameters
    ----------
    system : RotorSystem
    speed : float
        Spin speed W, rad/s (> 0).
    mechanism : str
        "displacement", "velocity" or "acceleration" (h = p W/q, p W^2/q, p W^3/q).
    h0 : float
        Small-amplitude heat ratio (>= 0), shared by the hot spots.
    law : SaturationLaw
        f and s_sat (um pp).
    q : float
        Dissipation rate, 1/s (> 0); the amplitude depends on it only weakly, the
        period is proportional to it.
    hotspots : sequence of str, optional
        Active hot spots (default: all the machine declares).
    h_max : float
        Largest threshold searched (raised to 10 h0 when h0 is larger).
    tol : float
        Relative tolerance on the orbits.
    method : {"newton", "fixed-point"}
        Newton on the log orbits (default; falls back to the fixed point, recorded in
        ``diagnostics``), or the bracketed fixed point on the orbit ratios.

    Returns
    -------
    LimitCycle
        ``status`` says whether there is one; below the threshold, at speeds where no
        thermal mode can grow, and for a table law that never saturates enough the
        result says so (NaN amplitudes) instead of raising.

    Raises
    ------
    ModelError
        Bad speed, h0, q or law (the law validates itself), unknown hot spot.
    """
    if not isinstance(law, SaturationLaw):
        raise ModelError(f"law must be a SaturationLaw, not {type(law).__name__}")
    speed = float(speed)
    if not (math.isfinite(speed) and speed > 0):
        raise ModelError(f"limit cycle: speed={speed} rad/s must be finite and > 0")
    if not (math.isfinite(h0) and h0 >= 0):
        raise ModelError(f"limit cycle: heat ratio h0={h0} must be finite and >= 0")
    if not (math.isfinite(q) and q > 0):
        raise ModelError(f"limit cycle: q={q} 1/s must be finite and > 0")
    mechanism = mechanism_name(mechanism)
    names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
    if not names:
        raise ModelError(f"machine {system.name!r} declares no hot spots: no limit cycle")
    probes = tuple(p.name for p in system.probes)
    probe_c = np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))
    rpm = speed / RPM
    h_max = max(float(h_max), 10.0 * h0)
    prob = ReducedProblem(system, speed, names)
    h_star_all, omega_star, shapes, notes = thresholds_at(prob, mechanism, q, h_max)
    h_star = float(h_star_all[0])
    common = dict(speed=speed, mechanism=mechanism, h0=h0, h_star=h_star, law=law, q=q, names=names, probes=probes)
    diag = {"threshold_notes": "; ".join(notes)} if notes else {}
    if not math.isfinite(h_star):
        return _nan_result("no_threshold", f"{rpm:.6g} rpm: no thermal mode of {', '.join(names)} grows for any "
                           f"{mechanism} heat ratio up to {h_max:g}: no spiral, no limit cycle",
                           diagnostics=diag, **common)
    if h0 <= h_star:
        return _nan_result("below_threshold", f"{rpm:.6g} rpm: h0 = {h0:.4g} is at or below the threshold "
                           f"h* = {h_star:.4g}: the spiral decays to the unbalance response, no limit cycle",
                           diagnostics=diag, **common)
    pr = _Problem(system, prob, probe_c, mechanism, h0, law, q)
    sigma = mode_amplitudes(prob, probe_c, 1j * (speed + omega_star[0]), shapes[0])[0]
    ratios = np.abs(sigma) / np.max(np.abs(sigma))
    r0 = law.inverse_r(h_star / h0)
    if math.isinf(r0):
        return _nan_result("unbounded", f"{rpm:.6g} rpm: h0 f = {h0 * law.floor:.4g} stays above the threshold "
                           f"h* = {h_star:.4g} at every orbit (the law's floor f = {law.floor:g}): the spiral keeps "
                           "growing, no limit cycle", diagnostics=diag, **common)
    s_guess = max(r0, 1e-6) * law.s_sat_um_pp  # exact when the hot spots' orbits are equal
    if method not in ("newton", "fixed-point"):
        raise ModelError(f"limit cycle: unknown method {method!r}; use 'newton' or 'fixed-point'")
    sol = _solve_newton(pr, ratios, s_guess, tol) if method == "newton" else None
    diag["method"] = "newton" if sol is not None else "fixed-point"
    if sol is None:
        if method == "newton":
            diag["fallback"] = "newton did not converge"
        # beyond this every orbit sees the floor of a table law; rational and tanh have no floor
        s_limit = law.s_sat_um_pp * (law.table_r[-1] if law.kind == "table" else 1e6)
        sol = _solve_fixed_point(pr, ratios, s_guess, tol, s_limit)
        if sol is None:
            return _nan_result("unbounded", f"{rpm:.6g} rpm: the governing mode still grows where the law is at "
                               f"its floor f = {law.floor:g}: no limit cycle", diagnostics=diag, **common)
    s, ratios, steps = sol
    alpha, lam, sigma, w, z = pr.mode(s * ratios)
    scale = s / (2.0 * np.max(np.abs(sigma)))  # um per unit shape: largest orbit 2|sigma| = s
    d = 1e-4 * s
    slope = (pr.alpha(s + d, ratios) - pr.alpha(s - d, ratios)) / (2 * d)
    radius = 2.0 * np.abs(z) * scale
    lag = -np.angle(z, deg=True)
    lag_diff = (lag - lag[int(np.argmax(radius))] + 180.0) % 360.0 - 180.0 if len(z) else lag
    lag_diff = np.where(lag_diff == -180.0, 180.0, lag_diff)
    omega = lam.imag - speed
    turns = abs(omega) > 1e-12 * speed
    period = 2 * math.pi / abs(omega) if turns else math.inf
    direction = ("forward" if omega > 0 else "backward") if turns else "none"
    stable = bool(slope < 0)
    orbit = 2.0 * np.abs(sigma) * scale
    diag.update({"steps": int(steps), "evaluations": pr.evaluations, "alpha_residual_per_s": float(alpha)})
    msg = (f"{rpm:.6g} rpm: {'stable' if stable else 'UNSTABLE'} limit cycle, largest hot-spot orbit "
           f"{np.max(orbit):.4g} um pp (h0 = {h0:.4g} saturated to h* = {h_star:.4g}), {direction} spiral, period "
           f"{period / 60:.4g} min")
    return LimitCycle(
        speed_rad_s=speed, status="limit_cycle", message=msg, mechanism=mechanism, h0=float(h0), h_star=h_star,
        law=law, q_per_s=float(q), hotspots=tuple(names), probes=probes, orbit_um_pp=_ro(orbit),
        heat_ratio_eff=_ro(pr.heat(orbit)), bow_um=_ro(np.abs(w) * scale), probe_radius_um_pp=_ro(radius),
        probe_phase_lag_diff_deg=_ro(lag_diff), eigenvalue=lam, omega_rad_s=float(omega), period_s=float(period),
        direction=direction, dalpha_ds=float(slope), stable=stable, diagnostics=diag,
    )


def heat_ratio_at(h0: float, speed: float, mechanism: str, reference_speed: float | None = None) -> float:
    """h0 at spin speed W: held (``reference_speed`` None) or h0 (W / W_ref)^(k+1) with p held."""
    if reference_speed is None:
        return float(h0)
    if not (math.isfinite(reference_speed) and reference_speed > 0):
        raise ModelError(f"reference speed {reference_speed} rad/s for h0 must be finite and > 0")
    return float(h0) * (speed / reference_speed) ** (mechanism_order(mechanism) + 1)


def limit_cycles(system: RotorSystem, speeds, mechanism: str, h0: float, law: SaturationLaw, *, q: float = 1e-3,
                 hotspots=None, h_reference_speed: float | None = None, h_max: float = 1e4,
                 progress=None) -> LimitCycleSweep:
    """:func:`limit_cycle` at each speed (rad/s).

    ``h_reference_speed`` (rad/s): h0 is the heat ratio at that speed and p is held, so
    h0(W) = h0 (W / W_ref)^(k+1) (THEORY.md section 9); without it h0 is held at every
    speed (as ``model eig`` and ``model chart`` do).
    """
    speeds = np.atleast_1d(np.asarray(speeds, float))
    if speeds.size == 0:
        raise ModelError("limit cycles: no speeds given")
    out = []
    for n, W in enumerate(speeds):
        h = heat_ratio_at(h0, W, mechanism, h_reference_speed)
        try:
            out.append(limit_cycle(system, W, mechanism, h, law, q=q, hotspots=hotspots, h_max=h_max))
        except SolverError as err:  # one speed the eigensolver cannot do does not end the sweep
            names = [x.name for x in system.hotspots] if hotspots is None else list(hotspots)
            out.append(_nan_result("solver_failed", f"{W / RPM:.6g} rpm: {err}", speed=W,
                                   mechanism=mechanism_name(mechanism), h0=h, h_star=math.nan, law=law, q=q,
                                   names=names, probes=tuple(p.name for p in system.probes), diagnostics={}))
        if progress is not None:
            progress(n + 1, len(speeds))
    first = out[0]
    return LimitCycleSweep(speeds_rad_s=_ro(speeds), cycles=tuple(out), machine=system.name,
                           mechanism=mechanism_name(mechanism), law=law, q_per_s=float(q), hotspots=first.hotspots,
                           probes=first.probes,
                           h_reference_rpm=None if h_reference_speed is None else h_reference_speed / RPM)


def compare_limit_cycles(before: RotorSystem, after: RotorSystem, speed: float, mechanism: str, h0: float,
                         law: SaturationLaw, *, q: float = 1e-3, hotspots=None, heat_factor_after: float = 1.0,
                         h_max: float = 1e4) -> LimitCycleComparison:
    """Limit-cycle amplitude before and after a modification, as ratios (Eckert et al., section 4.5).

    The same heat input (h0, law, q; after a brush change h0 times ``heat_factor_after``)
    on both machines at spin speed W (rad/s): the paper's "the vibration level is
    expected to drop to less than 30 % of the original value" is ``orbit_ratio`` (and
    ``probe_ratio`` at the probes) for tg450 -> tg450-modified at 3600 rpm.
    """
    if not (math.isfinite(heat_factor_after) and heat_factor_after >= 0):
        raise ModelError(f"heat factor {heat_factor_after} must be finite and >= 0")
    b = limit_cycle(before, speed, mechanism, h0, law, q=q, hotspots=hotspots, h_max=h_max)
    a = limit_cycle(after, speed, mechanism, h0 * heat_factor_after, law, q=q, hotspots=hotspots, h_max=h_max)
    rpm = speed / RPM
    shared = [p for p in b.probes if p in a.probes]
    if not b.exists:
        return LimitCycleComparison(b, a, math.nan, {p: math.nan for p in shared},
                                    f"before: {b.message}; no ratio without a limit cycle before the change")
    if a.status in ("below_threshold", "no_threshold"):
        return LimitCycleComparison(b, a, 0.0, {p: 0.0 for p in shared},
                                    f"{rpm:.6g} rpm: after the change h0 = {a.h0:.4g} is below the threshold "
                                    f"h* = {a.h_star:.4g} (before {b.h_star:.4g}): no limit cycle, the spiral decays "
                                    "(ratio 0 of the thermal part)" if a.status == "below_threshold" else
                                    f"{rpm:.6g} rpm: after the change no thermal mode grows: ratio 0 of the thermal part")
    if not a.exists:
        return LimitCycleComparison(b, a, math.nan, {p: math.nan for p in shared}, f"after: {a.message}")
    ratio = float(np.max(a.orbit_um_pp) / np.max(b.orbit_um_pp))
    pr = {p: a.radius(p) / b.radius(p) if b.radius(p) > 0 else math.nan for p in shared}
    msg = (f"{rpm:.6g} rpm: limit-cycle hot-spot orbit {np.max(b.orbit_um_pp):.4g} -> {np.max(a.orbit_um_pp):.4g} "
           f"um pp, {100 * ratio:.3g} % of the original (threshold h* {b.h_star:.4g} -> {a.h_star:.4g}, "
           f"h0 = {h0:.4g}, {law.describe()})")
    return LimitCycleComparison(b, a, ratio, pr, msg)
