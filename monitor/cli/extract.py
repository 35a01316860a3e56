"""``spiralwatch extract RAW -o vectors.mcap|csv``: raw probe waveforms and a keyphasor to 1x vectors.

Reads a raw recording (WAV, TDMS, CSV or MCAP ``/vibration/raw``; docs/data-contract.md),
finds the keyphasor events, order-tracks every probe (monitor.extract) and writes the 1x
data contract (``/vibration/1x``; CSV long layout), so replay, diagnose and report read it.
MCAP output also carries 2x, gap and quality flags on ``/vibration/extract``.
"""

from __future__ import annotations

import tempfile
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from monitor.cli import CliError, add_json_option, command, emit_json, warn

TOPIC_EXTRACT = "/vibration/extract"
EXTRACT_SCHEMA_NAME = "spiralwatch.ExtractVector"
EXTRACT_SCHEMA = {
    "title": EXTRACT_SCHEMA_NAME,
    "description": "What spiralwatch extract computed besides the 1x vector of the same probe and time "
                   "(/vibration/1x): 2x vector, DC gap, revolutions averaged and quality flags.",
    "type": "object",
    "properties": {
        "version": {"type": "integer", "const": 1},
        "t_s": {"type": "number", "description": "block middle, s since the epoch (= the 1x sample's t_s)"},
        "probe": {"type": "string", "minLength": 1},
        "t_start_s": {"type": "number", "description": "first keyphasor event of the block"},
        "t_end_s": {"type": "number", "description": "last keyphasor event of the block"},
        "revs": {"type": "integer", "minimum": 1},
        "amplitude_2x_um_pp": {"type": "number", "minimum": 0},
        "phase_2x_lag_deg": {"type": "number", "minimum": 0, "exclusiveMaximum": 360,
                             "description": "2x phase lag, degrees of the 2x cycle"},
        "gap": {"type": "number", "description": "mean of the raw signal (DC gap voltage)"},
        "gap_unit": {"type": "string"},
        "flags": {"type": "array", "items": {"type": "string",
                                             "enum": ["clipped", "no_signal", "speed_out_of_range", "sample_rate_low"]}},
    },
    "required": ["version", "t_s", "probe", "revs", "amplitude_2x_um_pp", "phase_2x_lag_deg", "gap", "flags"],
    "additionalProperties": True,
}


def _args(p):
    p.add_argument("raw", metavar="RAW", type=Path, help="raw waveforms: .wav, .flac, .tdms, .csv or .mcap")
    p.add_argument("-o", "--output", metavar="OUT", type=Path, required=True, help="vectors to write: .mcap or .csv")
    p.add_argument("--channels", metavar="MAP.toml", type=Path,
                   help="channel map (default: RAW's NAME.channels.toml when it exists)")
    p.add_argument("--keyphasor", metavar="CH", help="keyphasor channel (name or 0-based index)")
    p.add_argument("--probes", metavar="A,B", help="probe channels to extract (default: the map's, else all others)")
    p.add_argument("--sensitivity", metavar="MV_PER_UM", type=float,
                   help="probe sensitivity in mV/um for V or mV channels that have none (200 mV/mil = 7.87)")
    p.add_argument("--per-revs", metavar="N", type=int, default=1, help="revolutions per vector (default 1)")
    p.add_argument("--points-per-rev", metavar="N", type=int,
                   help="resampling points per revolution (default: the power of two >= the samples in it)")
    p.add_argument("--polarity", choices=("auto", "rising", "falling"), default="auto",
                   help="leading edge of the keyphasor pulse (default auto: the pulse is the shorter state)")
    p.add_argument("--speed-range", metavar="LOW:HIGH", help="rpm; vectors outside are flagged speed_out_of_range")
    p.add_argument("--min-samples-per-rev", metavar="M", type=int, default=32,
                   help="fewer raw samples per turn flag sample_rate_low (default 32)")
    p.add_argument("--machine", metavar="M", help="machine name or file: probe positions and angles for the metadata")
    add_slow_roll_options(p)
    add_json_option(p)


def add_slow_roll_options(p) -> None:
    """``--slow-roll`` and ``--slow-roll-rpm`` (extract, replay, report, daemon)."""
    p.add_argument("--slow-roll", metavar="NAME=AMP@PHASE,...",
                   help="subtract these slow-roll vectors (um pp at degrees lag) from every vector of the probe")
    p.add_argument("--slow-roll-rpm", metavar="LOW:HIGH",
                   help="measure the slow-roll vectors (mean of the good vectors in this speed window) and subtract them")


