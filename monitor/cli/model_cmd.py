"""``spiralwatch model ...``: info, campbell, chart and eig of a rotor-bearing model.

Registered with :func:`monitor.cli.command` in the ``model`` group; the JSON schemas
``spiralwatch.model.<cmd>/1`` are documented in docs/cli.md.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import model
from monitor.cli import (RPM, CliError, Progress, _float_type, _g, _int_type, _mechanism_list, _table,
                         add_compare_option, add_hotspots_option, add_json_option, add_machine_argument,
                         add_plot_option, add_q_option, add_speeds_option, command, emit_json, group, warn,
                         MECHANISM_LABELS, PROG)
from monitor.io.validate import MAX_SPEED_RPM
from spiralwatch_errors import SpiralwatchError


def _rpm(w):
    """rad/s -> rpm, rounded to 10 significant digits (3000.0, not 3000.0000000000005)."""
    if np.isscalar(w):
        return float(f"{float(w) / RPM:.10g}")
    return np.array([float(f"{v / RPM:.10g}") for v in np.asarray(w, float)])


def _rated_rpm(system) -> float | None:
    return None if system.rated_speed is None else _rpm(float(system.rated_speed))


def _table_ranges(system) -> list[tuple[str, float, float]]:
    return [(t.name, float(t.speeds[0]) / RPM, float(t.speeds[-1]) / RPM) for t in system.tables if len(t.speeds) > 1]


def _extrapolation_warnings(system, speeds_rpm, what: str) -> list[str]:
    """One message per table whose range the speeds leave (coefficients are then held)."""
    speeds_rpm = np.atleast_1d(np.asarray(speeds_rpm, float))
    by_range: dict = {}
    for name, lo, hi in _table_ranges(system):
        by_range.setdefault((lo, hi), []).append(name)
    msgs = []
    for (lo, hi), names in by_range.items():
        tol = 1e-9 * max(1.0, abs(hi))
        out = speeds_rpm[(speeds_rpm < lo - tol) | (speeds_rpm > hi + tol)]
        if out.size:
            which = f"table of {names[0]!r}" if len(names) == 1 else "tables of " + ", ".join(map(repr, names))
            msgs.append(
                f"{what} {_fmt_speed_set(out)} outside the speed {which} "
                f"({lo:g}-{hi:g} rpm): coefficients are held at the table end"
            )
    return msgs


def _fmt_speed_set(rpms) -> str:
    rpms = np.sort(np.asarray(rpms, float))
    if rpms.size == 1:
        return f"{rpms[0]:g} rpm is"
    return f"{rpms.size} speeds ({rpms[0]:g}-{rpms[-1]:g} rpm) are"


def _load(args):
    """The machine of ``args.machine``, after the cheap checks of the other arguments."""
    _check_plot_path(getattr(args, "plot", None))
    return model.load_machine(args.machine)


def _speeds_or_default(args, default_rpm: np.ndarray) -> np.ndarray:
    return default_rpm if args.speeds is None else np.asarray(args.speeds, float)


def _check_hotspots(system, names):
    if names is None:
        if not system.hotspots:
            raise CliError(f"machine {system.name!r} declares no hot spots: nothing to analyse thermally")
        return [h.name for h in system.hotspots]
    for nm in names:
        system.hotspot(nm)  # raises ModelError naming the known ones
    return list(names)


def _check_plot_path(path) -> None:
    """Fail before any computing when --plot cannot be written."""
    if path is None:
        return
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise CliError(f"--plot {str(path)!r}: the file name must end in .png")
    if not path.parent.is_dir():
        raise CliError(f"--plot {str(path)!r}: directory {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise CliError(f"--plot {str(path)!r} is a directory")


def _direction_mark(d) -> str:
    return "(+)" if d > 0 else "(-)" if d < 0 else ""


def _orientation(hf) -> str:
    """'h' or 'v' when the horizontal energy share makes it clear, else 'h+v'."""
    if hf is None or not math.isfinite(hf):
        return "-"
    return "h" if hf >= 0.75 else "v" if hf <= 0.25 else "h+v"


# --------------------------------------------------------------------------- model group

group(
    "model",
    help="rotordynamic model of a machine: summary, Campbell diagram, hot-spot stability",
    description="Analyse the linear rotor-bearing model of a machine and its hot spots "
    "(Newkirk effect): model summary, Campbell diagram, hot-spot stability chart "
    "(threshold heat ratio against speed) and thermal eigenvalues at given speeds.",
)


# ---- model info


def _info_args(p):
    add_machine_argument(p)
    add_json_option(p)


def _info_payload(system, spec) -> dict:
    rotor = None
    if not str(system.source).endswith(".npz"):
        try:
            rotor = model.load_rotor(spec)
        except SpiralwatchError:
            rotor = None
    nz = system.nodes_z
    nr = system.rotor_dofs or system.n
    n_nodes = len(nz) if nz is not None else nr // 4
    length = float(nz[-1] - nz[0]) if nz is not None and len(nz) else None
    ix = np.arange(0, nr, 4)
    mass = float(system.M[ix][:, ix].sum()) if nr else None  # rigid x-translation, rotor DOFs only
    kinds = {b.tag: b for b in rotor.bearings} if rotor is not None else {}
    supports = []
    for t in system.tables:
        b = kinds.get(t.name)
        node = int(b.node) if b is not None else None
        supports.append(
            {
                "name": t.name,
                "kind": b.kind if b is not None else "matrix",
                "node": node,
                "z_m": float(nz[node]) if node is not None and nz is not None else None,
                "table_speeds_rpm": [_rpm(float(s)) for s in t.speeds],
                "pedestal": b is not None and b.pedestal is not None,
                "has_mass_coefficients": t.M is not None,
            }
        )
    pedestals = []
    if rotor is not None:
        for b in rotor.bearings:
            if b.pedestal is not None:
                pd = b.pedestal
                pedestals.append(
                    {"bearing": b.tag, "mass_x_kg": pd.mx, "mass_y_kg": pd.my, "kx_N_per_m": pd.kx,
                     "ky_N_per_m": pd.ky, "cx_N_s_per_m": pd.cx, "cy_N_s_per_m": pd.cy}
                )
    seats = {s.name: s for s in rotor.hotspots} if rotor is not None else {}
    hotspots = []
    for h in system.hotspots:
        s = seats.get(h.name)
        hotspots.append(
            {
                "name": h.name,
                "node": int(h.node),
                "z_m": h.z,
                "um_per_K_h": float(h.um_per_K[0]),
                "um_per_K_v": float(h.um_per_K[1]),
                "motion": h.motion,
                "seat_z0_m": s.z0 if s else None,
                "seat_z1_m": s.z1 if s else None,
                "diameter_m": s.diameter if s else None,
                "reference": s.reference if s else None,
            }
        )
    probes = [{"name": p.name, "z_m": p.z, "angle_deg": p.angle_deg, "kind": p.kind} for p in system.probes]
    rated = _rated_rpm(system)
    warnings = []
    if rated is not None:
        for name, lo, hi in _table_ranges(system):
            if not lo - 1e-9 * max(1.0, hi) <= rated <= hi + 1e-9 * max(1.0, hi):
                warnings.append(
                    f"rated speed {rated:g} rpm is outside the speed table of {name!r} ({lo:g}-{hi:g} rpm): "
                    "its coefficients are held at the table end"
                )
    else:
        warnings.append("no rated speed in the machine description: 'model eig' needs --speeds; "
                        "campbell and chart default to speeds up to 5000 rpm")
    return {
        "machine": system.name,
        "source": str(system.source),
        "description": (rotor.extra.get("description") if rotor is not None else None) or None,
        "dofs": int(system.n),
        "shaft_dofs": int(nr),
        "pedestal_dofs": int(system.n - nr),
        "nodes": int(n_nodes),
        "shaft_length_m": length,
        "rotor_mass_kg": mass,
        "rated_speed_rpm": rated,
        "supports": supports,
        "pedestals": pedestals,
        "hotspots": hotspots,
        "probes": probes,
        "warnings": warnings,
    }


@command(
    "info",
    group="model",
    help="summarise a machine: DOFs, shaft, bearings, seals, pedestals, hot spots, probes",
    description="Summarise a machine model: DOFs, nodes, shaft length and mass, bearings and "
    "seals with their coefficient table speed ranges, pedestals, hot spots (thermal deflection "
    "per kelvin, position, node), probes and rated speed. Warns when the rated speed lies "
    "outside a bearing table.",
    arguments=_info_args,
)
def cmd_model_info(args) -> int:
    system = _load(args)
    info = _info_payload(system, args.machine)
    for w in info["warnings"]:
        warn(w)
    if args.json:
        emit_json("spiralwatch.model.info/1", info)
        return 0
    out = [f"{info['machine']}  ({info['source']})"]
    if info["description"]:
        out.append(f"  {info['description']}")
    rated = info["rated_speed_rpm"]
    out.append(f"  rated speed     {rated:g} rpm ({rated * RPM:.2f} rad/s)" if rated is not None else "  rated speed     not given")
    out.append(
        f"  DOFs            {info['dofs']} ({info['nodes']} shaft nodes x 4"
        + (f" + {info['pedestal_dofs']} pedestal DOFs)" if info["pedestal_dofs"] else ")")
    )
    if info["shaft_length_m"] is not None:
        out.append(f"  shaft length    {info['shaft_length_m']:.4g} m")
    if info["rotor_mass_kg"] is not None:
        out.append(f"  rotor mass      {info['rotor_mass_kg']:.5g} kg (shaft, disks and masses)")
    out.append("")
    out.append("bearings and seals")
    rows = []
    for s in info["supports"]:
        sp = s["table_speeds_rpm"]
        rng = f"{sp[0]:g}" if len(sp) == 1 else f"{sp[0]:g}-{sp[-1]:g} ({len(sp)} points)"
        rows.append([s["name"], s["kind"], _g(s["z_m"]), "-" if s["node"] is None else s["node"], rng,
                     "yes" if s["pedestal"] else "no"])
    out.append(_table(["name", "kind", "z (m)", "node", "table speeds (rpm)", "pedestal"], rows, "llrrll")
               if rows else "  none")
    if info["pedestals"]:
        out.append("")
        out.append("pedestals")
        rows = [[p["bearing"], _g(p["mass_x_kg"]), _g(p["mass_y_kg"]), _g(p["kx_N_per_m"]), _g(p["ky_N_per_m"]),
                 _g(p["cx_N_s_per_m"]), _g(p["cy_N_s_per_m"])] for p in info["pedestals"]]
        out.append(_table(["bearing", "mx (kg)", "my (kg)", "kx (N/m)", "ky (N/m)", "cx (N s/m)", "cy (N s/m)"], rows))
    out.append("")
    out.append("hot spots (thermal deflection at the hot-spot node per kelvin across the seat)")
    rows = [[h["name"], _g(h["z_m"]), h["node"], _g(h["um_per_K_h"], 3), _g(h["um_per_K_v"], 3), h["motion"],
             "-" if h["seat_z0_m"] is None else f"{h['seat_z0_m']:g}-{h['seat_z1_m']:g}",
             _g(h["diameter_m"])] for h in info["hotspots"]]
    out.append(_table(["name", "z (m)", "node", "um/K h", "um/K v", "motion", "seat (m)", "D (m)"], rows, "lrrrrlrr")
               if rows else "  none")
    out.append("")
    out.append("probes (angle from +x toward +y)")
    rows = [[p["name"], _g(p["z_m"]), _g(p["angle_deg"]), p["kind"]] for p in info["probes"]]
    out.append(_table(["name", "z (m)", "angle (deg)", "kind"], rows, "lrrl") if rows else "  none")
    print("\n".join(out))
    return 0


# ---- model campbell


def _campbell_args(p):
    add_machine_argument(p)
    add_speeds_option(p, "0 to 1.3 x rated speed, 41 speeds; 0-5000 rpm without a rated speed")
    p.add_argument("--modes", type=_int_type("mode count", 1, 200), default=8, metavar="N",
                   help="number of damped modes to track and report (lowest by frequency at the first speed; default 8)")
    p.add_argument("--method", choices=("auto", "dense", "sparse", "projected"), default="auto",
                   help="eigensolver: dense (all eigenvalues), sparse (shift-invert Arnoldi with banded LU), "
                   "projected (modal projection refined on the full model) or auto (dense below 60 DOFs, "
                   "else projected; default)")
    add_compare_option(p, "its critical speeds are listed too, and the plot shows the two diagrams side by side "
                       "(Eckert et al., Fig. 10: before / after)")
    add_json_option(p)
    add_plot_option(p, "the Campbell diagram (frequency and damping ratio against speed)")
    p.add_argument("--max-cpm", type=_float_type("--max-cpm", gt=0), default=None, metavar="CPM",
                   help="top of the plot's frequency axis in cpm (default 1.5 x the top speed)")


@command(
    "campbell",
    group="model",
    help="Campbell diagram: damped natural frequencies and damping against speed, critical speeds",
    description="Damped natural frequencies and damping ratios of the rotor-bearing model "
    "against spin speed, modes tracked across speeds (MAC), critical speeds where a mode "
    "crosses the 1x line, and the modes at rated speed.",
    arguments=_campbell_args,
)
def cmd_model_campbell(args) -> int:
    system = _load(args)
    rated = _rated_rpm(system)
    default = np.linspace(0.0, 1.3 * rated, 41) if rated else np.linspace(0.0, 5000.0, 41)
    rpm = np.unique(_speeds_or_default(args, default))
    warnings = _extrapolation_warnings(system, rpm, "campbell speeds:")
    for w in warnings:
        warn(w)
    other = model.load_machine(args.compare) if args.compare else None
    if other is not None:
        for w in _extrapolation_warnings(other, rpm, f"campbell speeds ({other.name}):"):
            warn(w)
    with Progress(f"{PROG} model campbell {system.name}") as prog:
        cb = model.campbell_diagram(system, rpm * RPM, n_modes=args.modes, method=args.method, progress=prog)
    cb2 = None
    if other is not None:
        with Progress(f"{PROG} model campbell {other.name}") as prog:
            cb2 = model.campbell_diagram(other, rpm * RPM, n_modes=args.modes, method=args.method, progress=prog)
    at_rated = model.modes(system, system.rated_speed, args.modes, args.method) if rated else None
    if args.plot:
        from model.plots import plot_campbell, save_figure

        save_figure(plot_campbell(cb, rated_rpm=rated, compare=cb2, fmax_cpm=args.max_cpm), args.plot)
    if args.json:
        d = cb.to_dict()
        d.pop("machine", None)
        compare = None
        if cb2 is not None:
            compare = {"machine": other.name, "source": str(other.source), **{k: v for k, v in cb2.to_dict().items()
                                                                            if k != "machine"}}
        emit_json(
            "spiralwatch.model.campbell/1",
            {
                "machine": system.name,
                "source": str(system.source),
                "rated_speed_rpm": rated,
                "n_modes": args.modes,
                "method": cb.diagnostics.get("method"),
                **d,
                "at_rated": at_rated.to_dict() if at_rated is not None else None,
                "compare": compare,
                "plot": str(args.plot) if args.plot else None,
                "warnings": warnings,
            },
        )
        return 0
    out = [
        f"{system.name}: Campbell diagram, {len(rpm)} speeds {rpm[0]:g}-{rpm[-1]:g} rpm, "
        f"{cb.wd_rad_s.shape[1]} tracked modes ({cb.diagnostics.get('method')} eigensolver)",
        "",
        "critical speeds (tracked mode crossing the 1x line; mode numbers as in the plot)",
    ]
    out.append(_critical_table(cb))
    if at_rated is not None:
        out.append("")
        out.append(f"modes at rated speed {rated:g} rpm (numbered by frequency at this speed)")
        rows = []
        for i in range(len(at_rated.wd_rad_s)):
            f = at_rated.wd_rad_s[i] / (2 * math.pi)
            hf = float(at_rated.horizontal_fraction[i])
            rows.append([i, f"{f:.2f}", f"{60 * f:.0f}", f"{100 * at_rated.damping_ratio[i]:.2f}", at_rated.whirl[i],
                         f"{at_rated.forward_fraction[i]:.2f}", _orientation(hf), f"{hf:.2f}"])
        out.append(_table(["#", "Hz", "cpm", "damping (%)", "whirl", "fwd share", "h/v", "horiz. share"], rows,
                          "rrrrlrlr"))
        if len(at_rated.wd_rad_s) < args.modes:
            out.append(f"  (only {len(at_rated.wd_rad_s)} underdamped modes found)")
    else:
        out.append("")
        out.append("no rated speed in the machine file: no rated-speed mode table")
    if cb2 is not None:
        out += ["", f"compare: {other.name}, critical speeds", _critical_table(cb2)]
    if args.plot:
        out.append("")
        out.append(f"plot written to {args.plot}")
    print("\n".join(out))
    return 0


def _critical_table(cb) -> str:
    rows = []
    for c in cb.critical_speeds:
        s = int(np.argmin(np.abs(cb.speeds_rad_s - c["speed_rad_s"])))
        hf = float(cb.horizontal_fraction[s, c["mode"]])
        ffs = float(cb.forward_fraction[s, c["mode"]])
        rows.append([f"{c['speed_rpm']:.0f}", c["mode"], c["whirl"], f"{ffs:.2f}", _orientation(hf),
                     f"{100 * c['damping_ratio']:.2f}"])
    return (_table(["rpm", "mode", "whirl", "fwd share", "h/v", "damping (%)"], rows, "rrlrlr") if rows
            else "  none in the speed range")


# ---- model chart


def _chart_args(p):
    add_machine_argument(p)
    add_speeds_option(p, "5%% to 150%% of rated speed, 151 speeds; 250-5000 rpm without a rated speed; "
                         "speeds must be > 0")
    p.add_argument("--mechanisms", type=_mechanism_list, default=list(model.MECHANISMS), metavar="LIST",
                   help="comma list of heat-input mechanisms: displacement (h = pW/q, seals, oil film), "
                   "velocity (h = pW^2/q, brush friction), acceleration (h = pW^3/q, brush inertia); "
                   "a, b, c also accepted (default: all three)")
    add_q_option(p)
    p.add_argument("--h-max", dest="h_max", type=_float_type("h_max", gt=0), default=1e4, metavar="H",
                   help="largest heat ratio searched; a thermal mode stable up to H counts as having no "
                   "threshold (default 1e4)")
    add_hotspots_option(p)
    p.add_argument("--workers", type=_int_type("worker count", 1, 64), default=1, metavar="N",
                   help="processes to spread the speeds over (default 1: in process)")
    add_compare_option(p, "its governing thresholds are summarised too, and the plot draws them over the "
                       "first machine's (Eckert et al., Fig. 11: before / after); it needs the same hot-spot names")
    add_json_option(p)
    add_plot_option(p, "the stability chart (threshold heat ratio against speed, log scale)")


def _chart_rows(chart, n_rows=12):
    """Row indices of the compact table: ~n_rows evenly spaced speeds."""
    ns = len(chart.speeds_rad_s)
    if ns <= n_rows + 2:
        return list(range(ns))
    return sorted(set(np.round(np.linspace(0, ns - 1, n_rows)).astype(int).tolist()))


def _direction_ranges(rpm, direction) -> list[dict]:
    """Contiguous speed ranges of one direction (+1/-1) of the governing mode."""
    out = []
    cur = None
    for r, d in zip(rpm, direction):
        if d == 0:
            cur = None
            continue
        if cur is not None and cur["sign"] == d:
            cur["to_rpm"] = float(r)
        else:
            cur = {"sign": int(d), "from_rpm": float(r), "to_rpm": float(r)}
            out.append(cur)
    return [{"direction": "forward" if c["sign"] > 0 else "backward", "from_rpm": c["from_rpm"], "to_rpm": c["to_rpm"]}
            for c in out]


def _chart_summary(chart, rated_chart):
    rpm = _rpm(chart.speeds_rad_s)
    out = {}
    for a, mech in enumerate(chart.mechanisms):
        h0 = chart.h_star[a, :, 0]
        d0 = chart.direction[a, :, 0]
        ok = np.isfinite(h0)
        entry = {
            "heat_ratio": MECHANISM_LABELS[mech],
            "h_star": h0.tolist(),
            "direction": [None if d == 0 else ("forward" if d > 0 else "backward") for d in d0],
            "minimum": None,
            "direction_ranges": _direction_ranges(rpm, d0),
            "at_rated": None,
        }
        if ok.any():
            i = int(np.nanargmin(np.where(ok, h0, np.nan)))
            entry["minimum"] = {"h_star": float(h0[i]), "speed_rpm": float(rpm[i]),
                                "direction": "forward" if d0[i] > 0 else "backward"}
        if rated_chart is not None:
            hr = float(rated_chart.h_star[a, 0, 0])
            dr = int(rated_chart.direction[a, 0, 0])
            entry["at_rated"] = {"speed_rpm": float(_rpm(rated_chart.speeds_rad_s[0])), "h_star": hr,
                                 "direction": None if dr == 0 else ("forward" if dr > 0 else "backward")}
        out[mech] = entry
    return out


def _chart_of(system, rpm, names, args, rated_rpm=None):
    """(chart, chart at rated speed or None, governing summary) of one machine.

    ``rated_rpm`` overrides the machine's own rated speed (a compared machine is
    summarised at the first machine's)."""
    with Progress(f"{PROG} model chart {system.name}") as prog:
        extra = {"workers": args.workers} if args.workers > 1 else {}
        chart = model.stability_chart(system, rpm * RPM, mechanisms=args.mechanisms, q=args.q, h_max=args.h_max,
                                      hotspots=names, progress=prog, **extra)
    rated = rated_rpm if rated_rpm is not None else _rated_rpm(system)
    rated_chart = None
    if rated:
        rated_chart = model.stability_chart(system, [rated * RPM], mechanisms=args.mechanisms, q=args.q,
                                            h_max=args.h_max, hotspots=names)
    failures = chart.diagnostics.get("failures") or {}
    if failures:
        warn(f"{system.name}: threshold search failed at {len(failures)} mechanism/speed points (shown as no "
             f"threshold); first: {next(iter(failures.values()))}")
    return chart, rated_chart, _chart_summary(chart, rated_chart)


