"""``spiralwatch model limit MACHINE --h H --saturation-um-pp S [...]``: limit circles of a saturating hot spot.

For a heat input h = h0 f(s / s_sat) (model.limit), the limit circle at each speed: the
hot-spot orbit, the radius of the circle at every probe, its period and direction, its
stability; with ``--compare MACHINE2`` or ``--modification MOD.toml`` the same before
and after a change, as ratios (Eckert et al., section 4.5: "less than 30 %"). Registered
in the ``model`` group; schema ``spiralwatch.model.limit/1`` in docs/cli.md.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import model
from monitor.cli import (RPM, CliError, MECHANISM_LABELS, PROG, Progress, _float_type, _table, add_compare_option,
                         add_hotspots_option, add_json_option, add_machine_argument, add_plot_option, add_q_option,
                         add_speeds_option, command, emit_json, warn)
from monitor.cli import model_cmd  # declares the "model" group
from monitor.io.validate import MAX_SPEED_RPM

if TYPE_CHECKING:  # imported where used: the parser must not load scipy
    from model.limit import SaturationLaw

SCHEMA = "spiralwatch.model.limit/1"


def read_law_table(path: Path, s_sat_um_pp: float) -> "SaturationLaw":
    """A tabulated law from a CSV file of rows ``r,f`` (r = s / s_sat; header and # comments allowed)."""
    rows = []
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            for n, row in enumerate(csv.reader(fh), 1):
                if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                    continue
                if len(row) != 2:
                    raise CliError(f"--law-table {str(path)!r} line {n}: need two columns r,f, got {len(row)}")
                try:
                    rows.append((float(row[0]), float(row[1])))
                except ValueError:
                    if rows:  # only the first line may be a header
                        raise CliError(f"--law-table {str(path)!r} line {n}: {','.join(row)!r} is not two "
                                       "numbers r,f") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CliError(f"--law-table {str(path)!r}: cannot read it ({err})") from err
    if not rows:
        raise CliError(f"--law-table {str(path)!r}: no rows r,f")
    r, f = zip(*rows)
    from model.limit import SaturationLaw

    return SaturationLaw.table(r, f, s_sat_um_pp, source=str(path))


def _args(p):
    add_machine_argument(p)
    add_speeds_option(p, "the rated speed; speeds must be > 0")
    p.add_argument("--mechanism", choices=tuple(model.MECHANISMS), default="velocity",
                   help="heat-input mechanism (default velocity: h = pW^2/q)")
    p.add_argument("--h", type=_float_type("heat ratio", ge=0), required=True, metavar="H0",
                   help="small-amplitude heat ratio h0 shared by the hot spots (held at every speed, or given at "
                   "--h-speed)")
    p.add_argument("--h-speed", type=_float_type("--h-speed", gt=0, le=MAX_SPEED_RPM), metavar="RPM",
                   help="h0 is the heat ratio at this speed and p is held, so h0 scales as W^(k+1) "
                   "(default: h0 held at every speed, as model eig)")
    p.add_argument("--saturation-um-pp", type=_float_type("--saturation-um-pp", gt=0), required=True, metavar="S",
                   help="s_sat: hot-spot orbit (um pp) at which the saturation law falls to f = 1/2 (rational) "
                   "or tanh(1) (tanh); the simulator's saturation_um_pp")
    p.add_argument("--law", choices=("rational", "tanh"), default="rational",
                   help="saturation law f(r), r = s / s_sat: rational 1/(1 + r^2) (default) or tanh(r)/r")
    p.add_argument("--law-table", type=Path, metavar="FILE.csv",
                   help="instead of --law: a tabulated f(r) as CSV rows r,f (r from 0 with f = 1, f "
                   "non-increasing; held beyond the last row)")
    add_q_option(p)
    add_hotspots_option(p)
    add_compare_option(p, "limit circles before (MACHINE) and after (MACHINE2), with their ratio")
    p.add_argument("--modification", type=Path, metavar="MOD.toml",
                   help="instead of --compare: a modification file (docs/diagnosis.md, what-if) applied to MACHINE")
    p.add_argument("--heat-factor", type=_float_type("--heat-factor", ge=0), default=None, metavar="F",
                   help="heat ratio after the change times F (e.g. low-friction brushes 0.14/0.26; default 1, "
                   "or the modification file's [heat] ratio_factor)")
    add_json_option(p)
    add_plot_option(p, "the limit-circle radius at the probes and the hot-spot orbit against speed")


def _law(args) -> "SaturationLaw":
    if args.law_table is not None:
        return read_law_table(args.law_table, args.saturation_um_pp)
    from model.limit import SaturationLaw

    return SaturationLaw(args.law, args.saturation_um_pp)


def _other(args):
    """(second system or None, its label, heat factor) for --compare; --modification is done in whatif."""
    if args.compare and args.modification:
        raise CliError("give --compare MACHINE2 or --modification MOD.toml, not both")
    if args.heat_factor is not None and not (args.compare or args.modification):
        raise CliError("--heat-factor needs --compare or --modification")
    if args.compare:
        return model.load_machine(args.compare), args.compare, 1.0 if args.heat_factor is None else args.heat_factor
    return None, None, 1.0


def _f(x, fmt="{:.4g}", none="-"):
    return none if x is None or not math.isfinite(x) else fmt.format(x)


def _rows(cycles):
    rows = []
    for lc in cycles:
        if lc.exists:
            big = int(np.argmax(lc.probe_radius_um_pp)) if len(lc.probes) else None
            rows.append([f"{lc.speed_rpm:g}", _f(lc.h0), _f(lc.h_star), _f(float(np.max(lc.orbit_um_pp))),
                         (f"{lc.probe_radius_um_pp[big]:.4g} {lc.probes[big]}" if big is not None else "-"),
                         _f(lc.period_s / 60.0), lc.direction, "stable" if lc.stable else "UNSTABLE"])
        else:
            rows.append([f"{lc.speed_rpm:g}", _f(lc.h0), _f(lc.h_star), "-", "-", "-", "-",
                         lc.status.replace("_", " ")])
    return _table(["rpm", "h0", "h*", "orbit um pp", "largest radius um pp", "period min", "direction", "cycle"],
                  rows, "rrrrrrll")


def _radius_table(cycles):
    probes = cycles[0].probes
    rows = [[f"{lc.speed_rpm:g}"] + [_f(v, "{:.3g}") for v in lc.probe_radius_um_pp] for lc in cycles if lc.exists]
    return _table(["rpm"] + list(probes), rows) if rows else ""


def plot_limit_cycles(cycles, path, *, compare=None, machine="", compare_name="", law: "SaturationLaw | None" = None):
    """Limit-circle radius at each probe (top) and largest hot-spot orbit (bottom) against speed."""
    from model.plots import _pyplot, _save

    plt = _pyplot()
    rpm = np.array([c.speed_rpm for c in cycles])
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8.0, 6.5), constrained_layout=True)
    sets = [(cycles, "-", machine)] + ([(compare, "--", compare_name)] if compare is not None else [])
    for cyc, style, label in sets:
        R = np.array([c.probe_radius_um_pp for c in cyc])
        for j, p in enumerate(cyc[0].probes):
            ax1.plot(rpm, R[:, j], style, color=f"C{j % 10}", marker="o", ms=3, label=p if style == "-" else None)
        if compare is not None:
            ax1.plot([], [], style, color="black", label=label)  # line style key
        orbit = np.array([np.max(c.orbit_um_pp) for c in cyc])
        ax2.plot(rpm, orbit, style, color="tab:red" if style == "-" else "tab:green", marker="o", ms=3,
                 label=f"largest hot-spot orbit ({label})")
        bad = [c.speed_rpm for c in cyc if not c.exists]
        if bad:
            ax2.plot(bad, np.zeros(len(bad)), "x", color="grey" if style == "-" else "tab:green",
                     label=f"no limit cycle ({label})")
        unstable = [(c.speed_rpm, np.max(c.orbit_um_pp)) for c in cyc if c.exists and not c.stable]
        if unstable:
            ax2.plot(*zip(*unstable), "o", mfc="none", mec="black", ms=8, label="unstable cycle")
    if law is not None:
        ax2.axhline(law.s_sat_um_pp, color="grey", lw=0.8, ls=":", label=f"s_sat = {law.s_sat_um_pp:g} um pp")
    ax1.set_ylabel("limit-circle radius (um pp)")
    ax2.set_ylabel("hot-spot orbit (um pp)")
    ax2.set_xlabel("speed (rpm)")
    ax1.set_ylim(bottom=0)
    ax2.set_ylim(bottom=0)
    ax1.legend(fontsize=7, ncol=2)
    ax2.legend(fontsize=7)
    ax1.set_title(f"{machine}: limit cycles" + (f" vs {compare_name}" if compare is not None else "")
                  + (f", {law.describe()}" if law is not None else ""), fontsize=9)
    return _save(fig, path)


