"""rerun sink: polar plots, trends, speed, estimates with uncertainty bands, alarms, diagnosis.

Layout (the default blueprint sent with the recording):

* one polar view per probe, in the report's orientation (:mod:`monitor.sinks.polar`,
  Bently by default: 0 deg lag at the probe, lag drawn against rotation): every 1x
  sample up to the time cursor as a point at radius A_pp (um peak-to-peak) and plot
  angle theta, amplitude rings labelled in um pp, phase-lag labels every 90 deg; at the
  cursor the estimated centre, the fitted spiral c + b exp(lambda (t - t0)) from the
  regime's onset to now and the predicted spiral half a period ahead (spiral confirmed);
  rerun's 2-D views are y-down, so a point is logged at (Re w, -Im w);
* trends: amplitude (um pp), phase lag (deg) per probe, shaft speed (rpm), over the whole
  recording (rerun's default time axis shows only the minute before the cursor);
* points and lines are sized in UI points, so they look the same at any zoom and amplitude;
  ring labels are stacked on the diagonal nearest straight down, where they cannot overlap;
* estimates: spiral period (min, only while a spiral is confirmed: the period of an
  unconfirmed rate is days long and flattens the plot), spiral rate omega (rad/s) and
  growth alpha (1/s), each with a +-2 sigma band;
* alarms and state changes as a text log; the diagnosis ranking as a text document.

Samples go in columns (millions of rows per second, ~22k row by row): all at once with
:meth:`RerunLog.samples` for a file, or buffered by :meth:`RerunLog.sample` and sent by
:meth:`RerunLog.flush` while streaming to a viewer.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from monitor.sinks.polar import check_orientation, lag_direction, plot_vector, ring_radii
from monitor.sinks.topics import alarm_text, period_min

TIMELINE = "time"
_LEVEL = {"confirmed": rr.TextLogLevel.WARN, "limit": rr.TextLogLevel.ERROR, "step": rr.TextLogLevel.WARN,
          "probe": rr.TextLogLevel.WARN}
_RING_COLOUR = [150, 150, 150]
# Sizes in UI points (negative radii in rerun): the same on screen at any zoom and any
# amplitude, so samples stay visible on a 200 um pp ring and rings stay hairlines.
_UI_SAMPLE, _UI_CENTRE, _UI_RING, _UI_SPOKE, _UI_CURVE = -2.0, -4.0, -0.6, -0.4, -1.2
_SAMPLE_COLOUR = [60, 110, 200]
_FIT_COLOUR = [200, 0, 0]
_PREDICT_COLOUR = [240, 150, 30]
_CENTRE_COLOUR = [230, 120, 0]
_SERIES = (("spiral_rate", "omega", [200, 40, 40]), ("spiral_rate", "omega_lo", [230, 150, 150]),
           ("spiral_rate", "omega_hi", [230, 150, 150]), ("growth", "alpha", [40, 40, 200]),
           ("growth", "alpha_lo", [150, 150, 230]), ("growth", "alpha_hi", [150, 150, 230]))


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def _xy(w):
    """rerun 2-D positions (y down) of plotted vectors w (y up)."""
    w = np.asarray(w, complex)
    return np.c_[w.real, -w.imag]


def _timestamps(t):
    return [rr.TimeColumn(TIMELINE, timestamp=np.asarray(t, float))]


class RerunLog:
    """Write a replay or a live stream to rerun: an ``.rrd`` file, a gRPC viewer, or both.

    Parameters
    ----------
    path : str or Path, optional
        ``.rrd`` file to save.
    machine : str
    probes : sequence of str
    probe_angles : dict, optional
        {probe: angle in deg from +x toward +y}; 0 for a probe not given.
    orientation : {"bently", "fixed"}
        Polar orientation (:mod:`monitor.sinks.polar`).
    grpc_url : str, optional
        ``rerun+http://HOST:PORT/proxy`` of a running viewer or ``rerun --serve``/``--save`` sink.
    spawn : bool
        Start a local viewer (``rerun`` on ``spawn_port``) and stream to it.
    application_id, recording_id : str, optional
        rerun's names for the application and this recording (the daemon: one recording
        per machine, named after it).
    """

    def __init__(self, path=None, *, machine: str, probes, probe_angles=None, orientation: str = "bently",
                 grpc_url: str | None = None, spawn: bool = False, spawn_port: int = 9876,
                 application_id: str = "spiralwatch", recording_id=None):
        self.probes = tuple(probes)
        self.orientation = check_orientation(orientation)
        self.angles = {p: float((probe_angles or {}).get(p, 0.0)) for p in self.probes}
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        if spawn:
            from rerun.sinks import spawn as spawn_viewer

            spawn_viewer(port=spawn_port, connect=False, recording=self.rec)
            grpc_url = f"rerun+http://127.0.0.1:{spawn_port}/proxy"
        sinks = ([rr.FileSink(str(path))] if path is not None else []) + ([rr.GrpcSink(grpc_url)] if grpc_url else [])
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=self.blueprint())
        self._buf: dict[str, list] = {}
        self._ring_max: dict[str, float] = {}
        self._fit_shown: set = set()
        self._speed_t = -math.inf
        self.rec.log("/info", rr.TextDocument(
            f"# {machine}\nprobes: {', '.join(self.probes)}\n\npolar plots: {self._orientation_text()}",
            media_type=rr.MediaType.MARKDOWN), static=True)
        for group, name, color in _SERIES:
            self.rec.log(f"/estimate/{group}/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)
        self.rec.log("/estimate/period/period_min", rr.SeriesPoints(colors=[[40, 140, 40]], names=["period_min"],
                                                                    marker_sizes=[2.0]), static=True)
        self.rec.log("/speed/rpm", rr.SeriesLines(colors=[[90, 90, 90]], names=["speed (rpm)"]), static=True)

    def _orientation_text(self) -> str:
        if self.orientation == "fixed":
            return "0 deg lag on +x, lag clockwise (fixed orientation); radius = amplitude, um pp"
        return ("Bently convention: 0 deg lag at the probe's angle, lag drawn against rotation "
                f"(probe angles {', '.join(f'{p} {a:g} deg' for p, a in self.angles.items())}); "
                "radius = amplitude, um pp")

    def blueprint(self):
        everything = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                          end=rrb.TimeRangeBoundary.cursor_relative())
        polars = [rrb.Spatial2DView(origin=f"/polar/{_part(p)}", name=f"polar {p} (um pp)",
                                    overrides={f"/polar/{_part(p)}/samples": everything})
                  for p in self.probes]
        whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                       end=rrb.TimeRangeBoundary.infinite()))

        def trend(origin, name):  # the whole recording (rerun's default shows the last minute)
            return rrb.TimeSeriesView(origin=origin, name=name, axis_x=whole)

        trends = rrb.Vertical(
            trend("/trend/amplitude", "1x amplitude (um pp)"),
            trend("/trend/phase_lag", "phase lag (deg)"),
            trend("/speed", "speed (rpm)"),
            trend("/estimate/period", "spiral period (min), while confirmed"),
            trend("/estimate/spiral_rate", "spiral rate omega (rad/s), +-2 sigma"),
            trend("/estimate/growth", "growth alpha (1/s), +-2 sigma"),
        )
        texts = rrb.Vertical(rrb.TextLogView(origin="/alarms", name="alarms and state changes"),
                             rrb.TextDocumentView(origin="/diagnosis", name="diagnosis"),
                             rrb.TextDocumentView(origin="/info", name="machine"))
        return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*polars, name="polar plots"), trends, texts,
                                            column_shares=[2, 2, 1]), collapse_panels=True)

    # ------------------------------------------------------------------ polar frame

    def _frame(self, probe: str, r_max: float) -> None:
        """Amplitude rings (um pp) and phase-lag labels of a probe's polar view, static,
        redrawn when the data outgrow them."""
        if not r_max > self._ring_max.get(probe, 0.0):
            return
        radii = ring_radii(r_max)
        outer = float(radii[-1])
        self._ring_max[probe] = outer
        p, ang = _part(probe), self.angles.get(probe, 0.0)
        th = np.exp(1j * np.linspace(0.0, 2 * np.pi, 181))
        self.rec.log(f"/polar/{p}/rings", rr.LineStrips2D([_xy(r * th) for r in radii], colors=[_RING_COLOUR],
                                                          radii=[_UI_RING]), static=True)
        lags = np.arange(0, 360, 30)
        u = lag_direction(lags, ang, self.orientation)
        self.rec.log(f"/polar/{p}/spokes", rr.LineStrips2D([_xy([0, outer * d]) for d in u], colors=[[215, 215, 215]],
                                                           radii=[_UI_SPOKE]), static=True)
        main = lags % 90 == 0
        self.rec.log(f"/polar/{p}/lag_labels", rr.Points2D(
            _xy(1.1 * outer * u[main]), labels=[f"{int(a)}° lag" for a in lags[main]], radii=[0.0],
            show_labels=True, colors=[[90, 90, 90]]), static=True)
        diag = lag_direction(np.array([45.0, 135.0, 225.0, 315.0]), ang, self.orientation)
        lab = diag[np.argmin(diag.imag)] * radii  # between two lag labels, the one nearest straight down:
        # labels stacked vertically do not overlap, side by side they do
        self.rec.log(f"/polar/{p}/ring_labels", rr.Points2D(
            _xy(lab), labels=[f"{r:g}" for r in radii[:-1]] + [f"{radii[-1]:g} um pp"], radii=[0.0], show_labels=True,
            colors=[[120, 120, 120]]), static=True)

    # ------------------------------------------------------------------ samples

    def _send_samples(self, probe: str, t, amp, lag) -> None:
        z = 0.5 * amp * np.exp(-1j * np.deg2rad(lag))
        w = plot_vector(z, self.angles.get(probe, 0.0), self.orientation)
        ok = np.isfinite(w)
        if ok.any():
            self._frame(probe, float(np.max(np.abs(w[ok]))))
        idx = _timestamps(t)
        p = _part(probe)
        self.rec.send_columns(f"/polar/{p}/samples", indexes=idx, columns=rr.Points2D.columns(
            positions=_xy(w), radii=np.full(len(w), _UI_SAMPLE),
            colors=np.tile(_SAMPLE_COLOUR, (len(w), 1))))
        self.rec.send_columns(f"/trend/amplitude/{p}", indexes=idx, columns=rr.Scalars.columns(scalars=amp))
        self.rec.send_columns(f"/trend/phase_lag/{p}", indexes=idx, columns=rr.Scalars.columns(scalars=lag))

    def _send_speed(self, t, rpm) -> None:
        t, rpm = np.asarray(t, float), np.asarray(rpm, float)
        order = np.argsort(t, kind="stable")
        t, rpm = t[order], rpm[order]
        keep = np.r_[True, np.diff(t) > 0] & np.isfinite(rpm) & (t > self._speed_t)  # one value per time
        if keep.any():
            self.rec.send_columns("/speed/rpm", indexes=_timestamps(t[keep]),
                                  columns=rr.Scalars.columns(scalars=rpm[keep]))
            self._speed_t = float(t[keep][-1])

    def samples(self, df) -> None:
        """Log a samples DataFrame (columns t_s, probe, amplitude_um_pp, phase_lag_deg, speed_rpm)."""
        for probe, g in df.groupby("probe", sort=False):
            self._send_samples(str(probe), g["t_s"].to_numpy(float), g["amplitude_um_pp"].to_numpy(float),
                               g["phase_lag_deg"].to_numpy(float))
        if "speed_rpm" in df:
            self._send_speed(df["t_s"].to_numpy(float), df["speed_rpm"].to_numpy(float))

    def sample(self, s) -> None:
        """Buffer one Sample (sent by :meth:`flush`)."""
        self._buf.setdefault(s.probe, []).append((s.t, s.amplitude_um_pp, s.phase_lag_deg, s.speed_rpm))

    def flush(self) -> None:
        """Send the buffered samples (one column batch per probe) and the speed."""
        buf, self._buf = self._buf, {}
        speed = []
        for probe, rows in buf.items():
            a = np.asarray(rows, float)
            self._send_samples(probe, a[:, 0], a[:, 1], a[:, 2])
            speed.append(a[:, [0, 3]])
        if speed:
            s = np.concatenate(speed)
            self._send_speed(s[:, 0], s[:, 1])

    # ------------------------------------------------------------------ estimates

    def estimates(self, estimates, spirals: str = "all") -> None:
        """Log tracker estimates (SpiralEstimate values): rate and growth with +-2 sigma
        bands, the period while a spiral is confirmed, and per probe the centre, the
        fitted spiral and the predicted one (at every estimate, or with ``spirals="last"``
        at the last one only: a live view's batch)."""
        est = [e for e in estimates if e is not None]
        if not est:
            return
        t = np.array([e.t for e in est])

        def col(path, values, t=t):
            v = np.asarray(values, float)
            ok = np.isfinite(v)
            if ok.any():
                self.rec.send_columns(path, indexes=_timestamps(t[ok]), columns=rr.Scalars.columns(scalars=v[ok]))

        om = np.array([e.omega_rad_s for e in est])
        os_ = np.array([e.omega_std for e in est])
        al = np.array([e.alpha_per_s for e in est])
        as_ = np.array([e.alpha_std for e in est])
        for name, v in (("omega", om), ("omega_lo", om - 2 * os_), ("omega_hi", om + 2 * os_)):
            col(f"/estimate/spiral_rate/{name}", v)
        for name, v in (("alpha", al), ("alpha_lo", al - 2 * as_), ("alpha_hi", al + 2 * as_)):
            col(f"/estimate/growth/{name}", v)
        col("/estimate/period/period_min", [np.nan if period_min(e) is None else period_min(e) for e in est])
        for j, probe in enumerate(est[0].probes):
            if not all(e.probes == est[0].probes for e in est):
                break
            c = np.array([e.centre_um[j] for e in est])
            w = plot_vector(c, self.angles.get(probe, 0.0), self.orientation)
            ok = np.isfinite(w)
            if ok.any():
                self.rec.send_columns(f"/polar/{_part(probe)}/centre", indexes=_timestamps(t[ok]),
                                      columns=rr.Points2D.columns(positions=_xy(w[ok]),
                                                                  radii=np.full(int(ok.sum()), _UI_CENTRE)))
        for e in est if spirals == "all" else est[-1:]:
            self._spirals(e)

    def estimate(self, e) -> None:
        """Log one estimate (streaming)."""
        self.estimates([e])

    def _r(self, probe) -> float:
        return self._ring_max.get(probe, 1.0)

    def _spirals(self, e) -> None:
        """Fitted spiral (onset to now) and predicted spiral (half a period ahead) per
        probe at the estimate's time; cleared when no spiral is confirmed."""
        self.rec.set_time(TIMELINE, timestamp=e.t)
        lam = complex(e.alpha_per_s, e.omega_rad_s)
        confirmed = e.state == "spiral confirmed" and np.isfinite(lam) and e.t > e.t0
        for j, probe in enumerate(e.probes):
            p = _part(probe)
            c, b = complex(e.centre_um[j]), complex(e.b_um[j])
            if not (confirmed and np.isfinite(c) and np.isfinite(b)):
                if probe in self._fit_shown:
                    self._fit_shown.discard(probe)
                    self.rec.log(f"/polar/{p}/spiral_fit", rr.Clear(recursive=False))
                    self.rec.log(f"/polar/{p}/spiral_predicted", rr.Clear(recursive=False))
                continue
            self._fit_shown.add(probe)
            ang = self.angles.get(probe, 0.0)
            past = np.linspace(0.0, e.t - e.t0, 200)
            ahead = (e.t - e.t0) + np.linspace(0.0, 0.5 * e.period_s if np.isfinite(e.period_s) else 0.0, 100)
            width = [_UI_CURVE]
            for name, tau, colour in (("spiral_fit", past, _FIT_COLOUR), ("spiral_predicted", ahead, _PREDICT_COLOUR)):
                w = plot_vector(c + b * np.exp(lam * tau), ang, self.orientation)
                self.rec.log(f"/polar/{p}/{name}", rr.LineStrips2D([_xy(w)], colors=[colour], radii=width))

    # ------------------------------------------------------------------ text

    def alarm(self, alarm) -> None:
        """Log an Alarm (kind, state, probes, reason) as a text log line."""
        self.rec.set_time(TIMELINE, timestamp=alarm.t)
        level = _LEVEL.get(alarm.kind, rr.TextLogLevel.INFO)
        self.rec.log("/alarms", rr.TextLog(alarm_text({"kind": alarm.kind, "probes": alarm.probes, "reason": alarm.reason})
                                           + f" [state: {alarm.state}]", level=level))

    def diagnosis(self, markdown: str, t=None) -> None:
        if t is not None:
            self.rec.set_time(TIMELINE, timestamp=t)
        self.rec.log("/diagnosis", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))

    def close(self) -> None:
        self.flush()
        self.rec.flush()
        self.rec.disconnect()
