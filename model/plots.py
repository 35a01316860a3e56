"""Report figures: hot-spot stability chart (Eckert et al., Fig. 9) and Campbell diagram (Fig. 10).

The only module of ``model`` that imports matplotlib (with the non-interactive Agg
backend, imported lazily so that ``import model`` never pulls it in). Each function
takes a result object, draws into ``fig=`` (or ``ax=`` where the figure has one panel) or a
new figure, and returns the matplotlib Figure; :func:`save_figure` writes it as a PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RPM = np.pi / 30.0
MECH_COLOURS = {"displacement": "tab:blue", "velocity": "tab:red", "acceleration": "black"}
MECH_RATIO = {"displacement": r"$p\Omega/q$", "velocity": r"$p\Omega^2/q$", "acceleration": r"$p\Omega^3/q$"}
MECH_CASE = {"displacement": "a", "velocity": "b", "acceleration": "c"}
DPI = 150
FIGSIZE = (8.0, 6.0)
HEAVY_DAMPING = 0.3  # Campbell plot: 1x crossings of modes damped more than this are not circled


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix, PNG at 150 dpi) and close it."""
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


_save = save_figure  # the older private name (monitor/cli/limit.py on main uses it)


def _mark_positions(x, y, n=10):
    """Indices along a line at about every 1/n of the x axis where y is finite."""
    ok = np.isfinite(y)
    if not ok.any():
        return []
    x0, x1 = x[0], x[-1]
    span = x1 - x0 if x1 > x0 else 1.0
    idx = []
    for t in (np.arange(n) + 0.5) / n:
        target = x0 + t * span
        cand = np.flatnonzero(ok)
        i = int(cand[np.argmin(np.abs(x[cand] - target))])
        inside = x0 + 0.025 * span <= x[i] <= x1 - 0.025 * span
        if abs(x[i] - target) <= 0.5 * span / n and inside and i not in idx:
            idx.append(i)
    return idx


def _axes(plt, fig, ax, nrows, ncols, figsize, **kw):
    """(fig, axes (nrows, ncols)): ``ax`` alone for a one-panel figure, new axes in ``fig``,
    or a new figure."""
    if ax is not None:
        if nrows * ncols != 1:
            raise ValueError(f"ax=: this figure has {nrows * ncols} panels; pass fig= instead")
        return ax.figure, np.array([[ax]])
    if fig is None:
        fig = plt.figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(nrows, ncols, squeeze=False, **kw)


def mode_colours(k: int) -> list:
    """``k`` distinct colours: tab10, tab20 without its greys up to 18 modes (grey is the
    1x line's), else evenly spaced on turbo."""
    from matplotlib import colormaps

    if k <= 10:
        return [f"C{j}" for j in range(k)]
    if k <= 18:
        return [colormaps["tab20"](j) for j in range(20) if j not in (14, 15)][:k]
    return [colormaps["turbo"](x) for x in np.linspace(0.05, 0.95, k)]


def _isolated(y) -> np.ndarray:
    """Indices of finite values whose neighbours are not finite (no line segment joins them)."""
    ok = np.isfinite(np.asarray(y, float))
    prev = np.concatenate([[False], ok[:-1]])
    nxt = np.concatenate([ok[1:], [False]])
    return np.flatnonzero(ok & ~prev & ~nxt)


MECH_INPUT = {"displacement": "shaft displacement", "velocity": "shaft velocity", "acceleration": "shaft acceleration"}


COMPARE_COLOUR = "tab:green"


