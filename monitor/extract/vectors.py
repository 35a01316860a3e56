"""From raw probe waveforms and a keyphasor to 1x (and 2x, DC gap) vectors with quality flags.

One vector per probe and per block of ``per_revs`` consecutive revolutions:

    z_1 = 2 s mean_k X_1,k   (um, 0-peak phasor: A_pp = 2 |z_1|, phi_lag = -arg z_1)
    z_2 = 2 s mean_k X_2,k   (2x, phase in degrees of the 2x cycle)
    gap = mean_k X_0,k       (channel units, the DC gap voltage of a proximity probe)

with X_m,k the order-tracked harmonics of revolution k (:mod:`monitor.extract.order`) and
s the scale in um per channel unit (1 / sensitivity). The vector is stamped at the middle of
its block (the centre of the averaging window), its speed is 60 fs N_rev / (samples in the
block) rpm. A block never spans a missed keyphasor pulse: no vector is made up where the
shaft angle is unknown.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from monitor.extract.errors import ExtractError
from monitor.extract.keyphasor import KeyphasorEdges, Revolutions, _ro, detect_edges, revolutions
from monitor.extract.order import _runs, auto_points, harmonics

#: quality flags (bit values) a vector may carry; every flag makes the sample "bad"
FLAGS = {
    "clipped": 1,  # a raw sample in the block at the channel's rail or full scale
    "no_signal": 2,  # the channel is flat over a revolution (disconnected, all zeros)
    "speed_out_of_range": 4,  # block speed outside the configured range
    "sample_rate_low": 8,  # fewer raw samples per revolution than min_samples_per_rev
}


def flag_names(mask: int) -> tuple:
    """Names of the flags set in ``mask`` (see :data:`FLAGS`)."""
    return tuple(k for k, v in FLAGS.items() if int(mask) & v)


@dataclass(frozen=True, kw_only=True)
class ProbeSignal:
    """One raw probe channel.

    Attributes
    ----------
    name : str
        Probe name (as in the machine file / recording metadata).
    data : ndarray
        Raw samples, channel units (V for a proximity probe, or um).
    um_per_unit : float
        Scale s, um per channel unit: 1 / sensitivity (sensitivity 7.87 mV/um, i.e. 200
        mV/mil, gives s = 127.06 um/V). Negative to invert the sign of a channel.
    unit : str
        Channel unit, for the gap voltage.
    full_scale : tuple of float or None
        (low, high) range of the acquisition; samples at or beyond it are clipped. None:
        clipping is detected as a run at the channel's extreme value (see :func:`clipped_samples`).
    """

    name: str
    data: np.ndarray
    um_per_unit: float = 1.0
    unit: str = "um"
    full_scale: tuple | None = None


def clipped_samples(x, full_scale=None, *, min_run: int = 8) -> np.ndarray:
    """Mask of clipped samples of one channel.

    With a known full scale (lo, hi), a sample is clipped when x <= lo or x >= hi (to 1e-6
    of the range). Without one, a saturated input shows as a flat top: a run of at least
    ``max(min_run, M/16)`` equal samples at the channel's overall minimum or maximum (M:
    median samples per revolution, handled by the caller through ``min_run``). A quantised
    sinusoid holds its peak for about sqrt(2 q / A) / pi of a turn (q the quantisation
    step, A the amplitude), under 1/16 for A > 50 q.
    """
    x = np.asarray(x, float)
    if full_scale is not None:
        lo, hi = float(full_scale[0]), float(full_scale[1])
        tol = 1e-6 * (hi - lo)
        return (x <= lo + tol) | (x >= hi - tol)
    out = np.zeros(x.size, bool)
    if x.size == 0:
        return out
    for rail in (np.min(x), np.max(x)):
        at = np.flatnonzero(x == rail)  # few samples, unless the channel is clipped
        # runs of consecutive indices
        brk = np.flatnonzero(np.diff(at) != 1)
        s = np.concatenate([[0], brk + 1])
        e = np.concatenate([brk + 1, [at.size]])
        for a, b in zip(at[s[(e - s) >= min_run]], at[e[(e - s) >= min_run] - 1]):
            out[a: b + 1] = True
    return out


@dataclass(frozen=True, kw_only=True)
class ProbeVectors:
    """The vectors of one probe (arrays over blocks of revolutions).

    Attributes
    ----------
    probe : str
    z1_um, z2_um : ndarray of complex
        1x and 2x phasors, um 0-peak: the probe signal is Re(z1 e^{i theta} + z2 e^{2 i theta}).
    gap : ndarray
        Mean of the raw signal over the block, channel units (DC gap voltage).
    flags : ndarray of int
        Bit mask of :data:`FLAGS`; 0 is good.
    unit : str
        Unit of ``gap``.
    """

    probe: str
    z1_um: np.ndarray
    z2_um: np.ndarray
    gap: np.ndarray
    flags: np.ndarray
    unit: str = "um"

    @property
    def amplitude_um_pp(self) -> np.ndarray:
        """1x amplitude 2 |z1|, um pp."""
        return 2.0 * np.abs(self.z1_um)

    @property
    def phase_lag_deg(self) -> np.ndarray:
        """1x phase lag -arg z1, degrees in [0, 360)."""
        return np.mod(-np.rad2deg(np.angle(self.z1_um)), 360.0) % 360.0

    @property
    def amplitude_2x_um_pp(self) -> np.ndarray:
        return 2.0 * np.abs(self.z2_um)

    @property
    def phase_2x_lag_deg(self) -> np.ndarray:
        """2x phase lag, degrees of the 2x cycle in [0, 360)."""
        return np.mod(-np.rad2deg(np.angle(self.z2_um)), 360.0) % 360.0

    @property
    def quality(self) -> np.ndarray:
        """"good" where no flag is set, else "bad" (data contract quality)."""
        return np.where(self.flags == 0, "good", "bad").astype(object)


@dataclass(frozen=True, kw_only=True)
class Extraction:
    """Vectors of every probe over common blocks of revolutions.

    Attributes
    ----------
    t_s, t_start_s, t_end_s : ndarray
        Block middle, first and last keyphasor event, s (t0 + position / fs).
    speed_rpm : ndarray
        Mean speed over the block, rpm.
    revs : int
        Revolutions per block.
    probes : tuple of ProbeVectors
    edges : KeyphasorEdges
    revolutions : Revolutions
    diagnostics : dict
        Counts: keyphasor events, revolutions, invalid ones (missed pulses, dropouts) and the
        spans they cover, revolutions left over (too few to fill a block before a gap),
        resampling points, thresholds.
    """

    t_s: np.ndarray
    t_start_s: np.ndarray
    t_end_s: np.ndarray
    speed_rpm: np.ndarray
    revs: int
    probes: tuple
    edges: KeyphasorEdges
    revolutions: Revolutions
    diagnostics: dict = field(default_factory=dict)

    def probe(self, name: str) -> ProbeVectors:
        for p in self.probes:
            if p.probe == name:
                return p
        raise KeyError(name)

    @property
    def n(self) -> int:
        return int(self.t_s.size)


def _blocks(valid, per_revs: int):
    """Starts of blocks of ``per_revs`` consecutive valid revolutions, and the revolutions left over."""
    starts, left = [], 0
    for a, b in _runs(valid):
        nb = (b - a) // per_revs
        starts.extend(a + per_revs * np.arange(nb))
        left += (b - a) - nb * per_revs
    return np.asarray(starts, np.int64), left


def extract(probes, keyphasor, fs_hz: float, *, t0_s: float = 0.0, per_revs: int = 1, points_per_rev: int | None = None,
            speed_range_rpm=(None, None), min_samples_per_rev: int = 32, polarity: str = "auto",
            hysteresis: float = 0.2, keyphasor_name: str = "keyphasor") -> Extraction:
    """Order-tracked 1x, 2x and gap vectors of every probe, per block of revolutions.

    Parameters
    ----------
    probes : sequence of ProbeSignal
        Probe channels, each as long as ``keyphasor``.
    keyphasor : array_like
        Once-per-turn channel (:func:`monitor.extract.keyphasor.detect_edges`).
    fs_hz : float
        Sample rate, Hz (> 0).
    t0_s : float
        Time of sample 0, s since the epoch.
    per_revs : int
        Revolutions per vector (>= 1): the harmonics of the revolutions are averaged,
        which divides the noise variance by ``per_revs``.
    points_per_rev : int or None
        Resampling points per revolution (>= 8); None: :func:`monitor.extract.order.auto_points`.
    speed_range_rpm : (float or None, float or None)
        Vectors whose speed is outside are flagged ``speed_out_of_range``.
    min_samples_per_rev : int
        Fewer raw samples per revolution flag ``sample_rate_low``: linear interpolation
        attenuates the 1x by about (pi / M)^2 / 3 with M samples per turn (1 % at M = 18).
    polarity, hysteresis :
        Passed to :func:`detect_edges`.
    keyphasor_name : str
        For messages.

    Returns
    -------
    Extraction

    Raises
    ------
    ExtractError
        Mismatched channel lengths, no keyphasor edges, bad settings.

    Examples
    --------
    A 1x of 50 um pp lagging 30 degrees behind the keyphasor, 3000 rpm, 25.6 kHz:

    >>> fs, f = 25600.0, 50.0
    >>> t = np.arange(int(fs)) / fs
    >>> th = 2 * np.pi * f * t
    >>> x = 25.0 * np.cos(th - np.deg2rad(30.0))
    >>> psi = (th + np.pi) % (2 * np.pi) - np.pi          # notch edge at theta = 0, 2 pi, ...
    >>> kp = -2 * np.clip(0.5 + psi / 0.04, 0, 1) * np.clip(0.5 + (0.3 - psi) / 0.04, 0, 1)
    >>> ex = extract([ProbeSignal(name="X", data=x)], kp, fs, per_revs=10)
    >>> p = ex.probe("X")
    >>> round(float(p.amplitude_um_pp[0]), 2), round(float(p.phase_lag_deg[0]), 2)
    (50.0, 30.0)
    """
    if not (np.isfinite(fs_hz) and fs_hz > 0):
        raise ExtractError(f"sample rate {fs_hz!r} Hz must be > 0")
    if int(per_revs) != per_revs or per_revs < 1:
        raise ExtractError(f"per_revs={per_revs!r} must be an integer >= 1")
    if points_per_rev is not None and (int(points_per_rev) != points_per_rev or points_per_rev < 8):
        raise ExtractError(f"points_per_rev={points_per_rev!r} must be an integer >= 8")
    per_revs = int(per_revs)
    kp = np.asarray(keyphasor, float)
    probes = tuple(probes)
    if not probes:
        raise ExtractError("no probe channels to extract")
    names = [p.name for p in probes]
    if len(set(names)) != len(names):
        raise ExtractError(f"probe names repeat: {names}")
    for p in probes:
        if np.asarray(p.data).shape != kp.shape:
            raise ExtractError(f"channel {p.name!r} has {np.asarray(p.data).size} samples, keyphasor "
                               f"{keyphasor_name!r} has {kp.size}: channels of one recording must be equally long")
        if not (np.isfinite(p.um_per_unit) and p.um_per_unit != 0):
            raise ExtractError(f"channel {p.name!r}: scale {p.um_per_unit!r} um per {p.unit} must be finite and non-zero")
    edges = detect_edges(kp, polarity=polarity, hysteresis=hysteresis, channel=keyphasor_name)
    revs = revolutions(edges, fs_hz)
    X = np.vstack([np.asarray(p.data, float) for p in probes])
    finite = np.isfinite(X)
    if not finite.all():
        bad = [p.name for p, f in zip(probes, finite) if not f.all()]
        raise ExtractError(f"channel(s) {bad} hold non-finite samples")
    M = revs.samples
    points = auto_points(M) if points_per_rev is None else np.full(M.size, int(points_per_rev), np.int64)
    H = harmonics(X, revs.start, revs.end, revs.valid, points)  # (P, R, 3)

    # per-revolution flags
    R = M.size
    rev_flags = np.zeros((len(probes), R), np.int64)
    rev_flags |= np.where(M < min_samples_per_rev, FLAGS["sample_rate_low"], 0)[None, :]
    i_a = np.clip(np.floor(revs.start).astype(np.int64), 0, kp.size - 1)
    i_b = np.clip(np.ceil(revs.end).astype(np.int64), 0, kp.size - 1)
    med_m = float(np.median(M[revs.valid])) if revs.valid.any() else float(np.median(M))
    for ip, p in enumerate(probes):
        x = X[ip]
        clip = clipped_samples(x, p.full_scale, min_run=max(8, int(med_m / 16)))
        cc = np.concatenate([[0], np.cumsum(clip)])
        rev_flags[ip] |= np.where(cc[i_b + 1] - cc[i_a] > 0, FLAGS["clipped"], 0)
        # flat over the revolution: peak-to-peak below 1e-9 of the level (all zeros, disconnected)
        hi = np.maximum.reduceat(x, i_a) if R else np.zeros(0)
        lo = np.minimum.reduceat(x, i_a) if R else np.zeros(0)
        # reduceat runs to the next start; the last revolution ends at i_b
        if R:
            hi[-1], lo[-1] = x[i_a[-1]: i_b[-1] + 1].max(), x[i_a[-1]: i_b[-1] + 1].min()
        flat = (hi - lo) <= 1e-9 * np.maximum(1.0, np.abs(hi))
        rev_flags[ip] |= np.where(flat, FLAGS["no_signal"], 0)

    # blocks
    b0, left = _blocks(revs.valid, per_revs)
    nb = b0.size
    idx = b0[:, None] + np.arange(per_revs)[None, :]  # (nb, per_revs)
    s_pos = revs.start[b0] if nb else np.zeros(0)
    e_pos = revs.end[b0 + per_revs - 1] if nb else np.zeros(0)
    speed = 60.0 * fs_hz * per_revs / (e_pos - s_pos) if nb else np.zeros(0)
    lo_rpm, hi_rpm = speed_range_rpm
    out_range = np.zeros(nb, bool)
    if lo_rpm is not None:
        out_range |= speed < lo_rpm
    if hi_rpm is not None:
        out_range |= speed > hi_rpm
    pv = []
    for ip, p in enumerate(probes):
        h = H[ip][idx].mean(axis=1) if nb else np.zeros((0, 3), complex)
        fl = np.bitwise_or.reduce(rev_flags[ip][idx], axis=1) if nb else np.zeros(0, np.int64)
        fl = fl | np.where(out_range, FLAGS["speed_out_of_range"], 0)
        s = float(p.um_per_unit)
        pv.append(ProbeVectors(probe=p.name, z1_um=_ro(2.0 * s * h[:, 1], complex), z2_um=_ro(2.0 * s * h[:, 2], complex),
                               gap=_ro(h[:, 0].real), flags=_ro(fl, np.int64), unit=p.unit))
    inv = ~revs.valid
    gaps_s = float(np.sum((revs.end - revs.start)[inv]) / fs_hz)
    diag = {
        "keyphasor_events": int(edges.index.size),
        "keyphasor_polarity": edges.polarity,
        "keyphasor_thresholds": [edges.low, edges.high],
        "keyphasor_short_pulses": edges.short_pulses,
        "keyphasor_extra_edges": revs.extra_edges,
        "revolutions": int(R),
        "revolutions_invalid": int(inv.sum()),
        "invalid_span_s": gaps_s,
        "revolutions_left_over": int(left),
        "points_per_rev": [int(points.min()), int(points.max())] if R else [0, 0],
        "samples_per_rev": [float(M.min()), float(M.max())] if R else [0.0, 0.0],
        "per_revs": per_revs,
        "sample_rate_hz": float(fs_hz),
    }
    return Extraction(t_s=_ro(t0_s + 0.5 * (s_pos + e_pos) / fs_hz), t_start_s=_ro(t0_s + s_pos / fs_hz),
                      t_end_s=_ro(t0_s + e_pos / fs_hz), speed_rpm=_ro(speed), revs=per_revs, probes=tuple(pv),
                      edges=edges, revolutions=revs, diagnostics=diag)
