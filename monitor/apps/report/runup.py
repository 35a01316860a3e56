"""Run-up and coast-down plots of 1x vectors: Bode and polar per probe.

- Bode: amplitude (um pp) and phase lag (degrees, 0-360) against speed (rpm), one line per
  probe; a resonance shows as an amplitude peak with the phase lag growing by about 90
  degrees through it (180 over the whole resonance).
- Polar (Bently / System 1 convention): the 1x vector drawn at its amplitude with 0 degrees
  at the probe's angular position and phase lag increasing against the direction of
  rotation; the speed labels points along the curve.

With a machine, the 1x critical speeds the model predicts (``model.campbell``) are marked on
both. Every function takes ``ax=`` or ``fig=`` and returns the Figure.
"""

from __future__ import annotations

import numpy as np

RPM = np.pi / 30.0


def _samples(recording_or_samples):
    s = getattr(recording_or_samples, "samples", recording_or_samples)
    return s[s["quality"] == "good"] if "quality" in s else s


def _probe_order(samples, probes):
    names = list(dict.fromkeys(samples["probe"]))
    if probes is None:
        return names
    missing = [p for p in probes if p not in names]
    if missing:
        from monitor.io.records import DataError

        raise DataError(f"probe(s) {missing} not in the recording (probes: {names})")
    return list(probes)


def critical_speeds_rpm(system, speed_range_rpm) -> list:
    """1x critical speeds (rpm) of ``system`` inside ``speed_range_rpm``, from its Campbell diagram
    (mode-tracked damped natural frequencies crossing the 1x line), with their whirl."""
    from model.campbell import campbell_diagram

    lo, hi = speed_range_rpm
    span = max(hi - lo, 1.0)
    rpm = np.linspace(max(lo - 0.1 * span, 1.0), hi + 0.1 * span, 25)
    cb = campbell_diagram(system, rpm * RPM, n_modes=8)
    return [(c["speed_rpm"], c.get("whirl", "")) for c in cb.critical_speeds if lo <= c["speed_rpm"] <= hi]


def _criticals(s, system, given):
    if given is not None:
        return list(given)
    if system is None or not len(s):
        return []
    return critical_speeds_rpm(system, (float(s["speed_rpm"].min()), float(s["speed_rpm"].max())))