def _summary_lines(summary, mechanisms, rpm, h_max) -> list[str]:
    out = []
    for mech in mechanisms:
        s = summary[mech]
        if s["minimum"] is None:
            out.append(f"{mech}: no threshold up to h = {h_max:g} in {rpm[0]:g}-{rpm[-1]:g} rpm")
            continue
        mn = s["minimum"]
        rng = ", ".join(
            f"{'(+)' if r['direction'] == 'forward' else '(-)'} {r['from_rpm']:.0f}"
            + (f"-{r['to_rpm']:.0f}" if r["to_rpm"] > r["from_rpm"] else "")
            for r in s["direction_ranges"]
        )
        line = (f"{mech}: lowest h* = {mn['h_star']:.3g} {'(+)' if mn['direction'] == 'forward' else '(-)'} "
                f"at {mn['speed_rpm']:.0f} rpm; turning {rng} rpm")
        if s["at_rated"] is not None:
            ar = s["at_rated"]
            line += (f"; at rated {ar['h_star']:.3g} {'(+)' if ar['direction'] == 'forward' else '(-)'}"
                     if ar["h_star"] is not None and math.isfinite(ar["h_star"]) else "; stable at rated speed")
        out.append(line)
    return out


@command(
    "chart",
    group="model",
    help="hot-spot stability chart: threshold heat ratio h* against speed per mechanism",
    description="Hot-spot stability chart (Eckert et al., Fig. 9): for each heat-input mechanism "
    "the threshold heat ratio h* above which a thermal mode grows, against speed, with the "
    "direction the 1x vector then turns: (+) forward, (-) backward. Thermal modes are numbered "
    "per speed by rising threshold; mode 0 governs. All selected hot spots share h and q.",
    arguments=_chart_args,
)
def cmd_model_chart(args) -> int:
    system = _load(args)
    names = _check_hotspots(system, args.hotspots)
    rated = _rated_rpm(system)
    default = np.linspace(0.05 * rated, 1.5 * rated, 151) if rated else np.linspace(250.0, 5000.0, 151)
    rpm = np.unique(_speeds_or_default(args, default))
    if rpm[0] <= 0:
        raise CliError(f"--speeds: chart speed {rpm[0]:g} rpm must be > 0 (no heat ratio at standstill)")
    warnings = _extrapolation_warnings(system, rpm, "chart speeds:")
    for w in warnings:
        warn(w)
    other = model.load_machine(args.compare) if args.compare else None
    if other is not None:
        missing = [n for n in names if n not in {h.name for h in other.hotspots}]
        if missing:
            raise CliError(f"--compare {args.compare!r}: machine {other.name!r} has no hot spot "
                           f"{', '.join(map(repr, missing))} (it has {', '.join(h.name for h in other.hotspots) or 'none'})")
        for w in _extrapolation_warnings(other, rpm, f"chart speeds ({other.name}):"):
            warn(w)
    chart, rated_chart, summary = _chart_of(system, rpm, names, args)
    chart2 = summary2 = None
    if other is not None:
        chart2, _, summary2 = _chart_of(other, rpm, names, args, rated_rpm=rated)
    if args.plot:
        from model.plots import plot_stability_chart, save_figure

        save_figure(plot_stability_chart(chart, rated_rpm=rated, compare=chart2), args.plot)
    failures = chart.diagnostics.get("failures") or {}
    if args.json:
        d = chart.to_dict()
        d.pop("machine", None)
        emit_json(
            "spiralwatch.model.chart/1",
            {
                "machine": system.name,
                "source": str(system.source),
                "rated_speed_rpm": rated,
                "mechanisms": list(chart.mechanisms),
                "speeds_rpm": rpm.tolist(),
                **d,
                "governing": summary,
                "diagnostics": {"method": chart.diagnostics.get("method"),
                                "factorizations": chart.diagnostics.get("factorizations"),
                                "failures": failures},
                "compare": None if chart2 is None else {
                    "machine": other.name, "source": str(other.source),
                    **{k: v for k, v in chart2.to_dict().items() if k != "machine"}, "governing": summary2},
                "plot": str(args.plot) if args.plot else None,
                "warnings": warnings,
            },
        )
        return 0
    out = [
        f"{system.name}: hot-spot stability chart, {len(rpm)} speeds {rpm[0]:g}-{rpm[-1]:g} rpm, "
        f"hot spots {', '.join(names)}, q = {args.q:g} 1/s, h searched up to {args.h_max:g}",
        "governing threshold h* (lowest over the thermal modes); the spiral grows above it and turns "
        "(+) forward / (-) backward; 'none' = stable up to h_max",
        "",
    ]
    rows_i = _chart_rows(chart)
    headers = ["rpm"] + [f"{m} {MECHANISM_LABELS[m]}" for m in chart.mechanisms]
    rows = []
    entries = [(float(rpm[i]), [(chart.h_star[a, i, 0], chart.direction[a, i, 0]) for a in range(len(chart.mechanisms))], "")
               for i in rows_i]
    if rated_chart is not None:
        same = [k for k, e in enumerate(entries) if math.isclose(e[0], rated, rel_tol=1e-9)]
        if same:  # the rated speed is one of --speeds: mark that row, do not repeat it
            entries[same[0]] = (*entries[same[0]][:2], "<- rated")
        else:
            entries.append((rated, [(rated_chart.h_star[a, 0, 0], rated_chart.direction[a, 0, 0])
                                    for a in range(len(chart.mechanisms))], "<- rated"))
            entries.sort(key=lambda e: e[0])
    for r, vals, tag in entries:
        cells = [f"{r:.0f}"]
        for h, d in vals:
            cells.append("none" if not math.isfinite(h) else f"{h:.3g} {_direction_mark(d)}")
        rows.append(cells + [tag])  # the tag in a column of its own keeps the table aligned
    out.append(_table(headers + [""], rows, "r" * len(headers) + "l"))
    out.append("")
    out += _summary_lines(summary, chart.mechanisms, rpm, args.h_max)
    if summary2 is not None:
        out += ["", f"compare: {other.name}"]
        out += ["  " + line for line in _summary_lines(summary2, chart.mechanisms, rpm, args.h_max)]
    if args.plot:
        out.append("")
        out.append(f"plot written to {args.plot}")
    print("\n".join(out))
    return 0