def slow_roll_from_args(args):
    """The ``slow_roll`` argument of ``monitor.extract.slowroll.apply_slow_roll`` (None: no option given)."""
    from monitor.extract.slowroll import slow_roll_spec

    return slow_roll_spec(getattr(args, "slow_roll", None), getattr(args, "slow_roll_rpm", None))


@contextmanager
def slow_roll_recording(path, spec):
    """``(path, {})``, or with a slow roll (``slow_roll_from_args``) a temporary MCAP copy of the
    recording with it subtracted (``apply_slow_roll``), named like ``path`` so that reports and
    outputs keep the name, and the vectors used (also in ``extra.slow_roll`` of its metadata).
    A notice names them on stderr."""
    if spec is None:
        yield path, {}
        return
    from monitor.extract.slowroll import apply_slow_roll
    from monitor.io.csvfile import read_any
    from monitor.io.mcapfile import write_mcap

    rec = apply_slow_roll(read_any(path), spec)
    used = rec.metadata.extra["slow_roll"]
    warn("slow roll subtracted: " + "; ".join(f"{k} {v['amplitude_um_pp']:.3g} um pp at {v['phase_lag_deg']:.1f} deg "
                                               f"({v['source']})" for k, v in used.items()))
    with tempfile.TemporaryDirectory(prefix="spiralwatch-slowroll-") as d:
        out = Path(d) / (Path(path).stem + ".mcap")
        write_mcap(out, rec.samples, events=rec.events, metadata=rec.metadata, truth=rec.truth)
        yield out, used


def _metadata(raw, args, machine_probes, diag):
    from monitor.io.records import Metadata, ProbeInfo

    probes = []
    for c in raw.channels[1:]:
        mp = machine_probes.get(c.name)
        if mp is not None:
            probes.append(mp)
        else:
            probes.append(ProbeInfo(c.name, None, c.angle_deg, "relative", None))
    extra = {"extract": {**diag, "input": str(args.raw), "keyphasor": raw.channels[0].name}}
    return Metadata(machine=args.machine_name or raw.machine, probes=tuple(probes), start_time=raw.start_time_s,
                    source=f"spiralwatch extract {args.raw.name}", description="1x vectors extracted from raw waveforms",
                    extra=extra)


