"""Slow-roll compensation (Bently practice).

At a few hundred rpm the dynamic response is negligible and the 1x vector a probe reads is
its runout: mechanical (shaft bow, out-of-roundness of the track) and electrical (the
probe's view of the material's conductivity and permeability). It turns with the shaft like
the response, so it is removed vectorially from every later vector of that probe:

    z_comp = z - z_sr,    z = (A_pp / 2) exp(-i phi_lag)

(THEORY.md section 7). The slow-roll vector is measured (:func:`slow_roll_vectors`: the mean
phasor of the good vectors inside a slow-roll speed window) or given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monitor.extract.errors import ExtractError


def phasor(amplitude_um_pp, phase_lag_deg):
    """z = (A_pp / 2) exp(-i phi_lag), um."""
    return 0.5 * np.asarray(amplitude_um_pp, float) * np.exp(-1j * np.deg2rad(np.asarray(phase_lag_deg, float)))


def polar(z):
    """(A_pp, phi_lag) of the phasor z: A = 2 |z|, phi = -arg z mod 360 (degrees in [0, 360))."""
    z = np.asarray(z, complex)
    return 2.0 * np.abs(z), np.mod(-np.rad2deg(np.angle(z)), 360.0) % 360.0


@dataclass(frozen=True, kw_only=True)
class SlowRoll:
    """The slow-roll vector of one probe.

    Attributes
    ----------
    probe : str
    amplitude_um_pp, phase_lag_deg : float
        The vector (um pp, degrees lag).
    source : str
        "given", or "measured <lo>-<hi> rpm".
    n : int
        Vectors averaged (0 when given).
    speed_rpm : float or None
        Their mean speed, rpm (None when given).
    """

    probe: str
    amplitude_um_pp: float
    phase_lag_deg: float
    source: str = "given"
    n: int = 0
    speed_rpm: float | None = None

    @property
    def z(self) -> complex:
        return complex(phasor(self.amplitude_um_pp, self.phase_lag_deg))

    def to_dict(self) -> dict:
        return {"probe": self.probe, "amplitude_um_pp": self.amplitude_um_pp, "phase_lag_deg": self.phase_lag_deg,
                "source": self.source, "n": self.n, "speed_rpm": self.speed_rpm}


def slow_roll_vectors(probe, amplitude_um_pp, phase_lag_deg, speed_rpm, quality=None, *, speed_window_rpm=(200.0, 600.0),
                      min_vectors: int = 3) -> dict:
    """Measure the slow-roll vector of every probe: the mean phasor inside a speed window.

        z_sr = (1 / n) sum z_k,   over the good vectors with lo <= speed_k <= hi

    Parameters
    ----------
    probe, amplitude_um_pp, phase_lag_deg, speed_rpm : array_like
        Columns of a sample table (``records.SAMPLE_COLUMNS``).
    quality : array_like of str or None
        Only "good" vectors are used (None: all).
    speed_window_rpm : (float, float)
        Slow-roll speeds, rpm (default 200-600: "a few hundred rpm").
    min_vectors : int
        A probe with fewer vectors in the window gets no slow-roll vector.

    Returns
    -------
    dict
        probe -> :class:`SlowRoll`; probes without enough vectors are left out.
    """
    lo, hi = map(float, speed_window_rpm)
    if not (0 <= lo < hi):
        raise ExtractError(f"slow-roll speed window {lo:g}-{hi:g} rpm: need 0 <= low < high")
    probe = np.asarray(probe, object)
    spd = np.asarray(speed_rpm, float)
    z = phasor(amplitude_um_pp, phase_lag_deg)
    sel = (spd >= lo) & (spd <= hi) & np.isfinite(z)
    if quality is not None:
        sel &= np.asarray(quality, object) == "good"
    out = {}
    for name in dict.fromkeys(probe[sel]):
        m = sel & (probe == name)
        if m.sum() < min_vectors:
            continue
        a, ph = polar(z[m].mean())
        out[str(name)] = SlowRoll(probe=str(name), amplitude_um_pp=float(a), phase_lag_deg=float(ph),
                                  source=f"measured {lo:g}-{hi:g} rpm", n=int(m.sum()), speed_rpm=float(spd[m].mean()))
    return out


def compensate(probe, amplitude_um_pp, phase_lag_deg, slow_roll: dict):
    """Subtract the slow-roll vector of each probe: z - z_sr; probes without one are unchanged.

    Returns
    -------
    (ndarray, ndarray)
        Compensated amplitude (um pp) and phase lag (degrees in [0, 360)).
    """
    probe = np.asarray(probe, object)
    z = phasor(amplitude_um_pp, phase_lag_deg)
    for name, sr in slow_roll.items():
        z = np.where(probe == name, z - sr.z, z)
    return polar(z)


def compensate_sample(sample, slow_roll: dict):
    """One ``records.Sample`` with its probe's slow-roll vector subtracted (unchanged without one)."""
    sr = slow_roll.get(sample.probe)
    if sr is None:
        return sample
    from monitor.io.records import Sample

    return Sample.from_phasor(sample.t, sample.probe, sample.z - sr.z, sample.speed_rpm, sample.quality)