# ---- model eig


def _eig_args(p):
    add_machine_argument(p)
    add_speeds_option(p, "the rated speed; speeds must be > 0")
    p.add_argument("--mechanism", choices=tuple(model.MECHANISMS), default="velocity",
                   help="heat-input mechanism: displacement (h = pW/q), velocity (h = pW^2/q) or "
                   "acceleration (h = pW^3/q) (default velocity)")
    p.add_argument("--h", type=_float_type("heat ratio", ge=0), default=1.0, metavar="H",
                   help="dimensionless heat ratio h >= 0 shared by the hot spots; held at every speed "
                   "(p = h q / W^(k+1) changes with speed) unless --h-at is given; h = 0 gives exactly "
                   "-q + iW (default 1.0)")
    p.add_argument("--h-at", dest="h_at", type=_float_type("--h-at speed (rpm)", gt=0, le=MAX_SPEED_RPM), default=None,
                   metavar="RPM", help="h is the heat ratio at RPM: p and q stay fixed (one brush), so at "
                   "speed n the heat ratio is h (n / RPM)^(k+1) (k = 0, 1, 2 by mechanism)")
    add_q_option(p)
    add_hotspots_option(p)
    p.add_argument("--method", choices=("auto", "reduced", "dense"), default="auto",
                   help="reduced: exact 2m x 2m nonlinear eigenproblem (fast); dense: all eigenvalues "
                   "of the augmented first-order system (reference, slower); auto (default): reduced, "
                   "retried with dense (and a warning) where the reduced solver fails, e.g. two "
                   "coincident modes at h = 0")
    add_json_option(p)