@command(
    "extract",
    help="extract 1x vectors from raw probe waveforms and a keyphasor",
    description="Find the keyphasor events (threshold with hysteresis), order-track every probe "
    "(resample each revolution at equal angles, DFT bins 1 and 2), and write the 1x vectors "
    "(amplitude um pp, phase lag from the keyphasor to the positive peak) per revolution or per N "
    "revolutions, with quality flags, as MCAP or CSV (docs/extract.md).",
    arguments=_args,
)
def cmd_extract(args) -> int:
    from monitor.extract import ExtractError, ProbeSignal, extract, flag_names
    from monitor.extract.slowroll import apply_slow_roll, parse_rpm_range
    from monitor.io.raw import apply_channel_map, load_channel_map, read_raw, sidecar_map
    from monitor.io.records import Recording, Sample

    out = args.output
    if out.suffix.lower() not in (".mcap", ".csv"):
        raise CliError(f"-o {str(out)!r}: the file name must end in .mcap or .csv")
    if out.resolve() == args.raw.resolve():
        raise CliError(f"-o {str(out)!r} is the input file")
    if args.per_revs < 1:
        raise CliError(f"--per-revs {args.per_revs} must be >= 1")
    if args.sensitivity is not None and not args.sensitivity > 0:
        raise CliError(f"--sensitivity {args.sensitivity:g} mV/um must be > 0")
    spec = slow_roll_from_args(args)  # errors before the long part
    map_path = args.channels
    if map_path is None and sidecar_map(args.raw).is_file():
        map_path = sidecar_map(args.raw)
    cmap = load_channel_map(map_path) if map_path is not None else None
    raw = read_raw(args.raw, cmap)
    if args.sensitivity is not None:
        from dataclasses import replace

        scale = {"v": 1e3 / args.sensitivity, "mv": 1.0 / args.sensitivity}
        raw = replace(raw, channels=tuple(
            replace(c, um_per_unit=scale[c.unit.lower()]) if c.um_per_unit is None and c.unit.lower() in scale else c
            for c in raw.channels))
    probes = [s.strip() for s in args.probes.split(",") if s.strip()] if args.probes else None
    raw = apply_channel_map(raw, cmap, keyphasor=args.keyphasor, probes=probes)
    machine_probes, args.machine_name = {}, None
    if args.machine:
        import model

        system = model.load_machine(args.machine)
        args.machine_name = system.name
        from monitor.io.records import ProbeInfo

        for c in raw.channels[1:]:
            try:
                sp = system.probe(c.name)
            except (KeyError, ValueError):
                continue
            machine_probes[c.name] = ProbeInfo(c.name, float(sp.z) if np.isfinite(sp.z) else None,
                                               float(sp.angle_deg), sp.kind, None)
    kp = raw.channels[0]
    signals = [ProbeSignal(name=c.name, data=c.data, um_per_unit=c.um_per_unit, unit=c.unit, full_scale=c.full_scale)
               for c in raw.channels[1:]]
    speed_range = parse_rpm_range(args.speed_range, "--speed-range") if args.speed_range else (None, None)
    try:
        ex = extract(signals, kp.data, raw.sample_rate_hz, t0_s=raw.start_time_s, per_revs=args.per_revs,
                     points_per_rev=args.points_per_rev, speed_range_rpm=speed_range,
                     min_samples_per_rev=args.min_samples_per_rev, polarity=args.polarity, keyphasor_name=kp.name)
    except ExtractError as err:
        raise CliError(f"{args.raw}: {err}") from err
    import pandas as pd

    from monitor.io.records import SAMPLE_COLUMNS

    warnings = []
    P, n = len(ex.probes), ex.n
    df = pd.DataFrame({
        "t_s": np.tile(ex.t_s, P), "probe": np.repeat([p.probe for p in ex.probes], n),
        "amplitude_um_pp": np.concatenate([p.amplitude_um_pp for p in ex.probes]),
        "phase_lag_deg": np.concatenate([p.phase_lag_deg for p in ex.probes]),
        "speed_rpm": np.tile(ex.speed_rpm, P), "quality": np.concatenate([p.quality for p in ex.probes]).astype(str),
        "block_idx": np.tile(np.arange(n), P), "probe_idx": np.repeat(np.arange(P), n)})
    df = df.sort_values(["t_s", "probe_idx"], kind="stable").reset_index(drop=True)
    rec = Recording(samples=df, metadata=_metadata(raw, args, machine_probes, ex.diagnostics))
    if isinstance(spec, dict):
        unknown = sorted(set(spec) - {p.probe for p in ex.probes})
        if unknown:
            raise CliError(f"--slow-roll: probe(s) {unknown} not extracted (probes: {[p.probe for p in ex.probes]})")
    if spec is not None and n:
        rec = apply_slow_roll(rec, spec)
        missing = [p.probe for p in ex.probes if p.probe not in rec.metadata.extra["slow_roll"]]
        if missing and not isinstance(spec, dict):
            warnings.append(f"no slow-roll vector for {missing}: fewer than 3 good vectors at "
                            f"{spec[0]:g}-{spec[1]:g} rpm")
    slow = rec.metadata.extra.get("slow_roll", {})
    for p in ex.probes:
        fl = Counter(f for m in p.flags for f in flag_names(m))
        if n and fl.get("no_signal", 0) == n:
            warnings.append(f"probe {p.probe!r}: the channel is flat (no signal) in every revolution")
        elif n and int(np.sum(p.flags != 0)) == n:
            warnings.append(f"probe {p.probe!r}: every vector is flagged ({', '.join(sorted(fl))})")
    if n == 0:
        warnings.append(f"no complete block of {args.per_revs} revolution(s) between keyphasor gaps: no vectors")
    for w in warnings:
        warn(w)
    df = rec.samples
    if out.suffix.lower() == ".mcap":
        from monitor.io.atomic import atomic_path
        from monitor.io.mcapfile import McapSink

        with atomic_path(out) as tmp:
            with McapSink(tmp, rec.metadata, flush_interval_s=None) as sink:
                sink.register(TOPIC_EXTRACT, EXTRACT_SCHEMA_NAME, EXTRACT_SCHEMA)
                for row in df.itertuples(index=False):
                    sink.write_sample(Sample(float(row.t_s), row.probe, float(row.amplitude_um_pp),
                                             float(row.phase_lag_deg) % 360.0, float(row.speed_rpm), row.quality))
                    p, k = ex.probes[row.probe_idx], row.block_idx
                    sink.write(TOPIC_EXTRACT, EXTRACT_SCHEMA_NAME, {
                        "version": 1, "t_s": float(ex.t_s[k]), "probe": p.probe, "t_start_s": float(ex.t_start_s[k]),
                        "t_end_s": float(ex.t_end_s[k]), "revs": ex.revs,
                        "amplitude_2x_um_pp": float(p.amplitude_2x_um_pp[k]),
                        "phase_2x_lag_deg": float(p.phase_2x_lag_deg[k]) % 360.0, "gap": float(p.gap[k]),
                        "gap_unit": p.unit, "flags": list(flag_names(p.flags[k]))}, float(ex.t_s[k]))
    else:
        from monitor.io.csvfile import write_csv

        write_csv(out, Recording(samples=df[list(SAMPLE_COLUMNS)], metadata=rec.metadata), layout="long")
    per_probe = []
    for p in ex.probes:
        fl = Counter(f for m in p.flags for f in flag_names(m))
        good = p.flags == 0
        per_probe.append({"probe": p.probe, "vectors": ex.n, "good": int(good.sum()), "flags": dict(fl),
                          "amplitude_um_pp_median": float(np.median(p.amplitude_um_pp[good])) if good.any() else None,
                          "amplitude_2x_um_pp_median": float(np.median(p.amplitude_2x_um_pp[good])) if good.any() else None,
                          "gap_mean": float(np.mean(p.gap)) if ex.n else None, "gap_unit": p.unit})
    d = ex.diagnostics
    spd_rng = [float(ex.speed_rpm.min()), float(ex.speed_rpm.max())] if ex.n else None
    if args.json:
        emit_json("spiralwatch.extract/1", {
            "input": str(args.raw), "output": str(out), "channel_map": None if map_path is None else str(map_path),
            "sample_rate_hz": raw.sample_rate_hz, "duration_s": raw.duration_s, "start_time_s": raw.start_time_s,
            "keyphasor": {"channel": kp.name, "events": d["keyphasor_events"], "polarity": d["keyphasor_polarity"],
                          "thresholds": d["keyphasor_thresholds"], "extra_edges": d["keyphasor_extra_edges"],
                          "short_pulses": d["keyphasor_short_pulses"]},
            "revolutions": d["revolutions"], "revolutions_invalid": d["revolutions_invalid"],
            "invalid_span_s": d["invalid_span_s"], "revolutions_left_over": d["revolutions_left_over"],
            "per_revs": ex.revs, "vectors": ex.n, "speed_rpm": spd_rng, "probes": per_probe,
            "slow_roll": slow, "warnings": warnings,
        })
        return 0
    lines = [f"{args.raw}: {len(ex.probes)} probe(s), {raw.duration_s:.3g} s at {raw.sample_rate_hz:g} Hz; keyphasor "
             f"{kp.name!r}: {d['keyphasor_events']} events ({d['keyphasor_polarity']} edge), "
             f"{d['revolutions_invalid']} revolution(s) invalid (missed pulses), {d['keyphasor_extra_edges']} extra edge(s)",
             f"  {ex.n} vector(s) per probe of {ex.revs} revolution(s)"
             + (f", {spd_rng[0]:.0f}-{spd_rng[1]:.0f} rpm" if spd_rng else "")]
    for q in per_probe:
        fl = ", ".join(f"{k} {v}" for k, v in sorted(q["flags"].items())) or "none"
        amp_txt = "-" if q["amplitude_um_pp_median"] is None else f"{q['amplitude_um_pp_median']:.3g}"
        lines.append(f"  {q['probe']:>12}: {q['good']}/{q['vectors']} good, median 1x {amp_txt} um pp; flags: {fl}")
    for name, sr in slow.items():
        lines.append(f"  slow roll {name}: {sr['amplitude_um_pp']:.3g} um pp at {sr['phase_lag_deg']:.1f} deg "
                     f"({sr['source']}) subtracted")
    lines.append(f"  wrote {out}")
    print("\n".join(lines))
    return 0