def plot_stability_chart(chart, rated_rpm=None, title=None, compare=None, *, fig=None, ax=None):
    """Threshold heat ratio h* against speed (log scale), one panel per mechanism.

    As in Eckert et al., Fig. 9: displacement blue, velocity red, acceleration black;
    thermal mode 0 (governing) solid, higher thermal modes dashed; "(+)" / "(-)" every
    ~10 % of the speed axis where the spiral at threshold turns forward / backward; the
    region above the governing line (growing spiral) shaded; the rated speed dotted.
    A panel without a line means no threshold up to ``chart.h_max``.
    ``compare``: a second chart (same mechanisms; e.g. the machine after a modification,
    Fig. 11) whose governing line is drawn over each panel, green dash-dotted.
    ``fig``: draw into this figure; ``ax``: into this axis (one mechanism only).
    Returns the Figure (:func:`save_figure` writes it).
    """
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.patheffects import withStroke

    rpm = np.asarray(chart.speeds_rad_s) / RPM
    H = np.asarray(chart.h_star)
    D = chart.direction
    n_mech, ns, m = H.shape
    h_max = float(chart.h_max)
    H2 = None
    if compare is not None:
        rpm2 = np.asarray(compare.speeds_rad_s) / RPM
        idx = {mech: a for a, mech in enumerate(compare.mechanisms)}
        H2 = [np.asarray(compare.h_star)[idx[mech], :, 0] if mech in idx else None for mech in chart.mechanisms]
        D2 = [compare.direction[idx[mech], :, 0] if mech in idx else None for mech in chart.mechanisms]
    height = max(FIGSIZE[1], 2.3 * n_mech + 1.3)
    fig, axes = _axes(plt, fig, ax, n_mech, 1, (FIGSIZE[0], height), sharex=True)
    axes = axes[:, 0]
    for a, mech in enumerate(chart.mechanisms):
        ax = axes[a]
        col = MECH_COLOURS.get(mech, f"C{a}")
        h0 = H[a, :, 0]
        fin = H[a][np.isfinite(H[a])]
        if H2 is not None and H2[a] is not None:
            fin = np.concatenate([fin, H2[a][np.isfinite(H2[a])]])
        if fin.size:
            lo = 10 ** np.floor(np.log10(fin.min()) - 0.15)
            hi = min(h_max, 10 ** np.ceil(np.log10(fin.max()) + 0.15))
            hi = max(hi, lo * 100)
        else:
            lo, hi = h_max / 1e3, h_max
        for j in range(m - 1, -1, -1):
            ax.plot(rpm, H[a, :, j], color=col, lw=2.0 if j == 0 else 1.1, ls="-" if j == 0 else "--",
                    alpha=1.0 if j == 0 else 0.75, zorder=3 if j == 0 else 2)
            lone = _isolated(H[a, :, j])  # a threshold at one speed only draws no line: mark it
            ax.plot(rpm[lone], H[a, lone, j], "o", color=col, ms=4 if j == 0 else 3, zorder=3)
        ok = np.isfinite(h0)
        if ok.any():
            ax.fill_between(rpm, np.where(ok, h0, hi), hi, where=ok, color=col, alpha=0.10, lw=0, zorder=1)
            for i in _mark_positions(rpm, h0):
                ax.annotate("(+)" if D[a, i, 0] > 0 else "(-)", (rpm[i], h0[i]), xytext=(0, 4),
                            textcoords="offset points", ha="center", va="bottom", fontsize=9, color=col,
                            fontweight="bold", zorder=4, path_effects=[withStroke(linewidth=2.5, foreground="white")])
        else:
            ax.text(0.5, 0.5, f"no threshold up to h = {h_max:g}: stable over this speed range",
                    transform=ax.transAxes, ha="center", va="center", fontsize=10, color=col)
        if H2 is not None and H2[a] is not None:
            ax.plot(rpm2, H2[a], color=COMPARE_COLOUR, lw=2.0, ls="-.", zorder=3)
            for i in _mark_positions(rpm2, H2[a], n=7):
                ax.annotate("(+)" if D2[a][i] > 0 else "(-)", (rpm2[i], H2[a][i]), xytext=(0, -4),
                            textcoords="offset points", ha="center", va="top", fontsize=8, color=COMPARE_COLOUR,
                            fontweight="bold", zorder=4, path_effects=[withStroke(linewidth=2.5, foreground="white")])
        ax.set_title(f"{MECH_CASE.get(mech, '')}: heat input ~ {MECH_INPUT.get(mech, mech)}", loc="left",
                     fontsize=9, color=col, fontweight="bold", pad=3)
        if rated_rpm is not None:
            ax.axvline(rated_rpm, color="0.25", ls=":", lw=1.4, zorder=2)
        ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        ax.set_ylabel(f"$h^*$ = {MECH_RATIO.get(mech, 'h')}")
        ax.grid(True, which="major", alpha=0.5)
        ax.grid(True, which="minor", axis="y", alpha=0.15)
    if rated_rpm is not None:
        axes[0].annotate(f"rated {rated_rpm:g} rpm", (rated_rpm, 1.0), xycoords=("data", "axes fraction"),
                         xytext=(0, 2), textcoords="offset points", ha="center", va="bottom", fontsize=8,
                         color="0.25")
    if ns > 1:
        axes[-1].set_xlim(rpm[0], rpm[-1])
    axes[-1].set_xlabel("rotor speed (rpm)")
    fig.supylabel("threshold heat ratio (log scale)", fontsize=10)
    handles = [Line2D([], [], color="0.3", lw=2.0, ls="-", label="threshold, thermal mode 0 (governing)"
                      + (f": {chart.machine}" if compare is not None else ""))]
    if compare is not None:
        handles.append(Line2D([], [], color=COMPARE_COLOUR, lw=2.0, ls="-.",
                              label=f"governing threshold: {compare.machine or 'compared machine'}"))
    if m > 1:
        handles.append(Line2D([], [], color="0.3", lw=1.1, ls="--", label="thermal modes 1+"))
    handles.append(Patch(facecolor="0.6", alpha=0.3, label="unstable: growing spiral"))
    handles.append(Line2D([], [], color="none", label="(+) forward, (-) backward turning"))
    if rated_rpm is not None:
        handles.append(Line2D([], [], color="0.25", ls=":", lw=1.4, label="rated speed"))
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    hs = ", ".join(chart.hotspots)
    name = chart.machine or "machine"
    if compare is not None:
        name = f"{name} vs {compare.machine or 'compared machine'}"
    fig.suptitle(title or f"{name}: hot-spot stability chart (hot spots {hs}, q = {chart.q_per_s:g} 1/s)",
                 fontsize=11)
    return fig


