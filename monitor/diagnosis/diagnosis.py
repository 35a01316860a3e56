"""Diagnosis: which hot spot and which heat-input mechanism explain a measured spiral.

Pure numerics over the model (THEORY.md section 9; Eckert et al., section 4.4). The input
is one :class:`SegmentObservation` per steady-speed segment with a tracked spiral
z_j(t) = c_j + b_j exp((alpha + i omega) t) (probe j); the output a :class:`Diagnosis`:
a ranking of candidates (hot spot or hot-spot group x mechanism, plus "none of these")
with probabilities and the evidence behind each, an identifiability verdict with its
reason, and for the winner the stability margin, the speed ranges where spirals grow and
the governing rotor mode.

Likelihood model (docs/diagnosis.md gives the derivation)
---------------------------------------------------------
For candidate c = (hot spots H, mechanism k) and a segment at speed W, the measured
thermal eigenvalue lam = alpha + i (W + omega) must be a root of the exact reduced
problem (THEORY.md section 6)

    F(lam) x = [(lam + u) I + Q0 - v (lam / W)^k E_H(lam)] x = 0,   u = q, v = h q,

with Q0 = [[0, W], [-W, 0]] per hot spot and E_H = S H(lam) K_R T restricted to H. At
the measured lam this is one complex equation in two real unknowns (u, v): solved by
Newton from the quasi-static closed form lam - iW = -u + v G_k (one banded LU per
segment serves every candidate). Then

* feasibility: u = q > 0 and v = h q > 0 (direction and growth, the paper's Table 3);
  an infeasible segment costs the Mahalanobis distance chi^2 of (u, v) to the
  quadrant, with the (u, v) covariance propagated from alpha_std, omega_std and a
  relative model error of the eigenvalue (``eig_model_error``);
* cross-speed consistency: theta_s = (ln q_s, ln h_s) must equal
  (ln q0, ln p0 + (k + 1) ln W_s - ln q0) for one physical (p0, q0), up to a random
  effect of ``random_effect`` (ln units) per segment; the weighted least-squares fit of
  (ln q0, ln p0) gives chi^2_cross. A limit circle (saturated heat input) constrains q
  only, and the linear h predicted there must not lie below the threshold it sits at;
* q and h within the plausible ranges (soft edges, ``edge_width`` in ln units);
* probe pattern: b_j = A phi_j (phi the hot-spot mode at the probes, A complex free),
  complex Gaussian errors b_std_j with a relative model error ``pattern_model_error``
  and a floor ``pattern_floor`` x max|b|: chi^2 = sum |b_j - A phi_j|^2 / sigma_j^2;
* groups of hot spots: the matched thermal mode must be the dominant one.

log L_c = -chi^2_cross / 2 - sum (infeasible chi^2) / 2 - sum chi^2_pattern - penalties.
Every candidate has the same free parameters (q0, p0 and one complex A per segment),
so these profile likelihoods compare fairly. "None of these" fits everything exactly but
has 2 free eigenvalue parameters per segment and a free complex ratio per extra probe:
it pays ``none_penalty`` per additional real parameter (AIC for 1.0). Probabilities:
P_c ~ prior_c exp(temperature log L_c), calibrated on benchmarks/bench_diagnosis.py.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla
from scipy.stats import chi2 as _chi2

from spiralwatch_errors import ModelError, SolverError, SpiralwatchError
from model.thermal import MECHANISMS, ReducedProblem, _Q, _small_eig, mechanism_name, mechanism_order

RPM = math.pi / 30.0
NONE = "none of these"
GROWTH_LABELS = ("growing", "decaying", "limit_circle", "saturating")

__all__ = [
    "Candidate", "CandidateResult", "Diagnosis", "DiagnosisError", "DiagnosisSettings", "Evidence",
    "NONE", "SegmentObservation", "SegmentFit", "WinnerSummary", "candidates", "diagnose", "summarize_winner",
]


class DiagnosisError(SpiralwatchError, ValueError):
    """The observations cannot be diagnosed as given (malformed, or no usable segment)."""


def _finite(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


# =========================================================================== input


@dataclass(frozen=True)
class SegmentObservation:
    """A tracked spiral on one steady-speed segment.

    Attributes
    ----------
    speed_rpm : float
    t_start, t_end : float
        Segment time span, s (any origin).
    alpha_per_s, alpha_std : float
        Growth rate of the rotating part and its standard error, 1/s.
    omega_rad_s, omega_std : float
        Spiral rate nu - W (> 0 forward) and its standard error, rad/s.
    turns_observed : float
        Turns of the vector during the segment, |omega| (t_end - t_start) / 2 pi.
    probes : tuple of str
        Probe names (as in the machine file) of the rotating parts ``b``.
    b : tuple of complex
        Rotating part b_j of each probe at a common reference time, um (any common
        scale; only ratios between probes are used).
    b_std : tuple of float
        Standard error of each b_j as a complex number (E|b_hat - b|^2 = b_std^2), um.
    growth : str, optional
        "growing", "decaying", "limit_circle" (heat input saturated at the threshold) or
        "saturating" (still growing, but the heat input already falls with the amplitude:
        the h it implies is a lower bound of the linear one); derived from alpha when None.
    alpha_omega_corr : float
        Correlation coefficient of the alpha and omega errors (default 0).
    label : str
        Free text (e.g. the time span) used in reports.
    heat_input : bool
        False for a segment after the heat input stopped (brushes lifted): the bow then
        decays fixed in the rotor, lambda = -q + iW exactly, so the vector returns along a
        straight line and alpha = -q measures the dissipation directly (no turns needed).
    """

    speed_rpm: float
    t_start: float
    t_end: float
    alpha_per_s: float
    alpha_std: float
    omega_rad_s: float
    omega_std: float
    turns_observed: float
    probes: tuple = ()
    b: tuple = ()
    b_std: tuple = ()
    growth: str | None = None
    alpha_omega_corr: float = 0.0
    label: str = ""
    heat_input: bool = True

    def __post_init__(self):
        for key in ("speed_rpm", "t_start", "t_end", "alpha_per_s", "omega_rad_s", "turns_observed"):
            v = getattr(self, key)
            if _finite(v) is None:
                raise DiagnosisError(f"segment observation: {key}={v!r} must be a finite number")
            object.__setattr__(self, key, float(v))
        for key in ("alpha_std", "omega_std"):
            v = _finite(getattr(self, key))
            if v is None or v <= 0:
                raise DiagnosisError(f"segment observation: {key}={getattr(self, key)!r} must be finite and > 0")
            object.__setattr__(self, key, v)
        if self.speed_rpm <= 0:
            raise DiagnosisError(f"segment observation: speed_rpm={self.speed_rpm} must be > 0")
        probes = tuple(str(p) for p in self.probes)
        b = tuple(complex(x) for x in self.b)
        bs = tuple(float(x) for x in self.b_std)
        if not (len(probes) == len(b) == len(bs)):
            raise DiagnosisError(
                f"segment observation at {self.speed_rpm:g} rpm: probes ({len(probes)}), b ({len(b)}) and "
                f"b_std ({len(bs)}) must have the same length"
            )
        if len(set(probes)) != len(probes):
            raise DiagnosisError(f"segment observation at {self.speed_rpm:g} rpm: a probe is listed twice: {probes}")
        for p, x, s in zip(probes, b, bs):
            if not (math.isfinite(x.real) and math.isfinite(x.imag)) or not math.isfinite(s) or s < 0:
                raise DiagnosisError(
                    f"segment observation at {self.speed_rpm:g} rpm, probe {p!r}: b={x} and b_std={s} must be "
                    "finite (b_std >= 0)"
                )
        object.__setattr__(self, "probes", probes)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "b_std", bs)
        if self.growth is not None:
            g = str(self.growth).replace(" ", "_").replace("-", "_").lower()
            g = {"limit": "limit_circle", "limit_cycle": "limit_circle", "steady": "limit_circle",
                 "stable": "limit_circle"}.get(g, g)
            if g not in GROWTH_LABELS:
                raise DiagnosisError(f"segment observation: growth={self.growth!r}; use one of {GROWTH_LABELS}")
            object.__setattr__(self, "growth", g)
        r = _finite(self.alpha_omega_corr)
        if r is None or abs(r) >= 1:
            raise DiagnosisError(f"segment observation: alpha_omega_corr={self.alpha_omega_corr!r} must be in (-1, 1)")
        object.__setattr__(self, "alpha_omega_corr", r)

    @property
    def speed_rad_s(self) -> float:
        return self.speed_rpm * RPM

    @property
    def direction(self) -> str:
        return "forward" if self.omega_rad_s > 0 else "backward" if self.omega_rad_s < 0 else "none"

    @property
    def growth_label(self) -> str:
        """The given label, else growing / decaying when alpha is 2 sigma off zero, else limit_circle."""
        if not self.heat_input:
            return "heat_off"
        if self.growth is not None:
            return self.growth
        if self.alpha_per_s > 2 * self.alpha_std:
            return "growing"
        if self.alpha_per_s < -2 * self.alpha_std:
            return "decaying"
        # alpha consistent with zero: a limit circle only if measured precisely enough
        return "limit_circle" if 2 * self.alpha_std < 0.25 * abs(self.omega_rad_s) else "undetermined"

    def to_dict(self) -> dict:
        return {
            "speed_rpm": self.speed_rpm,
            "t_start": self.t_start,
            "t_end": self.t_end,
            "alpha_per_s": self.alpha_per_s,
            "alpha_std": self.alpha_std,
            "omega_rad_s": self.omega_rad_s,
            "omega_std": self.omega_std,
            "period_min": (2 * math.pi / abs(self.omega_rad_s) / 60.0) if self.omega_rad_s else None,
            "turns_observed": self.turns_observed,
            "direction": self.direction,
            "growth": self.growth_label,
            "probes": list(self.probes),
            "b": {p: [x.real, x.imag] for p, x in zip(self.probes, self.b)},
            "b_std": dict(zip(self.probes, self.b_std)),
            "label": self.label,
            "heat_input": self.heat_input,
        }


@dataclass(frozen=True)
class DiagnosisSettings:
    """Tuning of the likelihood (defaults calibrated by benchmarks/bench_diagnosis.py)."""

    q_range: tuple = (1e-5, 5e-2)          # plausible dissipation rate, 1/s
    h_range: tuple = (1e-3, 1e3)           # plausible dimensionless heat ratio
    edge_width: float = 0.5                # soft edges of both ranges, ln units
    eig_model_error: float = 0.03          # relative error of the model eigenvalue shift |lam - iW|
    random_effect: tuple = (0.1, 0.1)      # between-segment spread of ln q and ln p
    pattern_model_error: float = 0.10      # relative error of the model's probe pattern
    pattern_floor: float = 0.02            # error floor, fraction of the largest |b|
    none_penalty: float = 1.0              # log-likelihood cost per extra free parameter of "none"
    none_prior: float = 0.05
    temperature: float = 1.0
    dominance_penalty: float = 4.0         # matched mode of a group is not the dominant one
    min_turns: float = 0.25
    ambiguity_ratio: float = 3.0           # winner must beat the runner-up by this factor
    min_probability: float = 0.5
    groups: str = "auto"                   # "auto": hot spots named STEM1, STEM2 form a group; "none"


# =========================================================================== candidates


@dataclass(frozen=True)
class Candidate:
    """One explanation: hot spots active together (shared h, q) and a mechanism."""

    hotspots: tuple
    mechanism: str
    family: str  # location family label: a group and its members share it

    @property
    def location(self) -> str:
        return "+".join(self.hotspots)

    @property
    def key(self) -> str:
        return f"{self.location} / {self.mechanism}"


_KINDS = (
    (r"slip|\bsr\d*\b|^sr|brush|collector", "slip rings", "slip ring"),
    (r"journal|bearing|\bbrg", "journal bearings", "journal bearing"),
    (r"seal|labyrinth|gland|drum|packing", "seals", "seal"),
    (r"coupling", "couplings", "coupling"),
)


def describe_location(names) -> str | None:
    """A plain-words kind guessed from hot-spot names ("slip rings", "seal", ...), or None."""
    names = list(names)
    for pat, plural, single in _KINDS:
        if names and all(re.search(pat, n, re.IGNORECASE) for n in names):
            return plural if len(names) > 1 else single
    return None


def _stem(name: str) -> str:
    return re.sub(r"[\s_\-#.]*\d+[a-zA-Z]?$", "", name).strip()


def hotspot_families(names, groups="auto") -> list[tuple]:
    """Location families: tuples of hot-spot names (a named series like SR1, SR2 is one family).

    ``groups`` is "auto" (names that differ only in a trailing number form a family),
    "none" (every hot spot alone) or a list of tuples of names (explicit families; the
    rest alone).
    """
    names = list(names)
    if groups == "none":
        return [(n,) for n in names]
    if groups == "auto":
        fam: dict = {}
        for n in names:
            s = _stem(n)
            key = s if s and s != n else n
            fam.setdefault(key, []).append(n)
        return [tuple(v) for v in fam.values()]
    out, used = [], set()
    for g in groups:
        g = (g,) if isinstance(g, str) else tuple(g)
        unknown = [n for n in g if n not in names]
        if unknown:
            raise DiagnosisError(f"hot-spot group {g}: unknown hot spot(s) {unknown}; known: {names}")
        out.append(g)
        used.update(g)
    out += [(n,) for n in names if n not in used]
    return out


def candidates(system, mechanisms=None, hotspots=None, groups="auto") -> list[Candidate]:
    """Every hot spot (and every multi-member family together) times every mechanism."""
    names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
    for n in names:
        system.hotspot(n)
    if not names:
        raise DiagnosisError(f"machine {system.name!r} declares no hot spots: nothing to diagnose")
    mechs = tuple(MECHANISMS) if mechanisms is None else tuple(mechanism_name(m) for m in mechanisms)
    out = []
    for fam in hotspot_families(names, groups):
        label = "+".join(fam)
        locs = [fam] if len(fam) == 1 else [fam] + [(n,) for n in fam]
        for mech in mechs:
            for loc in locs:
                out.append(Candidate(tuple(loc), mech, label))
    return out


# =========================================================================== results


@dataclass(frozen=True)
class Evidence:
    """One test of a candidate: name, passed (True / False / None = void), value, detail."""

    test: str
    passed: bool | None
    value: float | None
    detail: str

    def to_dict(self) -> dict:
        return {"test": self.test, "passed": self.passed, "value": _finite(self.value), "detail": self.detail}


@dataclass(frozen=True)
class SegmentFit:
    """A candidate at one segment: the (q, h) the measured eigenvalue implies."""

    speed_rpm: float
    q: float            # implied dissipation rate u (may be <= 0: infeasible)
    h: float | None     # implied heat ratio v / u (None when u <= 0)
    v: float            # h q
    feasible: bool
    infeasible_chi2: float
    loop_gain: complex  # quasi-static G_k of the matched mode
    dominant: bool
    pattern_chi2: float | None
    pattern_dof: int
    pattern_probes: tuple
    model_pattern: tuple  # model phasors at pattern_probes scaled to the data (A phi_j)
    uv_cov: tuple        # covariance of (u, v) = (q, h q) from the measurement errors
    shape: tuple = ()    # hot-spot shape x_T (complex, 2 per hot spot)

    def to_dict(self) -> dict:
        return {
            "speed_rpm": self.speed_rpm,
            "q_per_s": _finite(self.q),
            "h": _finite(self.h),
            "feasible": self.feasible,
            "infeasible_chi2": _finite(self.infeasible_chi2),
            "loop_gain": [self.loop_gain.real, self.loop_gain.imag],
            "dominant_mode": self.dominant,
            "pattern_chi2": _finite(self.pattern_chi2),
            "pattern_dof": self.pattern_dof,
            "model_pattern": {p: [z.real, z.imag] for p, z in zip(self.pattern_probes, self.model_pattern)},
        }


@dataclass(frozen=True)
class CandidateResult:
    """A ranked candidate: probability, parameters and evidence."""

    candidate: Candidate | None  # None for "none of these"
    probability: float
    log_likelihood: float
    q: float | None           # global dissipation rate, 1/s
    q_factor: float | None    # 1-sigma multiplicative uncertainty of q
    p: float | None           # global heat-input factor (h = p W^(k+1) / q)
    p_factor: float | None
    h: tuple                  # heat ratio per segment from (p, q) (None where not estimated)
    segments: tuple           # SegmentFit per used segment
    evidence: tuple           # Evidence items

    @property
    def label(self) -> str:
        return NONE if self.candidate is None else self.candidate.key

    @property
    def mechanism(self) -> str | None:
        return None if self.candidate is None else self.candidate.mechanism

    @property
    def hotspots(self) -> tuple:
        return () if self.candidate is None else self.candidate.hotspots

    @property
    def passed(self) -> int:
        return sum(1 for e in self.evidence if e.passed is True)

    @property
    def failed(self) -> int:
        return sum(1 for e in self.evidence if e.passed is False)

    def to_dict(self) -> dict:
        c = self.candidate
        return {
            "candidate": self.label,
            "hotspots": list(self.hotspots),
            "family": None if c is None else c.family,
            "mechanism": self.mechanism,
            "probability": float(self.probability),
            "log_likelihood": _finite(self.log_likelihood),
            "q_per_s": _finite(self.q),
            "q_factor": _finite(self.q_factor),
            "p": _finite(self.p),
            "p_factor": _finite(self.p_factor),
            "h": [_finite(x) for x in self.h],
            "tests_passed": self.passed,
            "tests_failed": self.failed,
            "evidence": [e.to_dict() for e in self.evidence],
            "segments": [s.to_dict() for s in self.segments],
        }


@dataclass(frozen=True)
class WinnerSummary:
    """What the winning explanation implies for the machine."""

    family: str
    hotspots: tuple
    mechanism: str
    direction: str
    q: float
    p: float
    operating_speed_rpm: float
    h_operating: float
    h_star_operating: float | None
    margin: float | None                 # h_star / h at the operating speed (> 1: stable)
    rated_speed_rpm: float | None
    h_rated: float | None
    h_star_rated: float | None
    margin_rated: float | None
    unstable_ranges: tuple               # ((from_rpm, to_rpm, direction), ...)
    chart_speeds_rpm: tuple
    chart_h_star: tuple                  # governing threshold per chart speed (None: no threshold)
    chart_h: tuple                       # the estimated heat ratio per chart speed
    chart_direction: tuple
    governing_mode: dict | None
    segments: tuple                      # per segment: speed, status, h, h*, margin
    sentence: str

    def to_dict(self) -> dict:
        return {
            "family": self.family,
            "hotspots": list(self.hotspots),
            "mechanism": self.mechanism,
            "direction": self.direction,
            "q_per_s": _finite(self.q),
            "p": _finite(self.p),
            "operating_speed_rpm": self.operating_speed_rpm,
            "h_operating": _finite(self.h_operating),
            "h_star_operating": _finite(self.h_star_operating),
            "margin_operating": _finite(self.margin),
            "rated_speed_rpm": _finite(self.rated_speed_rpm),
            "h_rated": _finite(self.h_rated),
            "h_star_rated": _finite(self.h_star_rated),
            "margin_rated": _finite(self.margin_rated),
            "unstable_ranges": [{"from_rpm": a, "to_rpm": b, "direction": d} for a, b, d in self.unstable_ranges],
            "chart": {
                "speeds_rpm": list(self.chart_speeds_rpm),
                "h_star": [_finite(x) for x in self.chart_h_star],
                "h_estimated": [_finite(x) for x in self.chart_h],
                "direction": list(self.chart_direction),
            },
            "governing_mode": self.governing_mode,
            "segments": list(self.segments),
            "summary": self.sentence,
        }


@dataclass(frozen=True)
class Diagnosis:
    """Ranking, verdict and (when identifiable) the winner's consequences."""

    machine: str
    observations: tuple
    used: tuple                  # indices of the observations used
    ranking: tuple               # CandidateResult, best first (includes "none of these")
    families: tuple              # (family, mechanism, probability), best first
    identifiable: bool
    reason: str
    winner: CandidateResult | None
    winner_family: str | None
    winner_probability: float | None
    summary: WinnerSummary | None
    notes: tuple = ()
    settings: DiagnosisSettings = field(default_factory=DiagnosisSettings)

    @property
    def answer(self):
        """(family, mechanism, probability) when identifiable, else None."""
        if not self.identifiable or self.winner is None:
            return None
        return self.winner_family, self.winner.mechanism, self.winner_probability

    def to_dict(self) -> dict:
        return {
            "machine": self.machine,
            "identifiable": self.identifiable,
            "reason": self.reason,
            "answer": None if self.answer is None else {
                "family": self.answer[0], "kind": describe_location(self.answer[0].split("+")),
                "hotspots": list(self.winner.hotspots), "mechanism": self.answer[1],
                "probability": self.answer[2],
                "direction": self.summary.direction if self.summary is not None else None,
            },
            "families": [{"family": f, "mechanism": m, "probability": float(p)} for f, m, p in self.families],
            "ranking": [r.to_dict() for r in self.ranking],
            "observations": [o.to_dict() for o in self.observations],
            "used_segments": list(self.used),
            "winner": None if self.summary is None else self.summary.to_dict(),
            "notes": list(self.notes),
        }


