"""Configuration of the spiral tracker (:class:`TrackerConfig`) and its error type.

Detection thresholds are derived from false-alarm rates, not tuned (docs/tracker.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from scipy.stats import norm as _norm

from spiralwatch_errors import SpiralwatchError

__all__ = ["TrackerConfig", "TrackerError"]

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
    min_growth_per_turn : float
        Smallest growth per turn, exp(2 pi alpha / |omega|), of a rotation the tests
        accept. A fit that decays faster beyond doubt (alpha + 1.96 std(alpha) below
        ln(min_growth_per_turn) |omega| / 2 pi) describes a vector that approaches its
        centre on a slightly curved path, an exponential approach rather than a spiral:
        its rotating part is gone before it has turned. The default 0.01 (99 % lost per
        turn, |alpha| > 0.73 |omega|) is far below the decay of a thermal spiral one
        would watch (growth 0.5 to 2 per turn) and above the fits of load cycles and
        ramps along lines (|alpha| = 2 to 7 |omega|, docs/tracker.md).
    min_turn_confirm : float
        Turns observed (|omega| x time with data since the onset) before confirming (physical guard:
        THEORY.md section 8, centre and rotation separate after about a quarter turn).
    max_misfit : float
        Largest slow-misfit power, as a fraction of the rotating power, of a confirmed
        spiral (a vector oscillating along a line leaves 100 %).
    growth_confidence : float
        Confidence of the growth classification.
    min_turn_growth : float
        Turns observed before the growth is classified ("unknown" before; THEORY.md
        section 8: growth needs about 1/4 to 1/2 turn, and an early fit's interval of
        alpha is too narrow because the onset it profiles is taken as known).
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
    speed_steady_rpm : float
        A rotation is attributed to a hot spot only while the speed is steady: a speed
        that moved by more than this (and by more than 4 standard errors of its block
        means) over the stretch a rotation test looks at makes the 1x vector turn through
        a resonance, and raises no rotation alarm (THEORY.md section 7: lambda is
        defined per steady-speed segment).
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
    min_growth_per_turn: float = 0.01
    min_turn_confirm: float = 0.125
    max_misfit: float = 0.25
    growth_confidence: float = 0.99
    min_turn_growth: float = 0.5
    limit_circle_tol: float = 0.1
    amplitude_limit_um_pp: float | None = None
    limit_warning_s: float = 8 * 3600.0
    forecast_horizon_s: float = 30 * 86400.0
    forecast_draws: int = 200
    refit_growth: float = 1.25
    q_lambda: float = 0.0
    q_centre_um: float = 0.0
    speed_steady_rpm: float = 5.0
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
        need("min_growth_per_turn", 0 < self.min_growth_per_turn <= 1, "in (0, 1]")
        need("min_turn_confirm", 0 <= self.min_turn_confirm <= 1, "in [0, 1]")
        need("max_misfit", self.max_misfit > 0, "> 0")
        need("min_turn_growth", 0 <= self.min_turn_growth <= 2, "in [0, 2]")
        need("growth_confidence", 0.5 < self.growth_confidence < 1, "in (0.5, 1)")
        need("limit_circle_tol", self.limit_circle_tol > 0, "> 0")
        need("amplitude_limit_um_pp", self.amplitude_limit_um_pp is None or self.amplitude_limit_um_pp > 0,
             "> 0 um pp or None")
        need("forecast_draws", isinstance(self.forecast_draws, int) and self.forecast_draws >= 10, "an integer >= 10")
        need("refit_growth", 1.01 <= self.refit_growth <= 4, "in [1.01, 4]")
        need("q_lambda", self.q_lambda >= 0, ">= 0")
        need("q_centre_um", self.q_centre_um >= 0, ">= 0")
        need("speed_steady_rpm", self.speed_steady_rpm > 0, "> 0 rpm")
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
