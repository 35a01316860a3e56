"""Stage: the detection state machine (steady, rotation suspected, spiral confirmed).

It is evaluated after each refit, on the :class:`Evidence` the fit gives, and returns
the alarms of its transitions. Its rules (docs/tracker.md, "Detection states"):

* ``rotation suspected``: z >= k_s and sum_j |r_j|^2 / var(r_j) >= chi2_(2n)(p_s), with
  at least 1/16 turn *observed* (dropouts do not count) and a period <= 2 x max_period,
  the noise known, the speed steady over the stretch (a vector that turns because
  the speed changes, through a resonance, is not a hot spot), a rotation that does not
  decay faster than ``min_growth_per_turn`` beyond doubt (an exponential approach on a
  slightly curved path is not a spiral), and circular on every probe (a line oscillation
  is not: :mod:`monitor.tracking.circularity`; not tested again once confirmed);
* ``spiral confirmed``: the same with k_c and p_c, at least ``min_turn_confirm`` turn
  observed, slow misfit <= ``max_misfit``, the same direction at the previous refit, a
  period compatible with the configured range;
* ``cleared``: a suspicion whose z falls below 0.75 k_s, or whose speed moved (not while
  too little has been seen since a dropout to judge);
* ``ended``: a confirmed spiral whose regime has seen a quarter of the last confirmed
  period without rotation (or has no motion left), counting only data after the last
  dropout: a gap never ends a spiral.

After a dropout that could hide 1/8 turn (inside the rotation), the regime's fit can turn
inside the dropout, an alias of the rotation across it. The data after the dropout alone
are then tested too (:class:`PostGap`): suspicion and confirmation need their z as well,
the same direction and (confirmation) a rate compatible with the regime's; and a spiral
does not end while they alone show its rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.stats import chi2 as _chi2

STATES = ("steady", "rotation suspected", "spiral confirmed")
STEADY, SUSPECTED, CONFIRMED = STATES


@dataclass(frozen=True)
class PostGap:
    """The rotation test on the data after the last dropout alone: likelihood-ratio z, the
    sign of omega, omega and its std (rad/s)."""

    z: float
    sign: int
    omega: float
    omega_std: float

    def agrees(self, omega: float, omega_std: float) -> bool:
        """The same direction as ``omega`` and a rate within 3 combined std of it."""
        return self.sign * omega > 0 and abs(self.omega - omega) <= 3.0 * math.hypot(self.omega_std, omega_std)


class Deferred:
    """A value computed when first read, by ``compute()``: the state machine reads it only
    when its other conditions hold. ``compute`` reads the tracker as it is: the value must be
    read before the tracker changes (:meth:`StateMachine.step` reads it, then the tracker
    calls :meth:`expire`)."""

    __slots__ = ("_compute", "_value")

    def __init__(self, compute):
        self._compute, self._value = compute, None

    def value(self):
        if self._value is None:
            if self._compute is None:
                raise RuntimeError("a deferred test read after the state it was made of changed")
            self._value, self._compute = self._compute(), None
        return self._value

    def expire(self):
        self._compute = None


class DeferredPostGap(Deferred):
    """A :class:`PostGap` computed when first read (two fits of the rows after the dropout),
    its attributes read through."""

    __slots__ = ()

    def __getattr__(self, name):  # z, sign, omega, omega_std, agrees: those of the value
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.value(), name)


@dataclass(frozen=True)
class Evidence:
    """What the last refit says, for the state machine.

    z : likelihood-ratio z of omega != 0; chi : rotating chi2 over k probes; omega,
    omega_std : rad/s; alpha, alpha_std : growth rate and its std, 1/s; turned : observed
    angle since the onset, rad (gap time excluded); moving : the regime moves; adequate :
    slow misfit <= max_misfit; prev_sign : sign of omega at the previous refit; noise_ready
    : the noise is known; age_s : time since the regime started; data_s : time with data
    since the regime start or the last dropout, whichever is later; speed_moved_rpm :
    change of the speed over the stretch tested (0 when steady); post : the test on the
    data after the last dropout that could hide 1/8 turn alone, or None; circ : (lr, k) of the
    circularity test (:func:`~monitor.tracking.circularity.counter_rotation_lr`, divided by
    the fit's inflation), possibly deferred, or None.
    """

    t: float
    z: float
    chi: float
    k: int
    omega: float
    omega_std: float
    turned: float
    moving: bool
    adequate: bool
    prev_sign: int
    noise_ready: bool
    age_s: float
    data_s: float
    speed_moved_rpm: float = 0.0
    post: PostGap | DeferredPostGap | None = None
    alpha: float = 0.0
    alpha_std: float = 0.0
    circ: Deferred | tuple | None = None


class StateMachine:
    """Detection states, direction and the period that sets the end's hysteresis."""

    def __init__(self, config):
        self.cfg = config
        self._thr = {}
        self._log_growth_min = math.log(config.min_growth_per_turn) / (2 * math.pi)  # per rad turned
        self.reset()

    def reset(self):
        self.state = STEADY
        self.direction = "none"
        self.suspect_dir = 0
        self.confirmed_period = None

    def _chi2(self, p, dof):
        v = self._thr.get((p, dof))
        if v is None:
            v = self._thr[(p, dof)] = float(_chi2.isf(p, dof))
        return v

    @property
    def thresholds(self):
        v = self._thr.get("k")
        if v is None:
            v = self._thr["k"] = (self.cfg.k_suspect, self.cfg.k_confirm)
        return v

    def tests(self, ev: Evidence):
        """(suspect, confirm) of the evidence (no state change)."""
        cfg = self.cfg
        k_s, k_c = self.thresholds
        om = abs(ev.omega)
        plausible = (om >= math.pi / cfg.max_period_s and ev.turned >= math.pi * min(cfg.min_turn_confirm, 0.125)
                     and ev.alpha + 1.96 * ev.alpha_std >= self._log_growth_min * om)
        ready = ev.noise_ready and ev.k > 0 and ev.moving and plausible and not ev.speed_moved_rpm
        z = ev.z
        # the data after the dropout alone must show the rotation too (not an alias across it);
        # read last, only when the other conditions hold (a DeferredPostGap is computed then)
        suspect = (ready and z >= k_s and ev.chi >= self._chi2(cfg.p_suspect, 2 * ev.k)
                   and (ev.post is None or self.state == CONFIRMED
                        or (ev.post.z >= k_s and ev.post.agrees(ev.omega, ev.omega_std)))
                   and (self.state == CONFIRMED or self.circular(ev)))
        in_range = (om + 1.96 * ev.omega_std >= 2 * math.pi / cfg.max_period_s
                    and om - 1.96 * ev.omega_std <= 2 * math.pi / cfg.min_period_s)
        confirm = (suspect and ev.adequate and z >= k_c and ev.chi >= self._chi2(cfg.p_confirm, 2 * ev.k)
                   and ev.turned >= 2 * math.pi * cfg.min_turn_confirm and in_range)
        return suspect, confirm, ready

    def step(self, ev: Evidence):
        """Apply the evidence. Returns (alarms, forecast): alarms a list of (kind, text),
        forecast True when the forecast should be recomputed (a confirmed spiral goes on)."""
        k_s = self.thresholds[0]
        suspect, confirm, ready = self.tests(ev)
        sgn = 1 if ev.omega > 0 else -1
        consistent = ev.prev_sign == sgn
        out, forecast = [], False
        if self.state == STEADY and suspect:
            self.state, self.suspect_dir = SUSPECTED, sgn
            self.direction = _dir(sgn)
            out.append(("suspected", "rotation suspected"))
        if self.state == SUSPECTED:
            if confirm and sgn == self.suspect_dir and consistent:
                self.state = CONFIRMED
                self.confirmed_period = 2 * math.pi / abs(ev.omega)
                forecast = True
                out.append(("confirmed", "spiral confirmed"))
            elif suspect and sgn != self.suspect_dir:
                self.suspect_dir = sgn  # direction changed: the suspicion starts over
                self.direction = _dir(sgn)
                out.append(("", ""))  # a change without an alarm
            elif self._gap_holds(ev):
                pass  # too little seen since a dropout to judge: a dropout never clears a suspicion
            elif ev.speed_moved_rpm or not (ready and ev.z >= k_s * 0.75):
                self.reset()
                why = (f"the speed changed by {ev.speed_moved_rpm:.0f} rpm: the vector turns with the speed, "
                       "not with a hot spot" if ev.speed_moved_rpm else
                       f"rotation no longer significant (likelihood-ratio z = {ev.z:.1f})")
                out.append(("cleared", why))
        elif self.state == CONFIRMED:
            cur = 1 if self.direction == "forward" else -1
            if confirm and consistent and sgn != cur:
                self.direction = _dir(sgn)
                self.confirmed_period = 2 * math.pi / abs(ev.omega)
                forecast = True
                out.append(("confirmed", "spiral direction changed"))
            elif suspect and sgn == cur:
                if confirm:  # the hysteresis period only from a fit that would confirm
                    self.confirmed_period = 2 * math.pi / abs(ev.omega)
                forecast = True
            elif not ev.speed_moved_rpm and not self._post_rotates(ev, cur):
                quarter = 0.25 * (self.confirmed_period or 0.0)
                if (ev.age_s >= quarter or not ev.moving) and ev.data_s >= quarter:
                    self.reset()
                    out.append(("ended", f"spiral ended: the vector no longer turns (likelihood-ratio z = "
                                         f"{ev.z:.1f}, {ev.data_s / 60:.0f} min of data without rotation)"))
        return out, forecast

    def circular(self, ev: Evidence) -> bool:
        """The rotation is circular on every probe: the circularity test's ratio (chi2, 2 k
        dof) is below its quantile at ``p_suspect``. A vector oscillating along a line fails
        it. A confirmed spiral is not tested again (a change of its shape never ends it)."""
        if ev.circ is None:
            return True
        lr, k = ev.circ.value() if isinstance(ev.circ, Deferred) else ev.circ
        return k == 0 or lr <= self._chi2(self.cfg.p_suspect, 2 * k)

    def _gap_holds(self, ev: Evidence) -> bool:
        """A suspicion whose rotation the regime's fit still shows (z >= 0.75 k_s) holds while
        the data after the last dropout that could hide 1/8 turn cover less than the angle
        suspicion needs (their test, :class:`PostGap`, cannot judge yet)."""
        return (ev.post is not None and not ev.speed_moved_rpm and ev.z >= 0.75 * self.thresholds[0]
                and ev.turned < math.pi * min(self.cfg.min_turn_confirm, 0.125))

    def _post_rotates(self, ev: Evidence, cur: int) -> bool:
        """The data after the last dropout alone still show the rotation (direction ``cur``):
        the spiral has not ended, whatever the regime's fit across the dropout says."""
        return ev.post is not None and ev.post.sign == cur and ev.post.z >= self.thresholds[0]

    def to_dict(self) -> dict:
        return {"state": self.state, "direction": self.direction, "suspect_dir": self.suspect_dir,
                "confirmed_period": self.confirmed_period}

    @classmethod
    def from_dict(cls, config, d: dict) -> "StateMachine":
        sm = cls(config)
        sm.state, sm.direction = d["state"], d["direction"]
        sm.suspect_dir, sm.confirmed_period = d["suspect_dir"], d["confirmed_period"]
        return sm


def _dir(sgn):
    return "forward" if sgn > 0 else "backward"
