"""Replay a recorded test-stand log through the tracker and the diagnosis, as if live.

Source: an MCAP or CSV recording. Sinks: an MCAP file with the input plus estimates,
detection state changes, alarms and the diagnosis (each on its own topic with a JSON
schema), a rerun ``.rrd`` recording with a blueprint, and a text summary.

The tracker (:class:`monitor.tracking.tracker.SpiralTracker`) sees the samples one by one in
time order with the machine events interleaved; estimates are logged once per
``estimate_every_s`` of recording time and at every state change.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monitor.io.csvfile import read_any
from monitor.io.mcapfile import McapSink
from monitor.io.records import TOPIC_TRUTH, Metadata, Recording, Sample
from monitor.sinks.mcap import ResultLog
from monitor.tracking.tracker import SpiralTracker, TrackerConfig
from spiralwatch_errors import SpiralwatchError


@dataclass(frozen=True, eq=False)
class ReplayResult:
    """What a replay found: final estimate, state changes, alarms, diagnosis, outputs."""

    recording: str
    machine: str
    n_samples: int
    rejected: dict
    states: tuple
    alarms: tuple
    final: object  # SpiralEstimate or None
    segments: tuple
    diagnosis: object = None  # monitor.diagnosis.diagnosis.Diagnosis or None
    diagnosis_error: str = ""
    outputs: dict = field(default_factory=dict)
    seconds: float = 0.0
    estimates: tuple = ()  # the logged estimates (one per estimate_every_s and per state change)
    read_rejected: dict = field(default_factory=dict)  # reason -> rows/messages rejected while reading
    read_examples: dict = field(default_factory=dict)  # reason -> first locations ("row 17", "message 3")

    def to_dict(self) -> dict:
        return {
            "recording": self.recording, "machine": self.machine, "n_samples": self.n_samples,
            "rejected": dict(self.rejected), "states": list(self.states),
            "alarms": [a.to_dict() for a in self.alarms],
            "final": self.final.to_dict() if self.final is not None else None,
            "segments": [s.to_dict() for s in self.segments],
            "diagnosis": self.diagnosis.to_dict() if self.diagnosis is not None else None,
            "diagnosis_error": self.diagnosis_error or None,
            "outputs": {k: str(v) for k, v in self.outputs.items()}, "seconds": self.seconds,
            "read_rejected": dict(self.read_rejected), "read_examples": {k: list(v) for k, v in self.read_examples.items()},
        }

    def to_frame(self):
        """The logged estimates as a pandas DataFrame, one row per estimate and probe
        (columns: :func:`monitor.sinks.frames.estimates_frame`)."""
        from monitor.sinks.frames import estimates_frame

        return estimates_frame(self.estimates)


def _events_and_samples(rec: Recording):
    """Samples (time order) and events merged into one stream of (t, kind, obj)."""
    df = rec.samples
    t = df["t_s"].to_numpy(float)
    probe = df["probe"].to_numpy(object)
    amp = df["amplitude_um_pp"].to_numpy(float)
    lag = df["phase_lag_deg"].to_numpy(float)
    spd = df["speed_rpm"].to_numpy(float)
    qual = df["quality"].to_numpy(object) if "quality" in df else np.full(len(df), "good", object)
    events = sorted(rec.events, key=lambda e: e.t)
    k = 0
    for i in range(len(df)):
        while k < len(events) and events[k].t <= t[i]:
            yield events[k].t, "event", events[k]
            k += 1
        yield t[i], "sample", Sample(float(t[i]), str(probe[i]), float(amp[i]), float(lag[i]), float(spd[i]),
                                     str(qual[i]))
    for e in events[k:]:
        yield e.t, "event", e


class _Pacer:
    """Sleeps so that recording time ``t`` is reached at wall time (t - t0) / pace; while
    it waits it calls ``idle`` every ``tick`` seconds (a live viewer gets its data)."""

    def __init__(self, pace, idle=None, tick=0.2):
        self.pace, self.idle, self.tick = pace, idle, tick
        self.wall0 = time.monotonic()
        self.t0 = None

    def wait(self, t: float) -> None:
        if not self.pace:
            return
        self.t0 = t if self.t0 is None else self.t0
        while True:
            delay = (t - self.t0) / self.pace - (time.monotonic() - self.wall0)
            if delay <= 0:
                return
            if self.idle is not None:
                self.idle()
            time.sleep(min(delay, self.tick))


def replay(
    recording,
    *,
    machine=None,
    out_dir=None,
    pace=None,
    config: TrackerConfig | None = None,
    estimate_every_s: float = 60.0,
    rrd: bool = True,
    diagnose=True,
    progress=None,
    viewer_url: str | None = None,
    spawn: bool = False,
    on_alarm=None,
    orientation: str = "bently",
    slow_roll=None,
) -> ReplayResult:
    """Run tracker and diagnosis over ``recording`` as if live.

    Parameters
    ----------
    recording : str or Path
        MCAP or CSV recording.
    machine : str, optional
        Machine name or file for the diagnosis; default: the recording's metadata.
    out_dir : str or Path, optional
        Where ``<stem>.replay.mcap`` and ``<stem>.rrd`` go (created); None: no files.
    pace : float, optional
        Replay at ``pace`` times real time (sleeping between samples); None: as fast as
        possible.
    progress : callable(done, total), optional
    viewer_url : str, optional
        Stream to a rerun viewer (``rerun+http://HOST:PORT/proxy``) while replaying.
    spawn : bool
        Start a local rerun viewer and stream to it.
    on_alarm : callable(Alarm), optional
        Called with each alarm when the tracker raises it.
    orientation : {"bently", "fixed"}
        Polar orientation in rerun (:mod:`monitor.sinks.polar`).
    slow_roll : dict or (float, float), optional
        Slow-roll vectors subtracted from every sample (``monitor.extract.slowroll.apply_slow_roll``:
        probe -> SlowRoll, or a speed window in rpm to measure them in); recorded in the output
        metadata (``extra.slow_roll``).
    """
    t_start = time.perf_counter()
    path = Path(recording)
    rec = read_any(path)
    if slow_roll is not None:
        from monitor.extract.slowroll import apply_slow_roll

        rec = apply_slow_roll(rec, slow_roll)
    meta = rec.metadata or Metadata(machine=str(machine or ""))
    machine_name = str(machine or meta.machine or "")
    probes = tuple(meta.probe_names()) or tuple(dict.fromkeys(rec.samples["probe"]))
    tracker = SpiralTracker(config)
    outputs = {}
    sink = log = None
    live = bool(viewer_url or spawn)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        outputs["mcap"] = out / f"{path.stem}.replay.mcap"
        sink = McapSink(outputs["mcap"], meta, flush_interval_s=None)
        results = ResultLog(sink)
        if rrd:
            outputs["rrd"] = out / f"{path.stem}.rrd"
    if "rrd" in outputs or live:
        from monitor.sinks.polar import probe_angles
        from monitor.sinks.rerun import RerunLog

        log = RerunLog(outputs.get("rrd"), machine=machine_name, probes=probes, grpc_url=viewer_url, spawn=spawn,
                       probe_angles=probe_angles(meta, probes), orientation=orientation)
        if not live:
            log.samples(rec.samples)  # a file only: every sample in one batch per probe
    pending, next_flush = [], time.monotonic()

    def flush():  # live: what has been replayed so far reaches the viewer
        nonlocal next_flush
        if log is not None and live:
            log.estimates(pending)
            pending.clear()
            log.flush()
        next_flush = time.monotonic() + 0.2

    pacer = _Pacer(pace, flush if live else None)
    states, alarms, est_log = [], [], []
    last_state, next_est = "steady", -np.inf
    n = len(rec.samples)
    done = 0
    for t, kind, obj in _events_and_samples(rec):
        pacer.wait(t)
        if kind == "event":
            tracker.event(obj)
            if sink is not None:
                sink.write_event(obj)
            continue
        est = tracker.update(obj)
        done += 1
        if sink is not None:
            sink.write_sample(obj)
        if log is not None and live:
            log.sample(obj)
        for a in tracker.pop_alarms():
            alarms.append(a)
            if sink is not None:
                results.alarm(a.to_dict())
            if log is not None:
                log.alarm(a)
            if on_alarm is not None:
                on_alarm(a)
        if est is not None and (est.state != last_state or t >= next_est):
            if est.state != last_state:
                change = {"version": 1, "t": est.t, "state": est.state, "previous": last_state,
                          "direction": est.direction, "growth": est.growth}
                states.append(change)
                if sink is not None:
                    results.state(change)
                last_state = est.state
            est_log.append(est)
            pending.append(est)
            if sink is not None:
                results.estimate(est)
            next_est = t + estimate_every_s
        if live and time.monotonic() >= next_flush:
            flush()
        if progress is not None and (done % 500 == 0 or done == n):
            progress(done, n)
    final = tracker.estimate
    diag, diag_err = None, ""
    if diagnose and machine_name:
        try:
            diag, diag_err = diagnose_recording(rec, machine_name)
        except SpiralwatchError as err:  # the replay's findings stand without a diagnosis
            diag_err = str(err)
    elif diagnose:
        diag_err = ("skipped: no machine (the recording's metadata names none); give --machine NAME|FILE "
                    "to diagnose")
    t_end = float(rec.samples["t_s"].max()) if n else 0.0
    if sink is not None:
        if rec.truth is not None:
            for row in rec.truth.to_dict("records"):
                sink.write(TOPIC_TRUTH, "spiralwatch.Truth", row, float(row["t_s"]))
        if diag is not None:
            results.diagnosis(diag, t_end)
        sink.close()
    if log is not None:
        log.estimates(pending)
        log.diagnosis(diagnosis_markdown(diag, diag_err), t=t_end)
        log.close()
    counters = tracker.counters
    return ReplayResult(
        recording=str(path), machine=machine_name, n_samples=done, rejected=dict(counters.get("rejected", {})),
        states=tuple(states), alarms=tuple(alarms), final=final, segments=tracker.segments, diagnosis=diag,
        diagnosis_error=diag_err, outputs=outputs, seconds=time.perf_counter() - t_start, estimates=tuple(est_log),
        read_rejected=dict(rec.report.rejected) if rec.report is not None else {},
        read_examples=dict(rec.report.examples) if rec.report is not None else {},
    )


def diagnose_recording(rec: Recording, machine):
    """(Diagnosis or None, reason) for a whole recording on ``machine`` (name or file)."""
    import model
    from monitor.diagnosis.diagnosis import diagnose
    from monitor.diagnosis.observe import observations_from_recording

    system = model.load_machine(machine)
    obs, _, _ = observations_from_recording(rec)
    if not obs:
        return None, "no spiral found (no steady-speed piece with a significant rotating part)"
    return diagnose(system, obs), ""


def diagnosis_markdown(diag, error: str = "") -> str:
    if diag is None:
        return f"# Diagnosis\nnot available{': ' + error if error else ''}"
    d = diag.to_dict()
    lines = ["# Diagnosis", d["winner"]["summary"] if d.get("winner") else ""]
    if not d["identifiable"]:
        lines.append(f"**not identifiable from these data**: {d['reason']}")
    lines.append("\n| candidate | mechanism | probability | tests passed |\n|---|---|---|---|")
    for r in d["ranking"][:8]:
        lines.append(f"| {r['candidate']} | {r['mechanism']} | {r['probability']:.3f} | {r['tests_passed']} |")
    return "\n".join(lines)


def _fmt_time(t):
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) + " UTC"


def alarm_line(a) -> str:
    """One line for an alarm as it happens: time, kind, reason."""
    return f"  {_fmt_time(a.t)}  {a.kind:9s} {a.reason}"


def summary_text(res: ReplayResult) -> str:
    """A short plain-language summary: what was found, when, how sure."""
    out = [f"{Path(res.recording).name}: {res.n_samples} samples replayed in {res.seconds:.1f} s"
           + (f" ({sum(res.rejected.values())} rejected: {res.rejected})" if res.rejected else "")]
    if res.read_rejected:
        out.append(f"  {sum(res.read_rejected.values())} rejected while reading the file: " + "; ".join(
            f"{why} {n} ({', '.join(res.read_examples.get(why, [])[:3])})" for why, n in res.read_rejected.items()))
    confirmed = [a for a in res.alarms if a.kind == "confirmed"]
    segs = [a for a in res.alarms if a.kind == "segment"]
    if len(segs) > 6:  # a run-up or run-down: one line instead of one per speed step
        out.append(f"  {_fmt_time(segs[0].t)} .. {_fmt_time(segs[-1].t)}: {len(segs)} speed changes "
                   f"(steady-speed segments), e.g. {segs[0].reason}")
    for a in res.alarms:
        if a.kind in ("suspected", "confirmed", "cleared", "ended", "limit") or (a.kind == "segment" and len(segs) <= 6):
            out.append(alarm_line(a))
    if not confirmed:
        out.append("  no spiral confirmed")
    f = res.final
    if f is not None and f.state == "spiral confirmed":
        lo, hi = f.period_interval_s
        out.append(f"  now: {f.direction} spiral, period {f.period_s / 60:.0f} min (95 %: {lo / 60:.0f}-{hi / 60:.0f}), "
                   f"{f.growth} (alpha {f.alpha_per_s:.2e} +- {f.alpha_std:.1e} 1/s)")
        if f.forecast is not None and np.isfinite(f.forecast.t_s):
            out.append(f"  forecast: {f.forecast.probe} reaches {f.forecast.limit_um_pp:g} um pp at "
                       f"{_fmt_time(f.forecast.t_s)}")
    if res.diagnosis is not None:
        d = res.diagnosis.to_dict()
        if d["identifiable"] and d["answer"]:
            a = d["answer"]
            out.append(f"  diagnosis: {a['kind'] or a['family']}, heat input ~ shaft {a['mechanism']}, "
                       f"{a['direction']}, probability {a['probability']:.2f}")
            if d.get("winner"):
                out.append(f"  {d['winner']['summary']}")
        else:
            out.append(f"  diagnosis: not identifiable from these data ({d['reason']})")
    elif res.diagnosis_error:
        skipped = res.diagnosis_error.startswith("skipped")
        out.append(f"  diagnosis {'' if skipped else 'failed: '}{res.diagnosis_error}")
    for k, v in res.outputs.items():
        out.append(f"  wrote {k}: {v}")
    return "\n".join(out)