def _runs(labels):
    """(start, stop, label) of runs of equal label; stop is the first index of the next
    run (or the last index), so consecutive segments join up."""
    out = []
    s = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[s]:
            out.append((s, min(i, len(labels) - 1), labels[s]))
            s = i
    return out


def _hv(hf) -> str:
    if hf is None or not np.isfinite(hf):
        return ""
    return "h" if hf >= 0.75 else "v" if hf <= 0.25 else ""


def _end_labels(ax, ends, gap=0.035):
    """Mode labels at the right end of their lines, pushed apart vertically (axes fraction)."""
    from matplotlib.transforms import blended_transform_factory

    lo, hi = ax.get_ylim()
    x0, x1 = ax.get_xlim()
    tr = blended_transform_factory(ax.transData, ax.transAxes)
    items = sorted(((y - lo) / (hi - lo), x, s, c) for y, x, s, c in ends)
    placed = []
    for f, x, s, c in items:
        if placed and f < placed[-1][0] + gap:
            f = placed[-1][0] + gap
        placed.append((f, x, s, c))
    for f, x, s, c in placed:
        ax.text(x + 0.005 * (x1 - x0), f, s, transform=tr, fontsize=8, color=c, va="center", ha="left")


def plot_campbell(campbell, rated_rpm=None, title=None, compare=None, *, fmax_cpm=None, fig=None, ax=None):
    """Two stacked panels: damped natural frequency (cpm) and damping ratio (%) against speed.

    Forward-whirling stretches solid, backward dashed; a mode whose nodes do not all whirl
    the same way ("mixed") is drawn by its dominant direction (forward energy share above or
    below 0.5). The 1x line and the critical speeds (its crossings) are marked; modes are
    labelled h / v where their horizontal energy share at rated speed (else at the last
    speed) makes it clear (>= 0.75 / <= 0.25). ``compare``: a second Campbell diagram
    (e.g. the machine after a modification, Eckert et al., Fig. 10), drawn in a second
    column with the same axes. ``fmax_cpm``: top of the frequency axis (default 1.5 x the
    top speed, so heavily damped high branches do not squash the rest). Each mode has its
    own colour (no repeats); a branch found at fewer than two speeds is not drawn or
    labelled. ``fig``: draw into this figure. Returns the Figure (:func:`save_figure` writes it).
    """
    if ax is not None:
        raise ValueError("ax=: the Campbell diagram has two panels (frequency, damping); pass fig= instead")
    plt = _pyplot()
    from matplotlib.lines import Line2D

    diagrams = [campbell] if compare is None else [campbell, compare]
    figsize = FIGSIZE if compare is None else (1.75 * FIGSIZE[0], FIGSIZE[1])
    fig, axes = _axes(plt, fig, None, 2, len(diagrams), figsize, sharex=True, sharey="row",
                      gridspec_kw={"height_ratios": [3, 2]})
    if fmax_cpm is not None and not fmax_cpm > 0:
        raise ValueError(f"fmax_cpm = {fmax_cpm}: the top of the frequency axis must be > 0 cpm")
    top = fmax_cpm or max(_campbell_top(cb) for cb in diagrams)
    zmax = max(_campbell_zmax(cb) for cb in diagrams)
    mode_handles = []
    for c, cb in enumerate(diagrams):
        handles = _campbell_panels(axes[0, c], axes[1, c], cb, rated_rpm, top, zmax)
        if compare is None:  # with two diagrams the mode numbers differ: the line-end labels name them
            mode_handles = handles
        if compare is not None:
            axes[0, c].text(0.02, 0.97, cb.machine or f"machine {c + 1}", transform=axes[0, c].transAxes,
                            ha="left", va="top", fontsize=10, fontweight="bold",
                            bbox={"facecolor": "white", "edgecolor": "0.6", "pad": 3})
        if c > 0:
            axes[0, c].set_ylabel("")
            axes[1, c].set_ylabel("")
    style = [Line2D([], [], color="0.3", ls="-", label="forward whirl"),
             Line2D([], [], color="0.3", ls="--", label="backward whirl"),
             Line2D([], [], color="0.2", lw=1.0, label="1x (synchronous)"),
             Line2D([], [], marker="o", mfc="none", mec="black", ls="none", label="critical speed"),
             Line2D([], [], marker="x", color="0.55", ls="none",
                    label=f"1x crossing, damping > {100 * HEAVY_DAMPING:.0f} %")]
    if rated_rpm is not None:
        style.append(Line2D([], [], color="0.25", ls=":", lw=1.4, label="rated speed"))
    fig.legend(handles=mode_handles + style, loc="outside lower center", ncol=5 if compare is None else 8,
               fontsize=7, frameon=False)
    name = campbell.machine or "machine"
    if compare is not None:
        name = f"{name} vs {compare.machine or 'compared machine'}"
    fig.suptitle(title or f"{name}: Campbell diagram (h / v: horizontal / vertical mode)", fontsize=11)
    return fig


