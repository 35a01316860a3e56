"""Diagnosis results: evidence per test, per-segment fits, ranked candidates, the verdict."""

from __future__ import annotations

from dataclasses import dataclass, field

from .candidates import NONE, Candidate, DiagnosisSettings, _finite, describe_location, family_label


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
        return NONE if self.candidate is None else self.candidate.label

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
    saturation: object = None    # monitor.diagnosis.limitfit.SaturationFit from limit circles, or None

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
                "family": self.answer[0], "family_label": family_label(self.answer[0], self.answer[1]),
                "member": self.winner.label, "member_probability": float(self.winner.probability),
                "kind": describe_location(self.answer[0].split("+")),
                "hotspots": list(self.winner.hotspots), "mechanism": self.answer[1],
                "probability": self.answer[2],
                "direction": self.summary.direction if self.summary is not None else None,
            },
            "families": [{"family": f, "label": family_label(f, m) if m else f, "mechanism": m, "probability": float(p)}
                         for f, m, p in self.families],
            "ranking": [r.to_dict() for r in self.ranking],
            "observations": [o.to_dict() for o in self.observations],
            "used_segments": list(self.used),
            "winner": None if self.summary is None else self.summary.to_dict(),
            "notes": list(self.notes),
            "saturation": None if self.saturation is None else self.saturation.to_dict(),
        }