# =========================================================================== numerics


def _rows(idx):
    return np.array([r for i in idx for r in (2 * i, 2 * i + 1)], int)


def _quasi_static_gains(E0, W, k, q_ref=1e-3):
    """Quasi-static loop gains G_j and hot-spot shapes of the m modes (lam = iW)."""
    m2 = E0.shape[0]
    hs, vs = sla.eig(1j * W * np.eye(m2) + _Q(W, np.full(m2, q_ref)), q_ref * (1j**k) * E0)
    fin = np.isfinite(hs) & (np.abs(hs) > 0)
    idx = np.flatnonzero(fin)[np.argsort(np.abs(hs[fin]))][: m2 // 2]
    return 1.0 / hs[idx], vs[:, idx]


def _quadrant_chi2(m, C):
    """min (x - m)^T C^-1 (x - m) over x >= 0 (2-vector), and the minimiser."""
    if m[0] > 0 and m[1] > 0:
        return 0.0, m.copy()
    Ci = np.linalg.inv(C)
    best = (float(m @ Ci @ m), np.zeros(2))
    for i in (0, 1):
        j = 1 - i
        x = np.zeros(2)
        x[j] = m[j] - C[j, i] / C[i, i] * m[i]  # conditional mean given x_i = 0
        if x[j] >= 0:
            d = x - m
            c = float(d @ Ci @ d)
            if c < best[0]:
                best = (c, x)
    return best


def _edge_penalty(x, lo, hi, w):
    """Soft range: 0 inside [lo, hi], quadratic (ln units / w) outside; returns chi^2."""
    if x < lo:
        return ((lo - x) / w) ** 2
    if x > hi:
        return ((x - hi) / w) ** 2
    return 0.0


class _SegmentModel:
    """Everything a segment needs from the model: one banded LU at the measured lambda."""

    def __init__(self, system, obs: SegmentObservation, names, probe_rows):
        self.obs = obs
        W = obs.speed_rad_s
        self.W = W
        self.lam = complex(obs.alpha_per_s, W + obs.omega_rad_s)
        prob = ReducedProblem(system, W, names)
        self.E, self.dE, self.Y = prob.E(self.lam)
        self.E0 = prob.E(1j * W, derivative=False)[0]
        self.C = probe_rows  # (n_probes_model, n)
        self.qs: dict = {}

    def gains(self, idx, k):
        key = (tuple(idx), k)
        if key not in self.qs:
            r = _rows(idx)
            self.qs[key] = _quasi_static_gains(self.E0[np.ix_(r, r)], self.W, k)
        return self.qs[key]


def _solve_uv(E, dE, lam, W, k, u0, v0, x0, maxit=40):
    """Newton for (u, v) real with F(lam) = (lam + u) I + Q0 - v (lam/W)^k E singular."""
    m2 = E.shape[0]
    Q0 = _Q(W, np.zeros(m2))
    I = np.eye(m2)
    a = (lam / W) ** k
    aE = a * E
    u, v, x = float(u0), float(v0), x0
    scale = max(abs(u), abs(v) * float(np.abs(aE).max()), 1e-12)
    for _ in range(maxit):
        F = (lam + u) * I + Q0 - v * aE
        mu, y, x = _small_eig(F, x)
        yx = y.conj() @ x
        mu_v = -(y.conj() @ aE @ x) / yx
        J = np.array([[1.0, mu_v.real], [0.0, mu_v.imag]])
        try:
            step = np.linalg.solve(J, -np.array([mu.real, mu.imag]))
        except np.linalg.LinAlgError:
            return None
        u += step[0]
        v += step[1]
        if abs(step[0]) < 1e-10 * scale and abs(step[1]) * float(np.abs(aE).max()) < 1e-10 * scale:
            break
    else:
        if not (abs(step[0]) < 1e-6 * scale):
            return None
    F = (lam + u) * I + Q0 - v * aE
    mu, y, x = _small_eig(F, x)
    yx = y.conj() @ x
    mu_v = -(y.conj() @ aE @ x) / yx
    da = k * lam ** (k - 1) / W**k if k > 0 else 0.0
    dF = I - v * (da * E + a * dE)
    mu_l = (y.conj() @ dF @ x) / yx
    Juv = np.array([[1.0, mu_v.real], [0.0, mu_v.imag]])
    Jl = np.array([[mu_l.real, -mu_l.imag], [mu_l.imag, mu_l.real]])
    try:
        K = -np.linalg.solve(Juv, Jl)  # d(u, v) / d(alpha, omega)
    except np.linalg.LinAlgError:
        return None
    return u, v, x, K


def _pattern(obs: SegmentObservation, phi_by_probe: dict, st: DiagnosisSettings):
    """chi^2 of b_j = A phi_j over the probes the model knows; (chi2, dof, probes, A phi)."""
    common = [i for i, p in enumerate(obs.probes) if p in phi_by_probe]
    if len(common) < 2:
        return None, 0, tuple(obs.probes[i] for i in common), ()
    b = np.array([obs.b[i] for i in common])
    bs = np.array([obs.b_std[i] for i in common])
    phi = np.array([phi_by_probe[obs.probes[i]] for i in common])
    big = float(np.abs(b).max())
    sig2 = bs**2 + (st.pattern_model_error * np.abs(b)) ** 2 + (st.pattern_floor * big) ** 2
    sig2 = np.maximum(sig2, 1e-300)
    w = 1.0 / sig2
    den = float(np.sum(w * np.abs(phi) ** 2))
    if den <= 0:
        return float(np.sum(w * np.abs(b) ** 2)), 2 * (len(common) - 1), tuple(obs.probes[i] for i in common), tuple(0 * b)
    A = np.sum(w * np.conj(phi) * b) / den
    r = b - A * phi
    chi = float(np.sum(w * np.abs(r) ** 2))
    return chi, 2 * (len(common) - 1), tuple(obs.probes[i] for i in common), tuple(A * phi)


def _fit_segment(sm: _SegmentModel, idx, k, st: DiagnosisSettings, probe_names):
    """Best solution (over the group's modes) of the candidate at one segment."""
    obs = sm.obs
    W, lam = sm.W, sm.lam
    r = _rows(idx)
    E, dE, Y = sm.E[np.ix_(r, r)], sm.dE[np.ix_(r, r)], sm.Y[:, r]
    G, V = sm.gains(idx, k)
    d = lam - 1j * W
    sa, so = obs.alpha_std, obs.omega_std
    cov = obs.alpha_omega_corr * sa * so
    R = np.array([[sa**2, cov], [cov, so**2]]) + (st.eig_model_error * abs(d)) ** 2 * np.eye(2)
    if not obs.heat_input:
        # the bow decays fixed in the rotor: lambda = -q + iW, u = q = -alpha, v = 0 (known)
        j = int(np.argmax(G.real))
        x = V[:, j] / np.linalg.norm(V[:, j])
        u = -obs.alpha_per_s
        Cuv = np.array([[sa**2 + (st.eig_model_error * abs(obs.alpha_per_s)) ** 2, 0.0], [0.0, 0.0]])
        xr = Y @ x
        phi = sm.C @ xr if len(sm.C) else np.zeros(0, complex)
        pchi, pdof, pprobes, pmodel = _pattern(obs, dict(zip(probe_names, phi)), st)
        chi_inf = 0.0 if u > 0 else u**2 / Cuv[0, 0]
        fit = SegmentFit(
            speed_rpm=obs.speed_rpm, q=float(u), h=0.0, v=0.0, feasible=bool(u > 0), infeasible_chi2=float(chi_inf),
            loop_gain=complex(G[j]), dominant=True, pattern_chi2=pchi, pattern_dof=pdof, pattern_probes=pprobes,
            model_pattern=pmodel, uv_cov=tuple(map(tuple, Cuv)), shape=tuple(complex(z) for z in x))
        return (-0.5 * chi_inf - (pchi or 0.0), fit, xr)
    best = None
    for j in range(len(G)):
        g = G[j]
        if abs(g.imag) < 1e-14 * max(abs(g), 1e-300):
            v0 = 0.0
            u0 = -d.real
        else:
            v0 = d.imag / g.imag
            u0 = v0 * g.real - d.real
        sol = _solve_uv(E, dE, lam, W, k, u0, v0, V[:, j])
        if sol is None:
            continue
        u, v, x, K = sol
        Cuv = K @ R @ K.T
        feasible = u > 0 and v > 0
        dominant = bool(len(G) == 1 or g.real >= np.max(G.real) - 1e-12 * np.max(np.abs(G)))
        chi_inf = 0.0 if feasible else _quadrant_chi2(np.array([u, v]), Cuv)[0]
        xr = Y @ x
        phi = sm.C @ xr if len(sm.C) else np.zeros(0, complex)
        phi_by = dict(zip(probe_names, phi))
        pchi, pdof, pprobes, pmodel = _pattern(obs, phi_by, st)
        score = -0.5 * chi_inf - (pchi or 0.0) - (0.0 if dominant else st.dominance_penalty)
        fit = SegmentFit(
            speed_rpm=obs.speed_rpm, q=float(u), h=(float(v / u) if u > 0 else None), v=float(v),
            feasible=bool(feasible), infeasible_chi2=float(chi_inf), loop_gain=complex(g), dominant=dominant,
            pattern_chi2=pchi, pattern_dof=pdof, pattern_probes=pprobes, model_pattern=pmodel,
            uv_cov=tuple(map(tuple, Cuv)),
            shape=tuple(complex(z) for z in x / np.linalg.norm(x)),
        )
        if best is None or score > best[0]:
            best = (score, fit, xr)
    return best


def _global_fit(fits, obs_list, k, st: DiagnosisSettings):
    """One physical (q0, p0) for every segment of a candidate (profile likelihood).

    Data per segment: (u_s, v_s) = (q, h q) with covariance C_s (from alpha_std,
    omega_std and the eigenvalue model error). Model: u_s = q0 e^eta_q,s and
    v_s = p0 W_s^(k+1) e^eta_p,s with log-normal random effects eta ~ N(0, random_effect^2)
    profiled out. A limit circle keeps u_s and bounds v_s from below only (the linear heat
    input must reach the saturated one). Soft ranges of q0 and of h_s = v_s / u_s.
    Returns chi^2 (data and random effects), dof, q0, p0, their 1-sigma factors,
    the soft-range cost and per-segment predictions.
    """
    from scipy.optimize import least_squares

    segs = [(f, o) for f, o in zip(fits, obs_list) if f is not None]
    if not segs:
        return None
    sq, sp = st.random_effect
    W_ref = segs[0][1].speed_rad_s
    lqlo, lqhi = (math.log(x) for x in st.q_range)
    lhlo, lhhi = (math.log(x) for x in st.h_range)
    w = st.edge_width
    data = []
    for f, o in segs:
        C = np.array(f.uv_cov)
        lc = o.growth_label in ("limit_circle", "saturating", "heat_off")
        scale = ((o.speed_rad_s / W_ref) ** (k + 1))
        if not o.heat_input:
            data.append(("off", np.array([f.q, 0.0]), None, math.sqrt(C[0, 0]), None, scale))
        elif lc:
            data.append((lc, np.array([f.q, f.v]), None, math.sqrt(C[0, 0]), math.sqrt(C[1, 1]), scale))
        else:
            try:
                Li = np.linalg.inv(np.linalg.cholesky(C))
            except np.linalg.LinAlgError:
                Li = np.diag(1.0 / np.sqrt(np.maximum(np.diag(C), 1e-300)))
            data.append((lc, np.array([f.q, f.v]), Li, None, None, scale))
    n = len(data)

    def split(x):
        return x[0], x[1], x[2:2 + n], x[2 + n:2 + 2 * n]

    def resid(x, with_penalty=True):
        lq, lv, eq, ep = split(x)
        out = []
        pen = [max(0.0, lqlo - lq) / w, max(0.0, lq - lqhi) / w]
        for i, (lc, uv, Li, su, sv, scale) in enumerate(data):
            u = math.exp(lq + eq[i])
            v = math.exp(lv + ep[i]) * scale
            if lc == "off":
                out.append((uv[0] - u) / su)
                out.append(0.0)
            elif lc:
                out.append((uv[0] - u) / su)
                out.append(max(0.0, uv[1] - v) / sv)
            else:
                out.extend(Li @ (uv - np.array([u, v])))
            out.append(eq[i] / sq)
            out.append(ep[i] / sp)
            if lc != "off":
                lh = lv + ep[i] + math.log(scale) - lq - eq[i]
                pen += [max(0.0, lhlo - lh) / w, max(0.0, lh - lhhi) / w]
        return np.array(out + (pen if with_penalty else []))

    starts = []
    for lc, uv, _, _, _, sc in data:
        if lc != "off" and uv[0] > 0 and uv[1] > 0:
            starts.append((math.log(uv[0]), math.log(uv[1] / sc)))
    if not starts:
        ups = [max(uv[0], st.q_range[0]) for _, uv, *_r in data]
        vps = [max(uv[1] / sc, 1e-3 * max(uv[0], st.q_range[0])) for lc, uv, _, _, _, sc in data if lc != "off"]
        vps = vps or [1e-3 * ups[0]]
        starts.append((math.log(float(np.median(ups))), math.log(float(np.median(vps)))))
    if len(starts) > 3:
        starts = [starts[0], starts[len(starts) // 2], starts[-1]]
    best = None
    lo = np.concatenate([[lqlo - 8, -60.0], np.full(2 * n, -20.0)])
    hi = np.concatenate([[lqhi + 8, 10.0], np.full(2 * n, 20.0)])
    for lq0, lv0 in starts:
        x0 = np.concatenate([[np.clip(lq0, lo[0] + 1e-6, hi[0] - 1e-6), np.clip(lv0, lo[1] + 1e-6, hi[1] - 1e-6)],
                             np.zeros(2 * n)])
        try:
            sol = least_squares(resid, x0, bounds=(lo, hi), method="trf", x_scale=1.0, xtol=1e-10, ftol=1e-10,
                                max_nfev=200)
        except (ValueError, FloatingPointError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    x = best.x
    r_data = resid(x, with_penalty=False)
    chi = float(r_data @ r_data)
    pen = float(2 * best.cost - chi)
    rows = sum(1 if d[0] else 2 for d in data)
    if all(d[0] == "off" for d in data):
        return None
    dof = max(rows - 2, 0)
    lq, lv, eq, ep = split(x)
    q0 = math.exp(lq)
    p0 = math.exp(lv) / W_ref ** (k + 1)
    # 1-sigma factors from the Jacobian of the first two parameters
    qf = pf = None
    try:
        J = best.jac
        covx = np.linalg.pinv(J.T @ J)
        qf = math.exp(min(math.sqrt(max(covx[0, 0], 0.0)), 50.0))
        pf = math.exp(min(math.sqrt(max(covx[1, 1], 0.0)), 50.0))
    except (np.linalg.LinAlgError, ValueError, OverflowError):
        pass
    preds = []
    for i, ((lc, uv, *_r), (f, o)) in enumerate(zip(data, segs)):
        u_lin = q0
        v_lin = p0 * o.speed_rad_s ** (k + 1)
        preds.append({"speed_rpm": o.speed_rpm, "limit_circle": lc is True, "heat_off": lc == "off",
                      "growth": o.growth_label,
                      "q": float(uv[0]), "v": float(uv[1]),
                      "q_model": u_lin, "h_model": v_lin / u_lin,
                      "h_seen": (uv[1] / uv[0]) if uv[0] > 0 else None})
    return {"chi2": chi, "dof": dof, "q": q0, "p": p0, "q_factor": qf, "p_factor": pf, "penalty": pen,
            "segments": preds, "rows": rows}


def _fmt_dir(x):
    return "forward" if x > 0 else "backward" if x < 0 else "none"


def _evaluate(cand: Candidate, seg_models, obs_list, hot_index, probe_names, st: DiagnosisSettings):
    k = mechanism_order(cand.mechanism)
    idx = [hot_index[n] for n in cand.hotspots]
    fits, ev = [], []
    loglik = 0.0
    for sm, o in zip(seg_models, obs_list):
        best = _fit_segment(sm, idx, k, st, probe_names)
        at = f"@{o.speed_rpm:g} rpm"
        if best is None:
            loglik -= 50.0
            ev.append(Evidence(f"solve {at}", False, None, "no real (q, h) solution of the reduced problem"))
            fits.append(None)
            continue
        _, f, _ = best
        fits.append(f)
        g = f.loop_gain
        if not o.heat_input:
            ev.append(Evidence(f"straight return {at}", f.q > 0, f.q,
                               f"heat input off: the bow decays at q = {-o.alpha_per_s:.3g} 1/s "
                               f"(+- {o.alpha_std:.2g}); compared with the candidate's q below"))
        else:
            # the paper's direction / growth tests (quasi-static loop gain of the matched mode)
            pred_dir = _fmt_dir(g.imag)
            ev.append(Evidence(
                f"direction {at}", o.direction == pred_dir or abs(o.omega_rad_s) < 2 * o.omega_std, o.omega_rad_s,
                f"observed {o.direction}; the model turns {pred_dir} for h > 0 (Im G = {g.imag:.3g})"))
            gl = o.growth_label
            if gl == "growing":
                ok = g.real > 0
                ev.append(Evidence(
                    f"growth {at}", ok, (1.0 / g.real) if g.real > 0 else None,
                    "observed growing; " + (f"the model can grow above h* ~ {1 / g.real:.3g}" if ok
                                            else "the model cannot grow at this speed (Re G <= 0: no threshold)")))
            else:
                ev.append(Evidence(f"growth {at}", True, (1.0 / g.real) if g.real > 0 else None,
                                   f"observed {gl.replace('_', ' ')}; possible for h below the threshold"
                                   + (" (at it for a limit circle)" if gl == "limit_circle" and g.real > 0 else "")))
            ev.append(Evidence(f"h > 0 {at}", f.v > 0, f.h, f"h q = {f.v:.3g} 1/s implied"))
            ev.append(Evidence(f"q > 0 {at}", f.q > 0, f.q, f"q = {f.q:.3g} 1/s implied"))
            if not f.feasible:
                ev.append(Evidence(f"feasibility {at}", f.infeasible_chi2 < 4.0, f.infeasible_chi2,
                                   f"(q, h q) lies chi^2 = {f.infeasible_chi2:.3g} outside q > 0, h > 0"))
        if not f.dominant:
            loglik -= st.dominance_penalty
            ev.append(Evidence(f"dominant mode {at}", False, None,
                               "the matched thermal mode of the group is not its fastest-growing one"))
        if f.pattern_chi2 is None:
            ev.append(Evidence(f"probe pattern {at}", None, None,
                               f"void: {len(f.pattern_probes)} probe(s) known to the model "
                               f"({', '.join(f.pattern_probes) or 'none'}); needs two or more"))
        else:
            loglik -= f.pattern_chi2
            pv = float(_chi2.sf(2 * f.pattern_chi2, f.pattern_dof))
            worst = ""
            if f.pattern_probes:
                bi = {p: o.b[o.probes.index(p)] for p in f.pattern_probes}
                errs = [(abs(bi[p] - mz), p, mz) for p, mz in zip(f.pattern_probes, f.model_pattern)]
                _, wp, wz = max(errs, key=lambda t: t[0])
                bo = bi[wp]
                ratio = abs(bo) / abs(wz) if abs(wz) > 0 else float("inf")
                dph = math.degrees(np.angle(bo / wz)) if abs(wz) > 0 else float("nan")
                worst = f"; worst {wp}: measured/model {ratio:.2f}, phase {dph:+.0f} deg"
            ev.append(Evidence(f"probe pattern {at}", pv > 0.01, pv,
                               f"chi^2 = {2 * f.pattern_chi2:.3g} on {f.pattern_dof} dof over "
                               f"{len(f.pattern_probes)} probes{worst}"))
    q = p = qf = pf = None
    h_seg = [None] * len(obs_list)
    gf = _global_fit(fits, obs_list, k, st)
    if gf is None:
        loglik -= 50.0
    else:
        q, p, qf, pf = gf["q"], gf["p"], gf["q_factor"], gf["p_factor"]
        for i, o in enumerate(obs_list):
            h_seg[i] = p * o.speed_rad_s ** (k + 1) / q
        loglik -= 0.5 * (gf["chi2"] + gf["penalty"])
        n_used = len(gf["segments"])
        if gf["dof"] > 0:
            pv = float(_chi2.sf(gf["chi2"], gf["dof"]))
            ev.append(Evidence("cross-speed p, q", pv > 0.01, pv,
                               f"one (p, q) for {n_used} segments: chi^2 = {gf['chi2']:.3g} on {gf['dof']} dof "
                               f"(h ~ W^{k + 1}, q constant)"))
        else:
            pv = float(_chi2.sf(gf["chi2"], 1)) if gf["chi2"] > 0 else 1.0
            ev.append(Evidence("fit q > 0, h > 0", gf["chi2"] < 4.0, gf["chi2"],
                               f"chi^2 = {gf['chi2']:.3g} to reach the measured (alpha, omega) with q > 0, h > 0"
                               "; cross-speed test void (needs two or more speeds)"))
        lq = math.log(q)
        lo, hi = (math.log(x) for x in st.q_range)
        cq = _edge_penalty(lq, lo, hi, st.edge_width)
        ev.append(Evidence("q in range", cq < 4.0, q,
                           f"q = {q:.3g} 1/s (x/{qf:.2g}); plausible {st.q_range[0]:g}-{st.q_range[1]:g} 1/s"
                           if qf else f"q = {q:.3g} 1/s; plausible {st.q_range[0]:g}-{st.q_range[1]:g} 1/s"))
        hs = [x for x in h_seg if x is not None]
        lo, hi = (math.log(x) for x in st.h_range)
        ch = max(_edge_penalty(math.log(x), lo, hi, st.edge_width) for x in hs) if hs else 0.0
        ev.append(Evidence("h in range", ch < 4.0, max(hs) if hs else None,
                           "h = " + ", ".join(f"{x:.3g}" for x in hs)
                           + f"; plausible {st.h_range[0]:g}-{st.h_range[1]:g}"))
        for sg in gf["segments"]:
            if sg["limit_circle"] and sg["h_seen"] is not None:
                okl = sg["h_model"] >= 0.8 * sg["h_seen"]
                what = "limit circle" if sg["growth"] == "limit_circle" else "saturating"
                ev.append(Evidence(f"{what} @{sg['speed_rpm']:g} rpm", bool(okl), sg["h_seen"],
                                   f"saturated heat ratio h ~ {sg['h_seen']:.3g}"
                                   + (" (at the threshold)" if what == "limit circle" else "")
                                   + f"; the linear heat ratio there is {sg['h_model']:.3g}"
                                   + (" (reaches it: consistent)" if okl else " (falls short)")))
    return loglik, fits, ev, q, qf, p, pf, tuple(h_seg)


def _probe_shortage(n_probes: int, unknown) -> str:
    """Why the probe-pattern test is void: one probe, or none of the recording's in the model."""
    if n_probes == 0:
        named = f" ({', '.join(unknown)})" if unknown else ""
        return f"no probe of the recording{named} is in the machine model"
    return "one probe only"


def _none_loglik(obs_list, pattern_counts, st: DiagnosisSettings):
    extra = 0
    for o in obs_list:
        extra += 1 if o.growth_label in ("limit_circle", "saturating", "heat_off") else 2
    extra = max(extra - 2, 0)
    extra += sum(2 * max(n - 1, 0) for n in pattern_counts)
    return -st.none_penalty * extra, extra


# =========================================================================== main entry


def diagnose(
    system,
    observations,
    *,
    q_range=(1e-5, 5e-2),
    mechanisms=None,
    hotspots=None,
    prior=None,
    settings: DiagnosisSettings | None = None,
    summarize: bool = True,
    operating_speed_rpm: float | None = None,
    chart_speeds_rpm=None,
) -> Diagnosis:
    """Rank hot-spot x mechanism candidates against tracked spirals.

    Parameters
    ----------
    system : RotorSystem
    observations : sequence of SegmentObservation
    q_range : (float, float)
        Plausible dissipation rate q, 1/s (soft edges).
    mechanisms, hotspots : sequence of str, optional
        Restrict the candidates (default: all three mechanisms, every declared hot spot).
    prior : dict, optional
        Prior weights: keys a mechanism, a family label ("SR1+SR2"), a candidate key
        ("SR1 / velocity") or "none"; unlisted weights are 1 (none: ``none_prior``).
    settings : DiagnosisSettings, optional
    summarize : bool
        Compute the winner's stability chart, margins and governing mode.
    operating_speed_rpm : float, optional
        Default: the speed of the longest used segment.

    Returns
    -------
    Diagnosis
    """
    st = settings or DiagnosisSettings()
    st = replace(st, q_range=tuple(float(x) for x in q_range))
    if not (0 < st.q_range[0] < st.q_range[1]):
        raise DiagnosisError(f"q_range={q_range} must be 0 < low < high (1/s)")
    obs_all = tuple(observations)
    if not obs_all:
        raise DiagnosisError("no segment observations: nothing to diagnose")
    for o in obs_all:
        if not isinstance(o, SegmentObservation):
            raise DiagnosisError(f"observations must be SegmentObservation, not {type(o).__name__}")
    notes = []
    used = tuple(i for i, o in enumerate(obs_all)
                 if (o.turns_observed >= st.min_turns if o.heat_input else o.alpha_per_s < -2 * o.alpha_std))
    for i, o in enumerate(obs_all):
        if i not in used and not o.heat_input:
            notes.append(f"segment {i} at {o.speed_rpm:g} rpm (heat input off): no significant decay; not used")
        elif i not in used:
            notes.append(f"segment {i} at {o.speed_rpm:g} rpm: {o.turns_observed:.2f} turns observed "
                         f"(< {st.min_turns:g}): period and growth not determined; not used")
    cands = candidates(system, mechanisms, hotspots, st.groups)
    names_all = [h.name for h in system.hotspots]
    hot_index = {n: i for i, n in enumerate(names_all)}
    probe_names = [p.name for p in system.probes]
    obs = [obs_all[i] for i in used]
    if not any(o.heat_input for o in obs):
        obs, used = [], ()

    if not obs:
        turns = [o.turns_observed for o in obs_all if o.heat_input]
        reason = (f"not identifiable from these data: less than a quarter turn observed "
                  f"(at most {max(turns, default=0.0):.2f} turns); the centre and the "
                  "rotating part cannot be separated, so neither period nor growth is known")
        ranking = tuple(CandidateResult(c, 1.0 / (len(cands) + 1), 0.0, None, None, None, None, (), (), ())
                        for c in cands) + (CandidateResult(None, 1.0 / (len(cands) + 1), 0.0, None, None, None,
                                                           None, (), (), ()),)
        return Diagnosis(system.name, obs_all, used, ranking, (), False, reason, None, None, None, None,
                         tuple(notes), st)

    # model pieces per segment: one banded LU at the measured eigenvalue
    C = np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))
    seg_models = []
    for o in obs:
        seg_models.append(_SegmentModel(system, o, names_all, C))
    unknown = sorted({p for o in obs for p in o.probes if p not in probe_names})
    if unknown:
        notes.append(f"probes not in the machine model (ignored for the pattern test): {', '.join(unknown)}")
    pattern_counts = [sum(1 for p in o.probes if p in probe_names) for o in obs]

    results = []
    for c in cands:
        ll, fits, ev, q, qf, p, pf, hseg = _evaluate(c, seg_models, obs, hot_index, probe_names, st)
        results.append([c, ll, fits, ev, q, qf, p, pf, hseg])
    ll_none, extra = _none_loglik(obs, pattern_counts, st)

    # priors: families x mechanisms equal; inside a family its members share the weight
    prior = dict(prior or {})
    members = {}
    for c in cands:
        members.setdefault((c.family, c.mechanism), []).append(c)
    w = []
    for c in cands:
        wt = 1.0 / len(members[(c.family, c.mechanism)])
        for key in (c.mechanism, c.family, c.location, c.key):
            if key in prior:
                wt *= float(prior[key])
        w.append(wt)
    w = np.array(w)
    w = (1.0 - st.none_prior) * w / w.sum() if w.sum() > 0 else w
    w_none = float(prior.get("none", st.none_prior))
    logs = np.array([r[1] for r in results] + [ll_none])
    lw = np.log(np.maximum(np.append(w, w_none), 1e-300))
    z = lw + st.temperature * logs
    z -= z.max()
    post = np.exp(z)
    post /= post.sum()

    ranked = []
    for (c, ll, fits, ev, q, qf, p, pf, hseg), pr in zip(results, post[:-1]):
        ranked.append(CandidateResult(c, float(pr), float(ll), q, qf, p, pf, hseg,
                                      tuple(f for f in fits if f is not None), tuple(ev)))
    none_ev = (Evidence("free fit", True, float(extra),
                        f"fits every segment and probe exactly with {extra} more free parameters than a "
                        f"candidate (cost {st.none_penalty:g} each)"),)
    ranked.append(CandidateResult(None, float(post[-1]), float(ll_none), None, None, None, None, (), (), none_ev))
    ranked.sort(key=lambda r: -r.probability)

    fam_prob: dict = {}
    for r in ranked:
        key = (NONE, None) if r.candidate is None else (r.candidate.family, r.candidate.mechanism)
        fam_prob[key] = fam_prob.get(key, 0.0) + r.probability
    families = tuple(sorted(((f, m, pr) for (f, m), pr in fam_prob.items()), key=lambda t: -t[2]))

    # verdict
    top_f, top_m, top_p = families[0]
    second_p = families[1][2] if len(families) > 1 else 0.0
    reasons = []
    n_probes = max(pattern_counts) if pattern_counts else 0
    speeds = sorted({round(o.speed_rpm, 3) for o in obs if o.heat_input})
    rivals = [f"{f} / {m}" if m else f for f, m, pr in families[1:] if pr * st.ambiguity_ratio >= top_p]
    identifiable = top_f != NONE and top_p >= st.min_probability and top_p >= st.ambiguity_ratio * second_p
    if top_f == NONE and top_p >= st.min_probability:
        reasons.append("none of the declared hot spots and mechanisms explains the spiral (direction, growth, "
                       "cross-speed consistency or probe pattern fail for every candidate)")
    elif not identifiable:
        reasons.append(f"{len(rivals) + 1} explanations fit about equally well "
                       f"({top_f + (' / ' + top_m if top_m else '')} {top_p:.2f}"
                       + "".join(f"; {x}" for x in rivals[:5]) + ")")
        if n_probes <= 1:
            reasons.append(f"{_probe_shortage(n_probes, unknown)}: the probe-pattern test is void, so locations "
                           "with the same direction and growth cannot be told apart")
        if len(speeds) == 1:
            reasons.append("one speed only: every candidate with the right direction and growth fits its "
                           "(alpha, omega) exactly (two numbers, two unknowns q and h)")
        if len(used) < len(obs_all):
            reasons.append(f"{len(obs_all) - len(used)} segment(s) with less than a quarter turn unused")
    if not identifiable:
        reason = "not identifiable from these data: " + "; ".join(reasons)
    else:
        reason = (f"{top_f} / {top_m} with probability {top_p:.2f} "
                  f"(runner-up {families[1][0] + (' / ' + families[1][1] if families[1][1] else '')} "
                  f"{second_p:.2f})" if len(families) > 1 else f"{top_f} / {top_m}")
        if n_probes <= 1:
            notes.append(f"{_probe_shortage(n_probes, unknown)}: the probe-pattern test is void; the verdict rests "
                         "on direction, growth and cross-speed consistency")
    winner = None
    if top_f != NONE:
        winner = max((r for r in ranked if r.candidate is not None and r.candidate.family == top_f
                      and r.candidate.mechanism == top_m), key=lambda r: r.probability)
    summary = None
    if summarize and identifiable and winner is not None and winner.q is not None:
        try:
            summary = summarize_winner(system, winner, obs, top_f, operating_speed_rpm=operating_speed_rpm,
                                       chart_speeds_rpm=chart_speeds_rpm)
        except (SolverError, ModelError) as err:
            notes.append(f"winner summary failed: {err}")
    return Diagnosis(
        machine=system.name, observations=obs_all, used=used, ranking=tuple(ranked), families=families,
        identifiable=bool(identifiable), reason=reason, winner=winner if identifiable else None,
        winner_family=top_f if identifiable else None, winner_probability=top_p if identifiable else None,
        summary=summary, notes=tuple(notes), settings=st,
    )


# =========================================================================== winner summary


def unstable_ranges(rpm, h, h_star, direction=None):
    """Speed ranges (from, to, direction) where h > h_star, crossings interpolated in ln h."""
    rpm = np.asarray(rpm, float)
    h = np.asarray(h, float)
    hs = np.asarray(h_star, float)
    marg = np.where(np.isfinite(hs), np.log(np.maximum(h, 1e-300)) - np.log(np.where(np.isfinite(hs), hs, 1.0)),
                    -np.inf)
    out = []
    start = None
    for i in range(len(rpm)):
        uns = marg[i] > 0
        if uns and start is None:
            if i == 0 or not np.isfinite(marg[i - 1]):
                start = rpm[i]
            else:
                a, b = marg[i - 1], marg[i]
                start = rpm[i - 1] + (rpm[i] - rpm[i - 1]) * (-a) / (b - a)
            d0 = None if direction is None else direction[i]
        if not uns and start is not None:
            a, b = marg[i - 1], marg[i]
            end = rpm[i] if not np.isfinite(b) else rpm[i - 1] + (rpm[i] - rpm[i - 1]) * a / (a - b)
            out.append((float(start), float(end), d0))
            start = None
    if start is not None:
        out.append((float(start), float(rpm[-1]), d0))
    return out


def _mac(a, b):
    return float(abs(np.vdot(a, b)) ** 2 / (np.vdot(a, a).real * np.vdot(b, b).real + 1e-300))


def governing_mode(system, speed_rad_s, hotspots, shape, mechanism="displacement", n_modes=12):
    """The rotor mode that governs the hot-spot loop at the speed.

    Modal expansion of the receptance, H(iW) = sum_r phi_r psi_r^T / ((iW - lam_r)
    psi_r^T A'(lam_r) phi_r) (+ conjugate modes and the residual of the others), with left
    vectors psi_r from inverse iteration on A(lam_r)^T. Mode r contributes L_r to the loop
    gain g (forward hot-spot displacement per unit forward bow of the thermal mode
    ``shape``); the governing mode has the largest |L_r| (share |L_r| / sum |L_r|, the
    paper's "largest influence on the hot spot behaviour"). ``destabilising_share`` is
    Re(i^k L_r) / Re(i^k g), the part of the destabilising component of G_k = i^k g it
    carries (THEORY.md section 6; None where G_k has none).
    """
    from model.campbell import modes as _modes

    md = _modes(system, speed_rad_s, n_modes)
    if not len(md.wd_rad_s):
        return None
    k = mechanism_order(mechanism)
    dyn = system.dynamic_stiffness(speed_rad_s)
    names = list(hotspots)
    hs = [system.hotspot(nm) for nm in names]
    x = np.asarray(shape, complex)
    T = np.hstack([h.T for h in hs])
    f = np.asarray(system.K_R @ (T @ x), complex)
    wfw = np.array([0.5 * (x[2 * j] + 1j * x[2 * j + 1]) for j in range(len(hs))])  # forward bow per hot spot
    nw = float(np.vdot(wfw, wfw).real) or 1.0

    def gain(resp_at):  # forward displacement at the hot spots, projected on the bow
        fw = np.array([0.5 * (v[0] + 1j * v[1]) for v in resp_at])
        return complex(np.vdot(wfw, fw) / nw)

    rng = np.random.default_rng(0)
    lam0 = 1j * speed_rad_s
    L = np.zeros(len(md.wd_rad_s), complex)
    for r, (lam, phi) in enumerate(zip(md.eigenvalues, md.shapes)):
        try:
            sh = lam * (1 + 1e-9) + 1e-12 * abs(lam)
            psi = rng.normal(size=system.n) + 0j
            for _ in range(3):
                psi = dyn.solve(sh, psi, trans=1)
                psi /= np.linalg.norm(psi)
        except SolverError:
            continue
        den = psi @ dyn.derivative_apply(lam, phi)
        if abs(den) == 0:
            continue
        amp = (psi @ f) / ((lam0 - lam) * den)
        L[r] = gain([h.S @ (amp * phi) for h in hs])
    xr = dyn.solve(lam0, f)
    Ltot = gain([h.S @ xr for h in hs])
    w = 1j**k
    share = np.abs(L) / (np.abs(L).sum() or 1.0)
    destab = (w * L).real / (w * Ltot).real if (w * Ltot).real > 0 else np.full(len(L), np.nan)
    order = np.argsort(share)[::-1]

    def entry(i):
        hf = float(md.horizontal_fraction[i])
        return {
            "index": int(i),
            "frequency_hz": float(md.wd_rad_s[i] / (2 * math.pi)),
            "frequency_cpm": float(md.wd_rad_s[i] * 60 / (2 * math.pi)),
            "damping_ratio": float(md.damping_ratio[i]),
            "whirl": md.whirl[i],
            "orientation": "horizontal" if hf >= 0.75 else "vertical" if hf <= 0.25 else "mixed",
            "horizontal_fraction": hf,
            "share": float(share[i]),
            "destabilising_share": _finite(destab[i]),
        }

    out = entry(int(order[0]))
    out["runner_up"] = entry(int(order[1])) if len(order) > 1 else None
    return out


def default_chart_speeds(system, obs_speeds_rpm):
    rated = system.rated_speed * 30 / math.pi if system.rated_speed else None
    top = 1.5 * rated if rated else 1.3 * max(obs_speeds_rpm)
    top = max(top, 1.2 * max(obs_speeds_rpm))
    return np.linspace(0.05 * top / 1.5, top, 120)


def chart_for(system, hotspots, mechanism, q, speeds_rpm, h_max=1e4):
    from model.stability import stability_chart

    ch = stability_chart(system, np.asarray(speeds_rpm, float) * RPM, mechanisms=[mechanism], q=q,
                         hotspots=list(hotspots), h_max=h_max)
    hs = ch.governing(mechanism)
    i0 = 0
    dirs = []
    for s in range(len(ch.speeds_rad_s)):
        hrow = ch.h_star[i0, s]
        if np.all(np.isnan(hrow)):
            dirs.append(None)
            continue
        j = int(np.nanargmin(hrow))
        dirs.append(_fmt_dir(ch.omega_rad_s[i0, s, j]))
    return ch, hs, dirs


def summarize_winner(system, winner: CandidateResult, obs, family: str, *, operating_speed_rpm=None,
                     chart_speeds_rpm=None) -> WinnerSummary:
    """Margins, unstable speed ranges and governing mode for the winning candidate."""
    c = winner.candidate
    k = mechanism_order(c.mechanism)
    q, p = winner.q, winner.p

    def h_at(rpm):
        return p * (np.asarray(rpm, float) * RPM) ** (k + 1) / q

    spir = [o for o in obs if o.heat_input] or list(obs)
    rated = system.rated_speed * 30 / math.pi if system.rated_speed else None
    if operating_speed_rpm is None:
        near = [o for o in spir if rated and abs(o.speed_rpm - rated) <= 0.02 * rated]
        operating_speed_rpm = (rated if near else max(spir, key=lambda o: o.t_end - o.t_start).speed_rpm)
    speeds = np.asarray(chart_speeds_rpm if chart_speeds_rpm is not None
                        else default_chart_speeds(system, [o.speed_rpm for o in obs]), float)
    extra = [operating_speed_rpm] + ([rated] if rated else []) + [o.speed_rpm for o in obs]
    allspeeds = np.unique(np.concatenate([speeds, extra]))
    ch, hs, dirs = chart_for(system, c.hotspots, c.mechanism, q, allspeeds)
    hh = h_at(allspeeds)

    def lookup(rpm):
        i = int(np.argmin(np.abs(allspeeds - rpm)))
        v = hs[i]
        return float(v) if np.isfinite(v) else None

    hso = lookup(operating_speed_rpm)
    ho = float(h_at(operating_speed_rpm))
    hsr = lookup(rated) if rated else None
    hr = float(h_at(rated)) if rated else None
    ranges = tuple(unstable_ranges(allspeeds, hh, hs, dirs))
    # governing rotor mode at the operating speed: from the matched hot-spot mode's response
    gm = None
    seg = min(spir, key=lambda o: abs(o.speed_rpm - operating_speed_rpm))
    fit = next((f for f in winner.segments if abs(f.speed_rpm - seg.speed_rpm) < 1e-9), None)
    if fit is not None:
        try:
            gm = governing_mode(system, operating_speed_rpm * RPM, c.hotspots, fit.shape, c.mechanism)
        except (SolverError, ModelError, np.linalg.LinAlgError):
            gm = None
    segs = []
    for o, hseg in zip(obs, winner.h):
        hst = lookup(o.speed_rpm)
        status = o.growth_label.replace("_", " ")
        if not o.heat_input:
            segs.append({"speed_rpm": o.speed_rpm, "observed": "straight return (heat input off)",
                         "direction": None, "period_min": None, "q_measured": -o.alpha_per_s, "h": 0.0,
                         "h_star": hst, "margin": None})
            continue
        segs.append({
            "speed_rpm": o.speed_rpm, "observed": status, "direction": o.direction,
            "period_min": 2 * math.pi / abs(o.omega_rad_s) / 60 if o.omega_rad_s else None,
            "h": _finite(hseg), "h_star": hst,
            "margin": (hst / hseg) if (hst and hseg) else None,
        })
    direction = max(spir, key=lambda o: o.t_end - o.t_start).direction
    if ranges:
        parts = []
        for a, b, d in ranges:
            if b >= allspeeds[-1] - 1e-9:
                parts.append(f"unstable above {a:.0f} rpm" + (f" ({d})" if d else ""))
            elif a <= allspeeds[0] + 1e-9:
                parts.append(f"unstable below {b:.0f} rpm" + (f" ({d})" if d else ""))
            else:
                parts.append(f"unstable {a:.0f}-{b:.0f} rpm" + (f" ({d})" if d else ""))
        where = ", ".join(parts)
    else:
        where = f"stable at every speed {allspeeds[0]:.0f}-{allspeeds[-1]:.0f} rpm"
    kind = describe_location(family.split("+"))
    label = f"{family} (the {kind})" if kind else family
    sentence = f"{label}, heat input proportional to {c.mechanism}, {direction}, {where}"
    return WinnerSummary(
        family=family, hotspots=c.hotspots, mechanism=c.mechanism, direction=direction, q=q, p=p,
        operating_speed_rpm=float(operating_speed_rpm), h_operating=ho, h_star_operating=hso,
        margin=(hso / ho) if hso else None, rated_speed_rpm=rated, h_rated=hr, h_star_rated=hsr,
        margin_rated=(hsr / hr) if (hsr and hr) else None, unstable_ranges=ranges,
        chart_speeds_rpm=tuple(float(x) for x in allspeeds), chart_h_star=tuple(_finite(x) for x in hs),
        chart_h=tuple(float(x) for x in hh), chart_direction=tuple(dirs), governing_mode=gm,
        segments=tuple(segs), sentence=sentence,
    )
