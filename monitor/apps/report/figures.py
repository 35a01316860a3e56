"""Figures of the HTML report (``spiralwatch report``), drawn with matplotlib (Agg).

Every function returns a matplotlib Figure and takes ``fig=`` (one-axis figures also
``ax=``) to draw into a caller's figure; :func:`png` renders one, and the report embeds
the PNGs as ``data:`` URIs.

Polar view convention (:mod:`monitor.sinks.polar`, the same as rerun's): the 1x vector of a
probe is the phasor z = (A/2) exp(-i phi) (A amplitude in um pp, phi the phase *lag*;
docs/data-contract.md), drawn at radius A (um pp), y up. Bently orientation (default): 0 deg
lag at the probe's angle, lag growing against the rotation (clockwise, spin being from +x
toward +y); fixed orientation: 0 deg lag on +x. Either way a forward spiral (phase lag
decreasing, omega > 0) turns counter-clockwise, a backward spiral clockwise.
"""

from __future__ import annotations

import io
import math

import numpy as np

from monitor.sinks.polar import nice_step

DPI = 110
RC = {
    "font.family": "DejaVu Sans",
    "font.size": 9.0,
    "axes.titlesize": 10.0,
    "axes.titleweight": "bold",
    "axes.labelsize": 9.0,
    "axes.edgecolor": "#555555",
    "axes.linewidth": 0.8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.color": "#dddddd",
    "grid.linewidth": 0.6,
    "xtick.labelsize": 8.0,
    "ytick.labelsize": 8.0,
    "legend.fontsize": 8.0,
    "legend.frameon": False,
    "figure.facecolor": "white",
    "savefig.facecolor": "white",
}
STATE_COLOURS = {"steady": "#cfd8dc", "rotation suspected": "#f5a623", "spiral confirmed": "#d0021b"}
ALARM_STYLE = {  # kind -> (marker, colour, label)
    "suspected": ("^", "#f5a623", "rotation suspected"),
    "confirmed": ("*", "#d0021b", "spiral confirmed"),
    "cleared": ("v", "#2e7d32", "cleared"),
    "ended": ("v", "#2e7d32", "spiral ended"),
    "limit": ("X", "#6a1b9a", "limit"),
    "step": ("|", "#455a64", "vector step"),
    "probe": ("d", "#455a64", "probe"),
}
EVENT_COLOURS = {"brushes_in": "#c62828", "brushes_out": "#1565c0", "heat_ratio": "#6a1b9a", "load": "#00838f",
                 "field_current": "#00838f", "operator": "#616161", "speed": "#9e9e9e"}
FIT_COLOUR = "#111111"
LIMIT_COLOUR = "#7b1fa2"  # predicted limit circle
PIECE_SPIRAL = "#ad1457"
CMAP = "viridis"


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def png(fig, dpi=DPI) -> bytes:
    """The figure as PNG bytes (and closed)."""
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def _subplots(plt, fig, nrows=1, ncols=1, figsize=(10.5, 4.8), **kw):
    """(figure, axes): new axes in ``fig`` when given (a caller's figure), else a new
    constrained-layout figure of ``figsize``."""
    if fig is None:
        fig = plt.figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(nrows, ncols, **kw)


def _single(plt, fig, ax, figsize):
    """(figure, axis) for a one-axis figure: ``ax`` (drawn into), a new axis in ``fig``, or a new figure."""
    if ax is not None:
        return ax.figure, ax
    return _subplots(plt, fig, figsize=figsize)


def _hours(t, t_ref):
    return (np.asarray(t, float) - t_ref) / 3600.0


def _event_label(e) -> str:
    if e.kind == "operator":
        return e.text or "operator"
    if e.kind in ("brushes_in", "brushes_out"):
        return {"brushes_in": "brushes in / heat on", "brushes_out": "brushes out / heat off"}[e.kind]
    if e.kind == "speed":
        return e.text or (f"speed {e.value:g} rpm" if e.value is not None else "speed")
    return e.text or (f"{e.kind} {e.value:g}" if e.value is not None else e.kind)


def _wrap_breaks(y, jump=180.0):
    """Phase-lag line with NaN inserted where it wraps (no vertical lines across the plot)."""
    y = np.asarray(y, float).copy()
    if y.size > 1:
        d = np.abs(np.diff(y))
        y[1:][d > jump] = np.nan
    return y