def _h_at(args, rpm: float) -> float:
    """Heat ratio at ``rpm``: --h, or with --h-at the h of fixed p and q, h (rpm / h_at)^(k+1)."""
    if args.h_at is None:
        return args.h
    return args.h * (rpm / args.h_at) ** (model.MECHANISMS[args.mechanism] + 1)


def _probe_pattern(tm, i) -> dict:
    """Amplitude ratio and phase-lag difference (deg, in (-180, 180]) to the largest probe."""
    out = {}
    for p, z in zip(tm.probes, tm.probe_phasors[i]):
        lag = -math.degrees(math.atan2(z.imag, z.real))
        lag = lag - 360.0 if lag > 180.0 else lag + 360.0 if lag <= -180.0 else lag
        out[p] = {"amplitude_ratio": float(abs(z)), "phase_lag_diff_deg": 0.0 if abs(lag) < 5e-13 else lag}
    return out


@command(
    "eig",
    group="model",
    help="thermal (hot-spot) eigenvalues at given speeds: spiral period, direction, growth, probe pattern",
    description="Thermal eigenvalues lambda = alpha + i nu of the hot-spot modes at given speeds "
    "and heat ratio: growth rate alpha, spiral rate omega = nu - W (> 0 forward), spiral "
    "period 2 pi / |omega|, and the pattern the mode shows at the probes (1x amplitude ratio "
    "and phase-lag difference relative to the probe with the largest response).",
    arguments=_eig_args,
)
def cmd_model_eig(args) -> int:
    system = _load(args)
    names = _check_hotspots(system, args.hotspots)
    rated = _rated_rpm(system)
    if args.speeds is None:
        if rated is None:
            raise CliError(f"machine {system.name!r} has no rated speed; give --speeds (rpm)")
        rpm = np.array([rated])
    else:
        rpm = np.asarray(args.speeds, float)
    if np.any(rpm <= 0):
        raise CliError(f"--speeds: speed {rpm[rpm <= 0][0]:g} rpm must be > 0 for thermal eigenvalues")
    warnings = _extrapolation_warnings(system, rpm, "eig speeds:")
    for w in warnings:
        warn(w)
    results = []
    methods = []
    with Progress(f"{PROG} model eig {system.name}") as prog:
        for i, r in enumerate(rpm):
            W = r * RPM
            inputs = model.shared_heat_ratio(system, W, args.mechanism, _h_at(args, r), args.q, names)
            method = "reduced" if args.method == "auto" else args.method
            try:
                tm = model.thermal_modes(system, W, inputs, method=method)
            except model.SolverError as err:
                if args.method != "auto":
                    raise
                msg = f"{r:g} rpm: reduced solver failed ({err}); used the dense solver"
                warn(msg)
                warnings.append(msg)
                method = "dense"
                tm = model.thermal_modes(system, W, inputs, method=method)
            results.append(tm)
            methods.append(method)
            prog(i + 1, len(rpm))
    if args.json:
        res = []
        for tm, method in zip(results, methods):
            d = tm.to_dict()
            d["method"] = method
            d["h"] = _h_at(args, tm.speed_rad_s / RPM)
            for i, m in enumerate(d["modes"]):
                m["period_min"] = None if m["period_s"] is None else m["period_s"] / 60.0
                if m["direction"] == "none":
                    m["direction"] = None  # no rotation (e.g. h = 0)
                m["probe_pattern"] = _probe_pattern(tm, i)
            res.append(d)
        emit_json(
            "spiralwatch.model.eig/1",
            {
                "machine": system.name,
                "source": str(system.source),
                "rated_speed_rpm": rated,
                "mechanism": args.mechanism,
                "heat_ratio": MECHANISM_LABELS[args.mechanism],
                "h": args.h,
                "h_at_rpm": args.h_at,
                "q_per_s": args.q,
                "method": args.method,
                "hotspots": names,
                "results": res,
                "warnings": warnings,
            },
        )
        return 0
    out = [
        f"{system.name}: thermal modes, {args.mechanism} heat input, h = {MECHANISM_LABELS[args.mechanism]} = "
        f"{args.h:g}" + ("" if args.h_at is None else f" at {args.h_at:g} rpm (p, q fixed)")
        + f", q = {args.q:g} 1/s, hot spots {', '.join(names)} ({'/'.join(sorted(set(methods)))} solver)",
        "alpha > 0: growing spiral; omega = nu - W > 0: forward (phase lag decreasing with time)",
    ]
    for tm in results:
        r = tm.speed_rad_s / RPM
        out.append("")
        out.append(f"{r:g} rpm (W = {tm.speed_rad_s:.6g} rad/s)" + ("" if args.h_at is None else f", h = {_h_at(args, r):.4g}")
                   + ("  <- rated" if rated and abs(r - rated) < 1e-9 else ""))
        rows = []
        for i in range(len(tm.eigenvalues)):
            per = tm.period_s[i] / 60.0
            rows.append([i, f"{tm.alpha_per_s[i]:+.4e}", f"{tm.omega_rad_s[i]:+.4e}",
                         f"{per:.4g}" if math.isfinite(per) else "inf",
                         tm.direction[i],
                         "growing" if tm.alpha_per_s[i] > 0 else "decaying"])
        out.append(_table(["mode", "alpha (1/s)", "omega (rad/s)", "period (min)", "direction", "trend"], rows,
                          "rrrrll"))
        if tm.probes:
            pats = [_probe_pattern(tm, i) for i in range(len(tm.eigenvalues))]
            out.append("  probe pattern: 1x amplitude ratio and phase-lag difference (deg) to the largest probe")
            headers = ["probe"]
            for i in range(len(pats)):
                headers += [f"mode {i} ratio", "lag diff"]
            rows = []
            for p in tm.probes:
                row = [p]
                for i in range(len(pats)):
                    row += [f"{pats[i][p]['amplitude_ratio']:.3f}", f"{pats[i][p]['phase_lag_diff_deg']:+.1f}"]
                rows.append(row)
            out.append(_table(headers, rows, "l" + "r" * (2 * len(pats))))
    print("\n".join(out))
    return 0


