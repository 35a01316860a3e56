"""Diagnosis inputs and candidates: segment observations, settings, hot-spot families.

The observation a tracked spiral gives per steady-speed segment, the settings of the
likelihood model (monitor/diagnosis/diagnosis.py has the model), and the candidates it
ranks: hot spot or hot-spot family x mechanism.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from spiralwatch_errors import SpiralwatchError
from model.thermal import MECHANISMS, mechanism_name

RPM = math.pi / 30.0
NONE = "none of these"
GROWTH_LABELS = ("growing", "decaying", "limit_circle", "saturating")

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
    eig_drift : complex, optional
        d lambda / dt (1/s^2) of a spiral whose growth falls within the piece (observe.py:
        lambda = alpha + i omega is then the onset value, the spiral
        c + b exp(lambda tau + eig_drift tau^2 / 2)); None for a plain spiral.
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
    eig_drift: complex | None = None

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
        if self.eig_drift is not None:
            d = complex(self.eig_drift)
            if not (math.isfinite(d.real) and math.isfinite(d.imag)):
                raise DiagnosisError(f"segment observation: eig_drift={self.eig_drift!r} must be finite")
            object.__setattr__(self, "eig_drift", d)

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
            "eig_drift": None if self.eig_drift is None else [self.eig_drift.real, self.eig_drift.imag],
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

    @property
    def label(self) -> str:
        """The candidate as printed: a multi-member candidate says "together", so it never
        reads like the family verdict of the same name (:func:`family_label`)."""
        joint = " together" if len(self.hotspots) > 1 else ""
        return f"{self.location}{joint} / {self.mechanism}"


def family_label(family: str, mechanism: str | None = None) -> str:
    """A family verdict as printed ("family SR1+SR2 / velocity"; a one-member family is its
    hot spot): distinct from the member candidate "SR1+SR2 together / velocity"."""
    name = f"family {family}" if "+" in family else family
    return name + (f" / {mechanism}" if mechanism else "")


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