def _campbell_top(campbell) -> float:
    """Default top of the frequency axis: 1.5 x the top speed (cpm = rpm)."""
    rpm = np.asarray(campbell.speeds_rad_s) / RPM
    return 1.5 * max(float(rpm[-1]), 1.0)


def _campbell_zmax(campbell) -> float:
    zeta = 100.0 * np.asarray(campbell.damping_ratio)
    zmax = np.nanmax(zeta) if np.isfinite(zeta).any() else 1.0
    return max(1.0, 1.05 * zmax)


def _campbell_panels(ax1, ax2, campbell, rated_rpm, top, zmax):
    """Draw one Campbell diagram on (frequency, damping) axes; returns the mode legend handles."""
    from matplotlib.lines import Line2D

    rpm = np.asarray(campbell.speeds_rad_s) / RPM
    cpm = np.asarray(campbell.wd_rad_s) * 60.0 / (2 * np.pi)
    zeta = 100.0 * np.asarray(campbell.damping_ratio)
    ff = np.asarray(campbell.forward_fraction)
    hf = np.asarray(campbell.horizontal_fraction)
    ns, k = cpm.shape
    ref = int(np.argmin(np.abs(rpm - rated_rpm))) if rated_rpm is not None else ns - 1
    mode_handles = []
    ends = []
    colours = mode_colours(k)
    for j in range(k):
        good = np.flatnonzero(np.isfinite(cpm[:, j]))
        if good.size < 2:  # found at one speed: no line to draw, so no label either
            continue
        col = colours[j]
        lab = _hv(hf[ref, j])
        fwd = ["f" if not np.isfinite(v) or v >= 0.5 else "b" for v in ff[:, j]]
        spinning = np.flatnonzero(rpm > 0)
        if spinning.size:  # at standstill forward and backward are the same: follow the first spinning speed
            for i in np.flatnonzero(rpm <= 0):
                fwd[i] = fwd[spinning[0]]
        for a, b, w in _runs(fwd):
            seg = slice(a, b + 1)
            ls = "-" if w == "f" else "--"
            ax1.plot(rpm[seg], cpm[seg, j], color=col, ls=ls, lw=1.6)
            ax2.plot(rpm[seg], zeta[seg, j], color=col, ls=ls, lw=1.6)
        inside = good[cpm[good, j] <= top]
        if inside.size:  # the label at the line's last point inside the frequency range
            ends.append((cpm[inside[-1], j], rpm[inside[-1]], f"{j}{lab}", col))
        mode_handles.append(Line2D([], [], color=col, lw=1.6, label=f"mode {j}" + (f" ({lab})" if lab else "")))
    ax1.plot(rpm, rpm, color="0.2", lw=1.0, zorder=1)
    i1 = int(0.3 * (ns - 1))
    ax1.annotate("1x", (rpm[i1], rpm[i1]), xytext=(-4, 4), textcoords="offset points", fontsize=9,
                 ha="right", va="bottom", color="0.2")
    n = 0
    for c in campbell.critical_speeds:
        r = c["speed_rpm"]
        if c["damping_ratio"] > HEAVY_DAMPING:  # no resonance peak: a grey cross, no label
            ax1.plot(r, r, "x", color="0.55", ms=5, mew=1.0, zorder=4)
            continue
        n += 1
        ax1.plot(r, r, "o", mfc="none", mec="black", ms=7, mew=1.3, zorder=5)
        ax2.plot(r, 100 * c["damping_ratio"], "o", mfc="none", mec="black", ms=6, mew=1.2, zorder=5)
        off, ha = ((7, -9), "left") if n % 2 == 1 else ((-7, 7), "right")
        ax1.annotate(f"{r:.0f}", (r, r), xytext=off, textcoords="offset points", fontsize=7, color="0.2",
                     ha=ha, va="center")
    if rated_rpm is not None:
        for ax in (ax1, ax2):
            ax.axvline(rated_rpm, color="0.25", ls=":", lw=1.4)
        ax1.annotate(f"rated {rated_rpm:g} rpm", (rated_rpm, 1.0), xycoords=("data", "axes fraction"),
                     xytext=(0, 2), textcoords="offset points", ha="center", va="bottom", fontsize=8,
                     color="0.25")
    ax1.set_ylim(0, top)
    if ns > 1:
        ax1.set_xlim(rpm[0], rpm[-1] + 0.06 * (rpm[-1] - rpm[0]))
    ax1.set_ylabel("damped natural frequency (cpm)")
    _end_labels(ax1, ends)
    ax2.set_ylim(0, zmax)
    ax2.set_ylabel("damping ratio (%)")
    ax2.set_xlabel("rotor speed (rpm)")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.5)
    return mode_handles