def _mark_criticals(axes, crit):
    for ax in axes:
        for k, (n, whirl) in enumerate(crit):
            ax.axvline(n, color="0.4", ls="--", lw=0.9, label="model 1x critical speed" if k == 0 else None)
    if crit:
        a = axes[0]
        for n, whirl in crit:
            a.annotate(f"{n:.0f} rpm {whirl}".strip(), (n, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                       va="top", ha="right", fontsize=7, color="0.3")


def bode_figure(recording, *, probes=None, system=None, critical_speeds=None, fig=None, ax=None,
                title: str | None = None):
    """Bode plot: 1x amplitude and phase lag against speed, one line per probe.

    Parameters
    ----------
    recording : records.Recording or DataFrame
        1x samples (``records.SAMPLE_COLUMNS``); only good samples are drawn.
    probes : sequence of str, optional
        Probes to draw (default all, in order of appearance).
    system : model RotorSystem, optional
        Marks its 1x critical speeds in the speed range of the samples.
    critical_speeds : list of (rpm, whirl), optional
        Given instead of ``system`` (:func:`critical_speeds_rpm`), to compute them once.
    fig : matplotlib Figure, optional
        Drawn into (cleared); else a new Figure.
    ax : (Axes, Axes), optional
        Amplitude and phase axes to draw into instead (``fig`` is then theirs).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    s = _samples(recording)
    names = _probe_order(s, probes)
    if ax is not None:
        ax_a, ax_p = ax
        fig = ax_a.figure
    else:
        if fig is None:
            fig = plt.figure(figsize=(8, 6))
        else:
            fig.clear()
        ax_a, ax_p = fig.subplots(2, 1, sharex=True)
    for name in names:
        d = s[s["probe"] == name]
        line, = ax_a.plot(d["speed_rpm"], d["amplitude_um_pp"], ".", ms=2.5, label=name)
        ax_p.plot(d["speed_rpm"], d["phase_lag_deg"], ".", ms=2.5, color=line.get_color())
    ax_a.set_ylabel("1x amplitude (um pp)")
    ax_p.set_ylabel("1x phase lag (deg)")
    ax_p.set_ylim(0, 360)
    ax_p.set_yticks(range(0, 361, 90))
    ax_p.set_xlabel("speed (rpm)")
    crit = _criticals(s, system, critical_speeds)
    if crit:
        _mark_criticals([ax_a, ax_p], crit)
    ax_a.legend(fontsize=7, loc="upper left", ncol=2)
    for ax in (ax_a, ax_p):
        ax.grid(alpha=0.3)
    if ax is None:
        fig.suptitle(title or "Bode plot (phase lag: keyphasor to positive peak)")
        fig.tight_layout()
    return fig


def polar_figure(recording, *, probes=None, system=None, critical_speeds=None, rotation: str = "ccw", fig=None,
                 ax=None, title: str | None = None, labels: int = 6):
    """Polar plots, one per probe, in the Bently convention.

    The 1x vector is drawn at radius A (um pp) and at angle phi_lag measured from the
    probe (0 degrees at the top, where the probe is) *against* the direction of rotation:
    for a machine turning counter-clockwise (``rotation="ccw"``, seen from the driver) a
    growing lag runs clockwise. Points are labelled with their speed; with a machine the
    samples nearest its 1x critical speeds are marked. ``ax``: polar Axes (one per probe)
    to draw into instead of a new or cleared ``fig``.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    if rotation not in ("ccw", "cw"):
        from monitor.io.records import DataError

        raise DataError(f"rotation {rotation!r} must be ccw or cw")
    s = _samples(recording)
    names = _probe_order(s, probes)
    n = max(len(names), 1)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    axes = None
    if ax is not None:
        axes = list(np.atleast_1d(ax))
        if len(axes) < len(names):
            from monitor.io.records import DataError

            raise DataError(f"polar_figure: {len(axes)} axes for {len(names)} probes")
        fig = axes[0].figure
    elif fig is None:
        fig = plt.figure(figsize=(4 * cols, 4.2 * rows))
    else:
        fig.clear()
    crit = _criticals(s, system, critical_speeds)
    for k, name in enumerate(names):
        ax = axes[k] if axes is not None else fig.add_subplot(rows, cols, k + 1, projection="polar")
        ax.set_theta_zero_location("N")
        # lag drawn against rotation: clockwise (-1) for a ccw machine
        ax.set_theta_direction(-1 if rotation == "ccw" else 1)
        d = s[s["probe"] == name].sort_values("t_s")
        th = np.deg2rad(d["phase_lag_deg"].to_numpy())
        r = d["amplitude_um_pp"].to_numpy()
        rpm = d["speed_rpm"].to_numpy()
        sc = ax.scatter(th, r, c=rpm, s=4, cmap="viridis")
        ax.plot(th, r, lw=0.5, color="0.6")
        if len(rpm) and labels:
            for i in np.unique(np.linspace(0, len(rpm) - 1, labels).astype(int)):
                ax.annotate(f"{rpm[i]:.0f}", (th[i], r[i]), fontsize=6, color="0.25")
        for nc, whirl in crit:
            if len(rpm):
                i = int(np.argmin(np.abs(rpm - nc)))
                ax.plot(th[i], r[i], "x", color="crimson", ms=7)
                ax.annotate(f"{nc:.0f}", (th[i], r[i]), fontsize=6, color="crimson", xytext=(3, -8),
                            textcoords="offset points")
        ax.set_title(f"{name}" + ("  (x: model 1x critical speeds, rpm)" if crit and k == 0 else ""), fontsize=9)
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.1, label="rpm")
    note = f"Bently: 0 deg at the probe, lag drawn against {rotation} rotation; um pp"
    if axes is not None:
        for a in axes[: len(names)]:
            a.set_xlabel(note, fontsize=6)
    else:
        fig.suptitle(title or f"Polar 1x ({note})", fontsize=9)
        fig.tight_layout()
    return fig


def runup_bode(recording, system=None, probes=None, fig=None):
    """The Bode Figure of one recording (for the report): :func:`bode_figure` with its title."""
    md = getattr(recording, "metadata", None)
    name = f" - {md.machine}" if md is not None and md.machine else ""
    return bode_figure(recording, probes=probes, system=system, fig=fig, title=f"Run-up / coast-down Bode{name}")
