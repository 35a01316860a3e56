"""Raw probe waveforms and a keyphasor synthesised from the 1x truth of a simulated recording.

The slow-time simulator (``simulate``) gives the noiseless 1x phasor z_p(t) of every probe
(truth columns ``z_re_um[p]``, ``z_im_um[p]``: response, bow and runout) and the speed n(t).
Over a window of it, this module writes what a test-stand acquisition would record:

    theta(t) = 2 pi integral n(t)/60 dt                 (shaft angle, 0 at each keyphasor event)
    x_p(t)   = Re(z_p(t) e^{i theta}) + Re(z2_p e^{2 i theta}) + s_p(theta) + noise   (um)
    v_p(t)   = gap + S x_p(t)                            (V, sensitivity S in V/um)

- z_p(t): the truth, linearly interpolated in time (speed ramps included);
- z2_p: a constant 2x vector of ``x2_fraction`` times the probe's median 1x amplitude;
- s_p: a scratch on the probe track (a Gaussian dip of ``scratch_um`` depth d and
  ``scratch_width_deg`` width w, fixed on the rotor at angle beta = 90 + 40 p degrees): its
  m-th harmonic is the 0-peak phasor -d w sqrt(2/pi) e^{-m^2 w^2/2} e^{-i m beta}, added to the
  1x and 2x truth; slow roll removes it;
- noise: white, Gaussian, of variance |z_p|^2 / 2 / 10^(snr/10) (SNR against the probe's
  median 1x power);
- keyphasor: a notch, ``kp_depth_v`` deep and ``kp_width_deg`` wide with linear edges of
  ``kp_rise_s``, whose leading edge comes at theta = 2 pi k plus a Gaussian jitter of
  ``jitter_s`` (in time), plus white noise of ``kp_noise_v``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monitor.io.raw import RawChannel, RawRecording
from monitor.io.records import DataError


@dataclass(frozen=True, kw_only=True)
class RawSpec:
    """Settings of the raw synthesis (units in the names; see the module docstring)."""

    t_start_s: float = 0.0  # window start, s after the recording's start
    duration_s: float = 10.0
    fs_hz: float = 25600.0
    snr_db: float | None = 20.0  # None: no noise
    jitter_s: float = 0.0
    x2_fraction: float = 0.2
    scratch_um: float = 0.0
    scratch_width_deg: float = 3.0
    gap_v: float = -8.0
    sensitivity_mv_per_um: float = 7.87  # 200 mV/mil
    kp_depth_v: float = 4.0
    kp_width_deg: float = 15.0
    kp_rise_s: float = 100e-6
    kp_noise_v: float = 0.02
    seed: int = 0
    probes: tuple | None = None  # None: every probe of the truth table


@dataclass(frozen=True, kw_only=True)
class RawSimulation:
    """What :func:`synthesize` returns.

    Attributes
    ----------
    raw : RawRecording
        Keyphasor channel ``KP`` (V) and one channel per probe (V, with its scale).
    truth_t_s : ndarray
        Times of the truth rows used (s since the epoch).
    truth_speed_rpm : ndarray
    truth_z : dict
        probe -> complex ndarray: the 1x phasor (um 0-peak) at ``truth_t_s``, scratch included.
    scratch_z : dict
        probe -> the scratch's 1x phasor (a slow-roll vector), um 0-peak.
    z2 : dict
        probe -> the constant 2x phasor (scratch included), um 0-peak.
    spec : RawSpec
    """

    raw: RawRecording
    truth_t_s: np.ndarray
    truth_speed_rpm: np.ndarray
    truth_z: dict
    scratch_z: dict
    z2: dict
    spec: RawSpec

    def z_at(self, probe: str, t_s) -> np.ndarray:
        """True 1x phasor of ``probe`` at times ``t_s`` (linear interpolation of the truth)."""
        z = self.truth_z[probe]
        t = np.asarray(t_s, float)
        return np.interp(t, self.truth_t_s, z.real) + 1j * np.interp(t, self.truth_t_s, z.imag)

    def speed_at(self, t_s) -> np.ndarray:
        return np.interp(np.asarray(t_s, float), self.truth_t_s, self.truth_speed_rpm)


def _ramp(u):
    return np.clip(0.5 + u, 0.0, 1.0)


def synthesize(recording, spec: RawSpec = RawSpec()) -> RawSimulation:
    """Raw waveforms of a window of a simulated recording (see the module docstring).

    Parameters
    ----------
    recording : records.Recording
        With a truth table (``simulate(...).recording``): columns ``t_s``, ``speed_rpm``,
        ``z_re_um[p]``, ``z_im_um[p]``.
    spec : RawSpec

    Returns
    -------
    RawSimulation

    Raises
    ------
    DataError
        No truth table, a window outside it, a probe without finite truth in the window.
    """
    tr = recording.truth
    if tr is None or len(tr) < 2:
        raise DataError("raw synthesis needs the simulator's truth table (a recording from simulate, with truth)")
    if not (spec.fs_hz > 0 and spec.duration_s > 0):
        raise DataError(f"raw synthesis: fs {spec.fs_hz:g} Hz and duration {spec.duration_s:g} s must be > 0")
    n = int(round(spec.duration_s * spec.fs_hz))
    if n > 200_000_000:
        raise DataError(f"raw synthesis: {n} samples per channel is too many (duration x sample rate)")
    tt = tr["t_s"].to_numpy(float)
    t0 = (recording.metadata.start_time if recording.metadata and recording.metadata.start_time is not None
          else float(tt[0])) + spec.t_start_s
    t1 = t0 + n / spec.fs_hz
    if t0 < tt[0] - 1e-9 or t1 > tt[-1] + 1e-9:
        raise DataError(f"raw window {t0 - tt[0]:g}..{t1 - tt[0]:g} s is outside the truth table "
                        f"(0..{tt[-1] - tt[0]:g} s)")
    names = [c[len("z_re_um["):-1] for c in tr.columns if c.startswith("z_re_um[")]
    if spec.probes is not None:
        unknown = [p for p in spec.probes if p not in names]
        if unknown:
            raise DataError(f"raw synthesis: probe(s) {unknown} not in the truth table (probes: {names})")
        names = list(spec.probes)
    rows = np.flatnonzero((tt >= tt[tt <= t0 + 1e-9].max() - 1e-9) & (tt <= tt[tt >= t1 - 1e-9].min() + 1e-9))
    t_rows = tt[rows]
    rng = np.random.default_rng(spec.seed)
    t = t0 + np.arange(n) / spec.fs_hz
    rpm = np.interp(t, t_rows, tr["speed_rpm"].to_numpy(float)[rows])
    f = rpm / 60.0
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) / spec.fs_hz)]) * 2 * np.pi
    w = 2 * np.pi * f

    # keyphasor: notch whose leading edge is at theta = 2 pi k (+ jitter)
    k = np.floor(theta / (2 * np.pi) + 0.5)
    nk = int(k.max() - k.min() + 1)
    jit = spec.jitter_s * rng.standard_normal(nk) if spec.jitter_s > 0 else np.zeros(nk)
    with np.errstate(divide="ignore", invalid="ignore"):
        since = np.where(w > 0, (theta - 2 * np.pi * k) / w, np.inf) - jit[(k - k.min()).astype(int)]
        width = np.where(w > 0, np.deg2rad(spec.kp_width_deg) / w, np.inf)
    notch = _ramp(since / spec.kp_rise_s) * _ramp((width - since) / spec.kp_rise_s)
    kp = spec.gap_v - spec.kp_depth_v * notch
    if spec.kp_noise_v > 0:
        kp = kp + spec.kp_noise_v * rng.standard_normal(n)

    S = spec.sensitivity_mv_per_um * 1e-3
    chans = [RawChannel(name="KP", data=kp, unit="V", role="keyphasor")]
    truth_z, scratch_z, z2s = {}, {}, {}
    e1, e2 = np.exp(1j * theta), np.exp(2j * theta)
    for j, p in enumerate(names):
        zr = tr[f"z_re_um[{p}]"].to_numpy(float)[rows] + 1j * tr[f"z_im_um[{p}]"].to_numpy(float)[rows]
        if not np.all(np.isfinite(zr)):
            raise DataError(f"raw synthesis: probe {p!r} has no 1x truth in the window (speed below the "
                            f"scenario's min_speed_rpm?)")
        z1 = np.interp(t, t_rows, zr.real) + 1j * np.interp(t, t_rows, zr.imag)
        a1 = float(np.median(np.abs(zr)))
        z2 = spec.x2_fraction * a1 * np.exp(-1j * np.deg2rad(60.0 + 45.0 * j))
        x = (z1 * e1).real + (z2 * e2).real
        beta = np.deg2rad(90.0 + 40.0 * j)
        zs = zs2 = 0j
        if spec.scratch_um > 0:
            ws = np.deg2rad(spec.scratch_width_deg)
            d = (theta - beta + np.pi) % (2 * np.pi) - np.pi
            x = x - spec.scratch_um * np.exp(-0.5 * (d / ws) ** 2)
            zs = -spec.scratch_um * ws * np.sqrt(2 / np.pi) * np.exp(-0.5 * ws ** 2) * np.exp(-1j * beta)
            zs2 = -spec.scratch_um * ws * np.sqrt(2 / np.pi) * np.exp(-2.0 * ws ** 2) * np.exp(-2j * beta)
        if spec.snr_db is not None:
            sigma = a1 / np.sqrt(2.0) / 10 ** (spec.snr_db / 20.0)
            x = x + sigma * rng.standard_normal(n)
        chans.append(RawChannel(name=p, data=spec.gap_v + S * x, unit="V", um_per_unit=1.0 / S, role="probe"))
        truth_z[p] = zr + zs
        scratch_z[p] = complex(zs)
        z2s[p] = complex(z2 + zs2)
    angles = {}
    if recording.metadata is not None:
        angles = {pi.name: pi.angle_deg for pi in recording.metadata.probes}
    chans = [c if c.role != "probe" else RawChannel(name=c.name, data=c.data, unit=c.unit, um_per_unit=c.um_per_unit,
                                                     role="probe", angle_deg=angles.get(c.name)) for c in chans]
    raw = RawRecording(sample_rate_hz=float(spec.fs_hz), start_time_s=float(t0), channels=tuple(chans),
                       source="spiralwatch simulate --raw",
                       machine=recording.metadata.machine if recording.metadata else "")
    return RawSimulation(raw=raw, truth_t_s=t_rows, truth_speed_rpm=tr["speed_rpm"].to_numpy(float)[rows],
                         truth_z=truth_z, scratch_z=scratch_z, z2=z2s, spec=spec)


# --------------------------------------------------------------------------- command-line glue (simulate --raw)


def add_raw_options(p) -> None:
    """The ``simulate --raw`` options (monitor/cli/simulate.py)."""
    g = p.add_argument_group("raw waveforms (docs/extract.md)")
    g.add_argument("--raw", metavar="RAW", help="also write raw probe waveforms and a keyphasor of a window of the "
                   "run: .mcap, .wav, .flac, .tdms or .csv (a channel map NAME.channels.toml goes next to WAV and CSV)")
    g.add_argument("--raw-window", metavar="START:DURATION", default="0:10",
                   help="window of the raw waveforms, s after the start (default 0:10)")
    g.add_argument("--raw-fs", metavar="HZ", type=float, default=25600.0, help="sample rate (default 25600)")
    g.add_argument("--raw-snr-db", metavar="DB", type=float, default=20.0,
                   help="probe noise, SNR against the 1x power (default 20)")
    g.add_argument("--raw-jitter-us", metavar="US", type=float, default=2.0,
                   help="keyphasor jitter, us rms (default 2)")


def check_raw_args(args) -> tuple | None:
    """The ``--raw-window`` (start, duration) s, checked with the other ``--raw`` options before
    the simulation runs; None when ``--raw`` is not given."""
    if not getattr(args, "raw", None):
        return None
    from pathlib import Path

    from monitor.io.raw import RAW_SUFFIXES

    if Path(args.raw).suffix.lower() not in RAW_SUFFIXES:
        raise DataError(f"--raw {args.raw!r}: the file name must end in {', '.join(RAW_SUFFIXES)}")
    a, sep, b = str(args.raw_window).partition(":")
    try:
        t0, dur = float(a), float(b)
    except ValueError:
        t0 = dur = float("nan")
    if not sep or not (np.isfinite(t0) and np.isfinite(dur) and t0 >= 0 and dur > 0):
        raise DataError(f"--raw-window {args.raw_window!r}: expected START:DURATION in s, START >= 0, DURATION > 0")
    if not (args.raw_jitter_us >= 0 and args.raw_fs > 0):
        raise DataError(f"--raw-fs {args.raw_fs:g} must be > 0 and --raw-jitter-us {args.raw_jitter_us:g} >= 0")
    return t0, dur


def raw_from_args(args, recording, seed: int = 0) -> dict | None:
    """Write the ``--raw`` file of a simulated recording; None when ``--raw`` is not given.

    Returns a JSON-ready summary (path, channels, samples, window, map file)."""
    window = check_raw_args(args)
    if window is None:
        return None
    from pathlib import Path

    from monitor.io.raw import write_raw

    t0, dur = window
    rs = synthesize(recording, RawSpec(t_start_s=t0, duration_s=dur, fs_hz=args.raw_fs, snr_db=args.raw_snr_db,
                                       jitter_s=args.raw_jitter_us * 1e-6, seed=seed))
    path = Path(args.raw)
    mp = write_raw(path, rs.raw)
    return {"raw": str(path), "raw_channels": list(rs.raw.names()), "raw_samples": rs.raw.n_samples,
            "raw_window_s": [t0, dur], "raw_channel_map": None if mp is None else str(mp)}