@command(
    "limit",
    group="model",
    help="limit circles of a saturating hot spot: orbit, radius at the probes, period, stability; before/after",
    description="Limit cycles of hot-spot spirals with a heat input that saturates with vibration, "
    "h = h0 f(s / s_sat) (Eckert et al., section 4.3): at each speed the amplitude at which the "
    "governing thermal mode is neutral (alpha = 0), the radius of the circle the 1x vector runs on "
    "at every probe, its period and direction, and whether it is stable (d alpha / d amplitude < 0). "
    "With --compare or --modification the same after a change and the ratio after/before "
    "(section 4.5: 'less than 30 % of the original value').",
    arguments=_args,
)
def cmd_model_limit(args) -> int:
    from model.limit import compare_limit_cycles, heat_ratio_at, limit_cycles

    system = model_cmd._load(args)
    names = model_cmd._check_hotspots(system, args.hotspots)
    law = _law(args)
    rated = model_cmd._rated_rpm(system)
    if args.speeds is None:
        if rated is None:
            raise CliError(f"machine {system.name!r} has no rated speed; give --speeds (rpm)")
        rpm = np.array([rated])
    else:
        rpm = np.unique(np.asarray(args.speeds, float))
    if rpm[0] <= 0:
        raise CliError(f"--speeds: speed {rpm[0]:g} rpm must be > 0 for a limit cycle")
    other, other_name, factor = _other(args)
    mod = None
    if args.modification is not None:
        from monitor.diagnosis.whatif import load_modification

        mod = load_modification(args.modification)
        other_name = mod.name or str(args.modification)
        factor = mod.heat_ratio_factor if args.heat_factor is None else args.heat_factor
    if other is not None:
        missing = [n for n in names if n not in {h.name for h in other.hotspots}]
        if missing:
            raise CliError(f"{other_name!r}: machine {other.name!r} has no hot spot {', '.join(map(repr, missing))}")
    warnings = model_cmd._extrapolation_warnings(system, rpm, "limit speeds:")
    if other is not None:
        warnings += model_cmd._extrapolation_warnings(other, rpm, f"limit speeds ({other.name}):")
    for w in warnings:
        warn(w)
    ref = None if args.h_speed is None else args.h_speed * RPM
    with Progress(f"{PROG} model limit {system.name}") as prog:
        if mod is not None:
            from monitor.diagnosis.whatif import limit_cycle_what_if

            other, comparisons, notes, unavailable = limit_cycle_what_if(
                args.machine, system, mod, rpm, args.mechanism, args.h, law, q=args.q, hotspots=names,
                h_speed_rpm=args.h_speed, heat_factor=factor, progress=prog)
            for w in (*notes, *unavailable):
                warn(w)
                warnings.append(w)
        elif other is not None:
            comparisons = []
            for i, r in enumerate(rpm):
                W = r * RPM
                comparisons.append(compare_limit_cycles(system, other, W, args.mechanism,
                                                        heat_ratio_at(args.h, W, args.mechanism, ref), law, q=args.q,
                                                        hotspots=names, heat_factor_after=factor))
                prog(i + 1, len(rpm))
        else:
            comparisons = []
            before = limit_cycles(system, rpm * RPM, args.mechanism, args.h, law, q=args.q, hotspots=names,
                                  h_reference_speed=ref, progress=prog).cycles
    if comparisons:
        before, after = [c.before for c in comparisons], [c.after for c in comparisons]
    else:
        after = []
    if not any(c.exists for c in before):
        none = f"no limit cycle at any of the {len(rpm)} speeds on {system.name}: " + before[0].message
        warnings.append(none)
        warn(none)
    if args.plot:
        plot_limit_cycles(before, args.plot, compare=after or None, machine=system.name,
                          compare_name=other.name if other is not None else "", law=law)
    assumed = (f"{args.mechanism} heat input, h0 = {MECHANISM_LABELS[args.mechanism]} = {args.h:g}"
               + (f" at {args.h_speed:g} rpm (p held)" if args.h_speed else " at every speed")
               + f", saturation {law.describe()}, q = {args.q:g} 1/s")
    if args.json:
        emit_json(SCHEMA, {
            "machine": system.name, "source": str(system.source), "rated_speed_rpm": rated,
            "mechanism": args.mechanism, "heat_ratio": MECHANISM_LABELS[args.mechanism], "h": args.h,
            "h_speed_rpm": args.h_speed, "q_per_s": args.q, "saturation": law.to_dict(), "hotspots": names,
            "probes": list(before[0].probes), "assumed": assumed,
            "results": [c.to_dict() for c in before],
            "compare": None if other is None else {
                "machine": other.name, "source": str(other.source), "label": other_name, "heat_factor": factor,
                "results": [c.to_dict() for c in after],
                "ratios": [{"speed_rpm": float(f"{r:.10g}"), **{k: v for k, v in c.to_dict().items()
                                                                if k not in ("before", "after")}}
                           for r, c in zip(rpm, comparisons)]},
            "plot": str(args.plot) if args.plot else None,
            "warnings": warnings,
        })
        return 0
    out = [f"{system.name}: limit cycles, hot spots {', '.join(names)}; assumed: {assumed}",
           "orbit: largest forward 1x hot-spot orbit; radius: of the circle the 1x vector runs on (rotating part); "
           "stable: d alpha / d amplitude < 0", "", _rows(before)]
    radii = _radius_table(before)
    if radii:
        out += ["", "limit-circle radius at each probe, um pp:", radii]
    for lc in before:
        if not lc.exists:
            out.append(f"  {lc.message}")
    if other is not None:
        out += ["", f"after: {other.name} ({other_name}), heat ratio x {factor:g}", _rows(after)]
        out += ["", "after / before:"]
        for c in comparisons:
            line = f"  {c.message}"
            if c.probe_ratio and np.isfinite(c.orbit_ratio) and c.orbit_ratio > 0:
                line += "; radius ratio " + ", ".join(f"{p} {100 * v:.3g} %" for p, v in c.probe_ratio.items())
            out.append(line)
    if args.plot:
        out += ["", f"plot written to {args.plot}"]
    print("\n".join(out))
    return 0