def _time_axis(ax, t_ref, clock=True):
    """Hours since the recording start on ax, with the UTC clock time in the tick labels."""
    from matplotlib.ticker import FuncFormatter

    if clock:
        def f(x, _pos):
            tt = t_ref + 3600.0 * x
            return f"{x:g} h\n{_clock(tt)}"

        ax.xaxis.set_major_formatter(FuncFormatter(f))


def _clock(t) -> str:
    import time as _t

    return _t.strftime("%H:%M", _t.gmtime(t))


# --------------------------------------------------------------------------- polar plots


def polar_plots(probes, t, Z, in_piece, fits, events, t_ref, *, ncols=2, angles=None, orientation="bently",
                circles=(), fig=None):
    """One polar plot per probe: measured 1x vectors, fitted spirals, start/end, events.

    Parameters
    ----------
    probes : list of str
    t : (N,) s; Z : (N, n) complex phasors (A/2) exp(-i lag), NaN where missing
    in_piece : (N,) bool, True inside a steady-speed piece (coloured by time), else grey
    fits : list of dicts with ``t`` (M,), ``Z`` (M, k) complex, ``probes`` (k), ``label``,
        ``heat_input``: the fitted spiral of each piece
    events : Event list (heat events are marked on the data)
    angles : dict, optional
        {probe: angle (deg from +x toward +y)}; 0 for a probe not given.
    orientation : {"bently", "fixed"}
        :mod:`monitor.sinks.polar`: Bently (0 deg lag at the probe, lag drawn against
        rotation) or fixed (0 deg on +x, lag clockwise). Radius: amplitude, um pp.
    circles : sequence of dict, optional
        Predicted limit circles (``report._limit_circles``): ``radius`` {probe: um pp} and
        ``centre`` {probe: phasor, um 0-peak}; drawn dashed where the probe has one.
    fig : matplotlib Figure, optional
        Draw into this figure (its axes are added); default: a new figure.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from monitor.sinks.polar import check_orientation, rotation

    check_orientation(orientation)
    plt = _plt()
    from matplotlib.lines import Line2D

    n = len(probes)
    ncols = max(1, min(3 if n > 4 and ncols == 2 else ncols, n))
    nrows = int(math.ceil(n / ncols))
    with plt.rc_context(RC):
        size = 5.0 if ncols <= 2 else 4.1
        fig, axes = _subplots(plt, fig, nrows, ncols, figsize=(size * ncols + 0.6, (size - 0.1) * nrows + 0.5),
                              squeeze=False)
        hrs = _hours(t, t_ref)
        norm = plt.Normalize(float(np.nanmin(hrs[in_piece])) if in_piece.any() else float(hrs.min()),
                             float(np.nanmax(hrs)) if hrs.size else 1.0)
        sc = None
        heat_ev = [e for e in events if e.kind in ("brushes_in", "brushes_out", "heat_ratio")]
        for k, name in enumerate(probes):
            ax = axes[k // ncols][k % ncols]
            rot = 2.0 * rotation((angles or {}).get(name, 0.0), orientation)  # phasor -> plotted vector, um pp
            z = rot * Z[:, k]
            ok = np.isfinite(z)
            zo, ho, ip = z[ok], hrs[ok], in_piece[ok]
            focus = [zo[ip]] + [rot * f["Z"][:, list(f["probes"]).index(name)] for f in fits if name in f["probes"]]
            focus = np.concatenate(focus) if focus else zo
            zoomed = _polar_frame(ax, zo if zo.size else np.zeros(1, complex), focus if focus.size else None,
                                  rot=rot / abs(rot))
            if zo.size:
                ax.plot(zo[~ip].real, zo[~ip].imag, ".", ms=1.5, color="#bdbdbd", zorder=1)
                if not zoomed:
                    ax.plot(zo[ip].real, zo[ip].imag, "-", lw=0.4, color="#9e9e9e", alpha=0.6, zorder=1)
                sc = ax.scatter(zo[ip].real, zo[ip].imag, c=ho[ip], s=3, cmap=CMAP, norm=norm, zorder=2,
                                linewidths=0)
                first = np.flatnonzero(ip)
                i0, i1 = (first[0], first[-1]) if first.size else (0, zo.size - 1)
                ax.plot(zo[i0].real, zo[i0].imag, "o", ms=7, mfc="white", mec="black", mew=1.3, zorder=5)
                ax.plot(zo[i1].real, zo[i1].imag, "s", ms=7, mfc="black", mec="black", zorder=5)
            for f in fits:
                if name not in f["probes"]:
                    continue
                j = list(f["probes"]).index(name)
                zf = rot * f["Z"][:, j]
                ax.plot(zf.real, zf.imag, color=FIT_COLOUR, lw=1.3 if f["heat_input"] else 1.0,
                        ls="-" if f["heat_input"] else "--", zorder=4)
                if zf.size > 3:  # arrow head: the sense of rotation at the end of the fit
                    ax.annotate("", xy=(zf[-1].real, zf[-1].imag), xytext=(zf[-3].real, zf[-3].imag),
                                arrowprops={"arrowstyle": "-|>", "color": FIT_COLOUR, "lw": 1.2,
                                            "mutation_scale": 14}, zorder=6)
                ax.annotate(f["label"], (zf[-1].real, zf[-1].imag), xytext=(5, 5), textcoords="offset points",
                            fontsize=7, color=FIT_COLOUR, zorder=6,
                            bbox={"boxstyle": "round,pad=0.12", "fc": "white", "ec": "none", "alpha": 0.8})
            for c in circles:
                if name in c["radius"]:
                    cz = rot * c["centre"][name]  # plotted centre, um pp like the vectors
                    th = np.linspace(0.0, 2 * np.pi, 181)
                    ring = cz + c["radius"][name] * np.exp(1j * th)
                    ax.plot(ring.real, ring.imag, ls=(0, (4, 2)), lw=1.4, color=LIMIT_COLOUR, zorder=3)
            for e in heat_ev:
                i = int(np.argmin(np.abs(t[ok] - e.t))) if zo.size else None
                if i is None or abs(t[ok][i] - e.t) > 900:
                    continue
                col = EVENT_COLOURS.get(e.kind, "black")
                ax.plot(zo[i].real, zo[i].imag, "D", ms=6, mfc=col, mec="white", zorder=6)
            ax.set_title(name, loc="left")
        for k in range(n, nrows * ncols):
            axes[k // ncols][k % ncols].axis("off")
        handles = [
            Line2D([], [], marker="o", ls="none", mfc="white", mec="black", label="start (first steady sample)"),
            Line2D([], [], marker="s", ls="none", mfc="black", mec="black", label="end"),
        ]
        if fits:
            handles.append(Line2D([], [], color=FIT_COLOUR, lw=1.3, label="fitted spiral (per piece)"))
        if any(not f["heat_input"] for f in fits):
            handles.append(Line2D([], [], color=FIT_COLOUR, lw=1.0, ls="--", label="fitted return (heat off)"))
        for kind, lab in (("brushes_in", "heat on"), ("brushes_out", "heat off"), ("heat_ratio", "heat ratio")):
            if any(e.kind == kind for e in heat_ev):
                handles.append(Line2D([], [], marker="D", ls="none", mfc=EVENT_COLOURS[kind], mec="white", label=lab))
        if any(c["radius"] for c in circles):
            handles.append(Line2D([], [], color=LIMIT_COLOUR, lw=1.4, ls=(0, (4, 2)),
                                  label="predicted limit circle (diagnosis: h0, s_sat)"))
        handles.append(Line2D([], [], marker=".", ls="none", color="#bdbdbd", label="outside steady pieces"))
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4))
        if sc is not None:
            cb = fig.colorbar(sc, ax=axes, shrink=0.6, pad=0.01, aspect=30)
            cb.set_label("time since start (h)")
        return fig


def _polar_frame(ax, z, focus=None, rot=1.0):
    """Equal axes centred on the origin, amplitude circles (um pp) and phase-lag ticks;
    ``rot`` = exp(i theta_p) places 0 deg lag (:func:`monitor.sinks.polar.rotation`).

    When the steady-speed data (``focus``) form a small cluster far from the origin, the
    view zooms onto them (the origin is then off the plot and a note gives the vector).
    """
    ok = np.isfinite(z)
    r = float(np.nanmax(np.abs(z[ok]))) if ok.any() else 1.0
    r = max(r, 1e-6) * 1.12
    ax.set_aspect("equal")
    ax.grid(False)
    th = np.linspace(0, 2 * np.pi, 721)
    zoom = None
    if focus is not None and np.isfinite(focus).any():
        f = focus[np.isfinite(focus)]
        lo_x, hi_x, lo_y, hi_y = f.real.min(), f.real.max(), f.imag.min(), f.imag.max()
        c = complex(0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y))
        half = 0.5 * max(hi_x - lo_x, hi_y - lo_y) * 1.25
        half = max(half, 0.05 * abs(c), 1e-6)
        if half < 0.4 * float(np.max(np.abs(f))):
            zoom = (c, half)
    if zoom is None:
        ax.set_xlim(-r, r)
        ax.set_ylim(-r, r)
        ax.axhline(0, color="#bbbbbb", lw=0.7, zorder=0)
        ax.axvline(0, color="#bbbbbb", lw=0.7, zorder=0)
        step = nice_step(r / 3.0)
        radii = np.arange(step, r * 1.0001, step)
        lab_angle = math.radians(-60)
    else:
        c, half = zoom
        ax.set_xlim(c.real - half, c.real + half)
        ax.set_ylim(c.imag - half, c.imag + half)
        step = nice_step(half / 2.0)
        r_lo, r_hi = max(abs(c) - 1.5 * half, 0.0), abs(c) + 1.5 * half
        radii = np.arange(math.ceil(r_lo / step) * step, r_hi, step)
        radii = radii[radii > 0]
        lab_angle = math.atan2(c.imag, c.real) - 0.35 * half / max(abs(c), 1e-9)
        lag = math.degrees(-np.angle(c / rot)) % 360
        ax.text(0.02, 0.02, f"zoomed: origin off the plot\n(vector ≈ {abs(c):.3g} µm pp at {lag:.0f}° lag)",
                transform=ax.transAxes, fontsize=7, color="#666666", ha="left", va="bottom")
        for a in np.deg2rad(np.arange(0, 360, 15)) + np.angle(rot):  # radial phase-lag rays through the view
            ax.plot([0, 1e3 * r * math.cos(a)], [0, 1e3 * r * math.sin(a)], color="#eeeeee", lw=0.6, zorder=0)
    for rr in radii:
        ax.plot(rr * np.cos(th), rr * np.sin(th), color="#e0e0e0", lw=0.7, zorder=0)
        if zoom is None:
            ax.text(rr * math.cos(lab_angle), rr * math.sin(lab_angle), f"{rr:g}", fontsize=7,
                    color="#888888", ha="left", va="top")
    ax.set_xlabel("µm pp")
    ax.set_ylabel("µm pp")
    if zoom is not None:
        return True
    for lag in (0, 90, 180, 270):  # lag grows against rotation (clockwise) from where rot puts 0
        a = -math.radians(lag) + float(np.angle(rot))
        ax.text(0.93 * r * math.cos(a), 0.93 * r * math.sin(a), f"{lag}°", fontsize=7, color="#666666",
                ha="center", va="center",
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    return False




# --------------------------------------------------------------------------- trends


def trends(probes, t, Z, speed, fits, events, alarms, t_ref, *, fig=None):
    """Amplitude (um pp), phase lag (deg) and speed (rpm) against time, with the fitted
    spirals, the machine events (vertical lines) and the tracker alarms (markers)."""
    plt = _plt()
    from matplotlib.lines import Line2D

    hrs = _hours(t, t_ref)
    with plt.rc_context(RC):
        fig, (a1, a2, a3) = _subplots(plt, fig, 3, 1, sharex=True, figsize=(10.5, 7.6),
                                      gridspec_kw={"height_ratios": [3, 3, 1.4]})
        for k, name in enumerate(probes):
            col = f"C{k % 10}"
            z = Z[:, k]
            ok = np.isfinite(z)
            a1.plot(hrs[ok], 2 * np.abs(z[ok]), ".", ms=1.6, color=col, label=name)
            lag = np.rad2deg(-np.angle(z[ok])) % 360.0
            a2.plot(hrs[ok], lag, ".", ms=1.6, color=col)
            for f in fits:
                if name in f["probes"]:
                    j = list(f["probes"]).index(name)
                    zf = f["Z"][:, j]
                    hf = _hours(f["t"], t_ref)
                    ls = "-" if f["heat_input"] else "--"
                    a1.plot(hf, 2 * np.abs(zf), color=col, lw=1.6, ls=ls, alpha=0.95)
                    a1.plot(hf, 2 * np.abs(zf), color="black", lw=0.5, ls=ls, alpha=0.6)
                    a2.plot(hf, _wrap_breaks(np.rad2deg(-np.angle(zf)) % 360.0), color=col, lw=1.6, ls=ls)
                    a2.plot(hf, _wrap_breaks(np.rad2deg(-np.angle(zf)) % 360.0), color="black", lw=0.5, ls=ls,
                            alpha=0.6)
        sp_ok = np.isfinite(speed)
        a3.plot(hrs[sp_ok], speed[sp_ok], color="#37474f", lw=1.2)
        a1.set_ylabel("1x amplitude (µm pp)")
        a2.set_ylabel("phase lag (deg)")
        a2.set_ylim(0, 360)
        a2.set_yticks([0, 90, 180, 270, 360])
        a3.set_ylabel("speed (rpm)")
        a3.set_xlabel("time since start (h) / UTC clock")
        a1.set_ylim(bottom=0)
        top = a1.get_ylim()[1]
        shown = [e for e in events if e.kind != "speed"]
        for e in shown:
            x = (e.t - t_ref) / 3600.0
            col = EVENT_COLOURS.get(e.kind, "#616161")
            for ax in (a1, a2, a3):
                ax.axvline(x, color=col, lw=0.9, ls=":", zorder=0)
        x_lo, x_hi = (float(hrs.min()), float(hrs.max())) if hrs.size else (0.0, 1.0)
        for i, e in enumerate(shown):
            x = (e.t - t_ref) / 3600.0
            right = x > x_lo + 0.7 * (x_hi - x_lo)  # labels near the right edge extend to the left
            a1.annotate(_event_label(e), (x, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(-2 if right else 2, -2 - 10 * (i % 3)), annotation_clip=False,
                        textcoords="offset points", fontsize=7, color=EVENT_COLOURS.get(e.kind, "#616161"),
                        ha="right" if right else "left", va="top", rotation=0,
                        bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.75})
        kinds = []
        for a in alarms:
            if a.kind not in ALARM_STYLE or a.kind in ("probe",):
                continue
            mk, col, _lab = ALARM_STYLE[a.kind]
            x = (a.t - t_ref) / 3600.0
            a1.plot(x, 0.02 * top, mk, ms=9 if mk != "|" else 10, color=col, mec="black" if mk != "|" else col,
                    mew=0.5 if mk != "|" else 1.5, zorder=6, clip_on=False)
            if a.kind not in kinds:
                kinds.append(a.kind)
        if x_hi > x_lo:
            pad = 0.01 * (x_hi - x_lo)
            a3.set_xlim(x_lo - pad, x_hi + pad)
        _time_axis(a3, t_ref)
        handles = [Line2D([], [], marker="o", ls="none", color=f"C{k % 10}", label=n) for k, n in enumerate(probes)]
        if fits:
            handles.append(Line2D([], [], color="0.2", lw=1.6, label="fitted spiral"))
        for kd in kinds:
            mk, col, lab = ALARM_STYLE[kd]
            handles.append(Line2D([], [], marker=mk, ls="none", color=col, mec="black" if mk != "|" else col,
                                  label=lab))
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8))
        return fig


# --------------------------------------------------------------------------- detection timeline


class _LabelLanes:
    """Greedy placement of labels [x0, x1] in ``n`` stacked lanes without overlap."""

    def __init__(self, n: int):
        self.ends = [-math.inf] * n

    def place(self, x0: float, x1: float):
        """The lowest lane free at x0 (then taken up to x1), or None."""
        for k, end in enumerate(self.ends):
            if x0 > end:
                self.ends[k] = x1
                return k
        return None


def timeline(states, alarms, events, rows, t0, t1, t_ref, *, fig=None):
    """Detection state of the tracker over time (band), alarms, events, and the steady-speed
    pieces the diagnosis analysed (with their finding)."""
    plt = _plt()
    from matplotlib.patches import Patch

    with plt.rc_context(RC):
        fig, (a1, a2) = _subplots(plt, fig, 2, 1, sharex=True, figsize=(10.5, 3.4),
                                  gridspec_kw={"height_ratios": [1.0, 1.3]})
        spans = []
        cur, ts = "steady", t0
        for s in states:
            spans.append((ts, s["t"], cur))
            cur, ts = s["state"], s["t"]
        spans.append((ts, t1, cur))
        for a, b, st in spans:
            if b > a:
                a1.broken_barh([((a - t_ref) / 3600, (b - a) / 3600)], (0.2, 0.6),
                               facecolors=STATE_COLOURS.get(st, "#cccccc"), edgecolor="none")
        span_h = max((t1 - t0) / 3600, 1e-9)
        h_per_pt = span_h / (0.92 * fig.get_size_inches()[0] * 72.0)  # hours per typographic point
        lanes = _LabelLanes(3)
        hidden = 0
        for a in alarms:
            if a.kind in ("suspected", "confirmed", "cleared", "ended", "limit"):
                mk, col, _ = ALARM_STYLE[a.kind]
                x = (a.t - t_ref) / 3600
                a1.plot(x, 0.5, mk, ms=11, color=col, mec="black", mew=0.6, zorder=5)
                text = f"{_clock(a.t)} {ALARM_STYLE[a.kind][2]}"
                lane = lanes.place(x, x + (3 + 0.55 * 7 * len(text)) * h_per_pt)
                if lane is None:  # no free lane: the marker stays, the alarm table below has the text
                    hidden += 1
                    continue
                a1.annotate(text, (x, 0.82), xytext=(3, 1 + 9 * lane), textcoords="offset points", ha="left",
                            va="bottom", fontsize=7, color="#263238")
            elif a.kind == "step":
                a1.plot((a.t - t_ref) / 3600, 0.5, "|", ms=14, color="#455a64", mew=1.2, zorder=4)
        if hidden:
            a1.text(1.0, 1.02, f"{hidden} more alarm label(s) left out where they would overlap (see the table)",
                    transform=a1.transAxes, ha="right", va="bottom", fontsize=7, color="#6b7480")
        a1.set_ylim(0, 1.75)
        a1.set_yticks([])
        a1.set_title("tracker detection state", loc="left", fontsize=9)
        a1.grid(False)
        for e in events:
            if e.kind == "speed":
                continue
            x = (e.t - t_ref) / 3600
            for ax in (a1, a2):
                ax.axvline(x, color=EVENT_COLOURS.get(e.kind, "#616161"), lw=0.9, ls=":")
        # pieces of the diagnosis
        for r in rows:
            a, b = r["t_start"], r["t_end"]
            if r.get("end_detected") and r["end_detected"] < b:
                b = r["end_detected"]
                if not any(abs(o["t_start"] - b) < 3600 and o is not r for o in rows):
                    a2.broken_barh([((b - t_ref) / 3600, (r["t_end"] - b) / 3600)], (0.25, 0.5),
                                   facecolors="#eceff1", edgecolor="white")
                    note = "after the fitted spiral's end: not analysed"
                    if 0.55 * 7 * len(note) + 4 <= (r["t_end"] - b) / 3600 / h_per_pt:
                        a2.text((0.5 * (b + r["t_end"]) - t_ref) / 3600, 0.5, note, ha="center", va="center",
                                fontsize=7, color="#546e7a", clip_on=True)
            heat_off = r.get("heat") is False
            used = r.get("used")
            col = "#1565c0" if heat_off and used else PIECE_SPIRAL if used else "#b0bec5"
            a2.broken_barh([((a - t_ref) / 3600, (b - a) / 3600)], (0.25, 0.5), facecolors=col, alpha=0.85,
                           edgecolor="white")
            width_pt = (b - a) / 3600 / h_per_pt
            for txt in (f"{r['speed_rpm']:.0f} rpm: {r.get('status') or '-'}", f"{r['speed_rpm']:.0f}"):
                if 0.55 * 7 * len(txt) + 4 <= width_pt:  # the label fits inside its bar, else a shorter one or none
                    a2.text((0.5 * (a + b) - t_ref) / 3600, 0.5, txt, ha="center", va="center", fontsize=7,
                            color="white" if used else "#263238", clip_on=True)
                    break
        a2.set_ylim(0, 1)
        a2.set_yticks([])
        a2.grid(False)
        a2.set_title("steady-speed pieces analysed by the diagnosis", loc="left", fontsize=9)
        a2.set_xlim((t0 - t_ref) / 3600, (t1 - t_ref) / 3600)
        _time_axis(a2, t_ref)
        a2.set_xlabel("time since start (h) / UTC clock")
        handles = [Patch(color=STATE_COLOURS[s], label=s) for s in STATE_COLOURS]
        handles += [Patch(color=PIECE_SPIRAL, label="spiral fitted"), Patch(color="#1565c0", label="straight return"),
                    Patch(color="#b0bec5", label="no spiral")]
        fig.legend(handles=handles, loc="outside lower center", ncol=6)
        return fig


# --------------------------------------------------------------------------- stability chart


def stability(chart, mechanism, rated_rpm, h_line, points, ranges, title, *, ax=None, fig=None):
    """Threshold h*(W) of the identified mechanism (thermal mode 0 solid, higher dashed),
    the estimated heat ratio h(W) = p W^(k+1) / q with its band, the operating points
    (one per analysed piece), the unstable speed ranges and the rated speed.

    h_line : (rpm, h) or (rpm, h, h_lo, h_hi); points : list of (rpm, h, label, colour)
    ranges : [(from_rpm, to_rpm, direction)]
    """
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.patheffects import withStroke

    rpm = np.asarray(chart.speeds_rad_s) / (math.pi / 30)
    i_m = chart.mechanisms.index(mechanism)
    H = np.asarray(chart.h_star[i_m])  # (ns, m)
    D = np.sign(np.asarray(chart.omega_rad_s[i_m]))
    gov = chart.governing(mechanism)
    with plt.rc_context(RC):
        fig, ax = _single(plt, fig, ax, (10.5, 4.8))
        for j in range(H.shape[1] - 1, -1, -1):
            ax.plot(rpm, H[:, j], color="#1f3b73", lw=2.2 if j == 0 else 1.0, ls="-" if j == 0 else "--",
                    alpha=1 if j == 0 else 0.6, zorder=3 if j == 0 else 2)
        fin = np.isfinite(gov)
        vals = [v for v in list(gov[fin]) + list(h_line[1]) + [p[1] for p in points] if v and np.isfinite(v) and v > 0]
        lo = 10 ** math.floor(math.log10(min(vals)) - 0.2) if vals else 1e-2
        hi = 10 ** math.ceil(math.log10(max(vals)) + 0.2) if vals else 1e2
        if hi / lo < 100:
            mid = math.sqrt(hi * lo)
            lo, hi = mid / 10, mid * 10
        ax.fill_between(rpm, np.where(fin, gov, hi), hi, where=fin, color="#1f3b73", alpha=0.07, lw=0, zorder=1)
        for a, b, _d in ranges:
            ax.axvspan(a, b, color="#d0021b", alpha=0.08, lw=0, zorder=0)
        for i in np.linspace(0, len(rpm) - 1, 12).astype(int)[1:-1]:
            if np.isfinite(gov[i]):
                j = int(np.nanargmin(np.where(np.isnan(H[i]), np.inf, H[i])))
                ax.annotate("(+)" if D[i, j] > 0 else "(−)", (rpm[i], gov[i]), xytext=(0, 5),
                            textcoords="offset points", ha="center", fontsize=8, color="#1f3b73", fontweight="bold",
                            path_effects=[withStroke(linewidth=2.5, foreground="white")])
        r, h = np.asarray(h_line[0], float), np.asarray(h_line[1], float)
        if len(h_line) > 2:
            ax.fill_between(r, h_line[2], h_line[3], color="#e65100", alpha=0.15, lw=0, zorder=2)
        ax.plot(r, h, color="#e65100", lw=1.8, zorder=4)
        for x, y, lab, col in points:
            ax.plot(x, y, "o", ms=9, mfc=col, mec="black", mew=0.8, zorder=6)
            ax.annotate(lab, (x, y), xytext=(7, -3), textcoords="offset points", fontsize=8, zorder=7,
                        path_effects=[withStroke(linewidth=2.5, foreground="white")])
        if rated_rpm:
            ax.axvline(rated_rpm, color="#424242", ls=":", lw=1.3)
            ax.annotate(f"rated {rated_rpm:.0f} rpm", (rated_rpm, 0.0), xycoords=("data", "axes fraction"),
                        xytext=(-3, 4), textcoords="offset points", ha="right", va="bottom", fontsize=8,
                        rotation=90, color="#424242")
        ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        ax.set_xlim(rpm[0], rpm[-1])
        ax.set_xlabel("rotor speed (rpm)")
        ax.set_ylabel("heat ratio h (log scale)")
        ax.grid(True, which="minor", axis="y", alpha=0.3)
        ax.set_title(title, loc="left")
        handles = [Line2D([], [], color="#1f3b73", lw=2.2, label="threshold h*, thermal mode 0"),
                   Patch(facecolor="#1f3b73", alpha=0.15, label="h > h*: spiral grows")]
        if H.shape[1] > 1:
            handles.insert(1, Line2D([], [], color="#1f3b73", lw=1.0, ls="--", alpha=0.6, label="higher thermal modes"))
        handles += [Line2D([], [], color="#e65100", lw=1.8, label="estimated heat ratio h(Ω)"),
                    Line2D([], [], marker="o", ls="none", mfc="#d0021b", mec="black", label="operating points"),
                    Patch(facecolor="#d0021b", alpha=0.15, label="unstable speed range"),
                    Line2D([], [], color="none", label="(+) forward / (−) backward at threshold")]
        fig.legend(handles=handles, loc="outside lower center", ncol=4)
        return fig


def whatif_chart(baseline, studies, rated_rpm, title, *, ax=None, fig=None):
    """Threshold h* and heat ratio h before (black) and after each modification (colours).

    baseline : dict with speeds_rpm, h_star, h; studies : list of (name, chart dict)
    """
    plt = _plt()
    from matplotlib.lines import Line2D

    def arr(x):
        return np.array([np.nan if v is None else v for v in x], float)

    with plt.rc_context(RC):
        fig, ax = _single(plt, fig, ax, (10.5, 4.2))
        r = arr(baseline["speeds_rpm"])
        ax.plot(r, arr(baseline["h_star"]), color="black", lw=3.6, alpha=0.55, label="h* as built")
        ax.plot(r, arr(baseline["h"]), color="black", lw=1.2, ls="--", label="h as built")
        vals = list(arr(baseline["h_star"])) + list(arr(baseline["h"]))
        for k, (name, ch) in enumerate(studies):
            col = f"C{(k + 1) % 10}"
            rr = arr(ch["speeds_rpm"])
            ax.plot(rr, arr(ch["h_star"]), color=col, lw=1.8, label=f"h* {name}")
            ax.plot(rr, arr(ch["h"]), color=col, lw=1.2, ls="--", label=f"h {name}")
            vals += list(arr(ch["h_star"])) + list(arr(ch["h"]))
        v = np.array([x for x in vals if np.isfinite(x) and x > 0])
        if v.size:
            ax.set_ylim(10 ** math.floor(math.log10(v.min()) - 0.1), 10 ** math.ceil(math.log10(v.max()) + 0.1))
        ax.set_yscale("log")
        if rated_rpm:
            ax.axvline(rated_rpm, color="#424242", ls=":", lw=1.3)
        ax.set_xlim(np.nanmin(r), np.nanmax(r))
        ax.set_xlabel("rotor speed (rpm)")
        ax.set_ylabel("heat ratio (log scale)")
        ax.set_title(title, loc="left")
        ax.grid(True, which="minor", axis="y", alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        handles.append(Line2D([], [], color="none", label="spirals grow where h (dashed) lies above h* (solid)"))
        fig.legend(handles=handles, loc="outside lower center", ncol=4)
        return fig


def campbell(campbell_result, rated_rpm, title, *, fig=None):
    """The Campbell diagram of :func:`model.plots.plot_campbell` (a Figure)."""
    from model.plots import plot_campbell

    return plot_campbell(campbell_result, rated_rpm=rated_rpm, title=title, fig=fig)