def compensate_samples(samples, slow_roll: dict):
    """A copy of a sample DataFrame (``records.SAMPLE_COLUMNS``) with the slow roll subtracted."""
    out = samples.copy()
    a, ph = compensate(out["probe"].to_numpy(), out["amplitude_um_pp"].to_numpy(), out["phase_lag_deg"].to_numpy(),
                       slow_roll)
    out["amplitude_um_pp"] = a
    out["phase_lag_deg"] = ph
    return out


def parse_slow_roll(text: str) -> dict:
    """Given slow-roll vectors ``"NAME=AMP@PHASE,NAME=AMP@PHASE"`` (um pp, degrees lag) -> probe -> SlowRoll."""
    out = {}
    for part in filter(None, (s.strip() for s in text.split(","))):
        name, sep, vec = part.rpartition("=")
        amp, sep2, ph = vec.partition("@")
        try:
            a, p = float(amp), float(ph)
        except ValueError:
            a = p = float("nan")
        if not sep or not sep2 or not name.strip() or not (np.isfinite(a) and np.isfinite(p)) or a < 0:
            raise ExtractError(f"slow-roll vector {part!r}: expected NAME=AMPLITUDE@PHASE (um pp >= 0, degrees lag)")
        out[name.strip()] = SlowRoll(probe=name.strip(), amplitude_um_pp=a, phase_lag_deg=p % 360.0)
    return out


def apply_slow_roll(recording, slow_roll):
    """A copy of ``recording`` with the slow roll subtracted and recorded in its metadata.

    Parameters
    ----------
    recording : records.Recording
    slow_roll : dict or tuple
        probe -> :class:`SlowRoll` (given vectors), or a speed window (lo, hi) rpm in which
        the vectors are measured from the recording itself (:func:`slow_roll_vectors`).

    Returns
    -------
    records.Recording
        Samples compensated (:func:`compensate_samples`); ``metadata.extra["slow_roll"]``
        holds the vectors used (``SlowRoll.to_dict``).

    Raises
    ------
    ExtractError
        A measured window in which no probe has enough good vectors.
    """
    from dataclasses import replace

    from monitor.io.records import Metadata

    s = recording.samples
    if isinstance(slow_roll, dict):
        used = dict(slow_roll)
    else:
        used = slow_roll_vectors(s["probe"].to_numpy(), s["amplitude_um_pp"].to_numpy(), s["phase_lag_deg"].to_numpy(),
                                 s["speed_rpm"].to_numpy(), s["quality"].to_numpy(), speed_window_rpm=slow_roll)
        if not used:
            lo, hi = slow_roll
            raise ExtractError(f"slow roll: no probe has 3 good vectors between {lo:g} and {hi:g} rpm "
                               f"(speeds in the recording: {s['speed_rpm'].min():g}-{s['speed_rpm'].max():g} rpm)")
    md = recording.metadata or Metadata(machine="")
    md = replace(md, extra={**md.extra, "slow_roll": {k: v.to_dict() for k, v in used.items()}})
    return replace(recording, samples=compensate_samples(s, used), metadata=md)


def slow_roll_spec(given: str | None = None, window: str | None = None):
    """The ``slow_roll`` argument of :func:`apply_slow_roll` from the command-line texts
    ``--slow-roll NAME=AMP@PHASE,...`` or ``--slow-roll-rpm LOW:HIGH``; None when neither."""
    if given and window:
        raise ExtractError("give --slow-roll or --slow-roll-rpm, not both")
    if given:
        return parse_slow_roll(given)
    if window:
        return parse_rpm_range(window, "--slow-roll-rpm")
    return None


def parse_rpm_range(text: str, what: str) -> tuple:
    """``"LOW:HIGH"`` rpm -> (low, high), 0 <= low < high; ``what`` names the option in the error."""
    lo, sep, hi = text.partition(":")
    try:
        v = (float(lo), float(hi))
    except ValueError:
        v = None
    if not sep or v is None or not (0 <= v[0] < v[1]):
        raise ExtractError(f"{what} {text!r}: expected LOW:HIGH rpm with 0 <= LOW < HIGH")
    return v

