"""rerun sink: polar plots, trends, estimates with uncertainty bands, alarms, diagnosis.

Layout (the default blueprint saved with the recording):

* one polar (APHT) view per probe: every 1x sample as a point (x = Re z, y = -Im z,
  since rerun's 2-D views are y-down and a vibration polar plot is y-up), the estimated
  centre and the fitted spiral c + b exp(lambda (t - t0)) at each logged estimate;
* trends: amplitude (um pp) and phase lag (deg) per probe; spiral rate omega (rad/s)
  and period (min), growth alpha (1/s), each with a +-2 sigma band;
* alarms and state changes as a text log; the diagnosis ranking as a text document.

Samples are sent in columns (millions of rows per second); estimates are decimated to
one per ``estimate_every_s`` of recording time, plus every state change.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "time"
_LEVEL = {"spiral confirmed": rr.TextLogLevel.WARN, "rotation suspected": rr.TextLogLevel.INFO}


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


def _xy(z):
    z = np.asarray(z, complex)
    return np.c_[z.real, -z.imag]


class RerunLog:
    """Write a replay or a live stream to rerun (.rrd file and/or a gRPC viewer).

    Parameters
    ----------
    path : str or Path, optional
        ``.rrd`` file to save (with the blueprint).
    machine : str
    probes : sequence of str
    grpc_url : str, optional
        ``rerun+http://127.0.0.1:PORT/proxy`` of a running viewer or sink.
    """

    def __init__(self, path=None, *, machine: str, probes, grpc_url: str | None = None, recording_id=None):
        self.probes = tuple(probes)
        self.rec = rr.RecordingStream("spiralwatch", recording_id=recording_id)
        blueprint = self.blueprint()
        if path is not None:
            self.rec.save(str(path), default_blueprint=blueprint)
        elif grpc_url:
            self.rec.connect_grpc(grpc_url, default_blueprint=blueprint)
        self.rec.log("/info", rr.TextDocument(f"# {machine}\nprobes: {', '.join(self.probes)}",
                                              media_type=rr.MediaType.MARKDOWN), static=True)
        for name, color in (("omega", [200, 40, 40]), ("omega_lo", [230, 150, 150]), ("omega_hi", [230, 150, 150]),
                            ("alpha", [40, 40, 200]), ("alpha_lo", [150, 150, 230]), ("alpha_hi", [150, 150, 230]),
                            ("period_min", [40, 140, 40])):
            group = "spiral_rate" if name.startswith("omega") else "growth" if name.startswith("alpha") else "period"
            self.rec.log(f"/estimate/{group}/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)

    def blueprint(self):
        everything = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                          end=rrb.TimeRangeBoundary.cursor_relative())
        polars = [rrb.Spatial2DView(origin=f"/polar/{_part(p)}", name=f"polar {p}", time_ranges=[everything])
                  for p in self.probes]
        trends = rrb.Vertical(
            rrb.TimeSeriesView(origin="/trend/amplitude", name="1x amplitude (um pp)"),
            rrb.TimeSeriesView(origin="/trend/phase_lag", name="phase lag (deg)"),
            rrb.TimeSeriesView(origin="/estimate/spiral_rate", name="spiral rate omega (rad/s), +-2 sigma"),
            rrb.TimeSeriesView(origin="/estimate/period", name="spiral period (min)"),
            rrb.TimeSeriesView(origin="/estimate/growth", name="growth alpha (1/s), +-2 sigma"),
        )
        texts = rrb.Vertical(rrb.TextLogView(origin="/alarms", name="alarms and state changes"),
                             rrb.TextDocumentView(origin="/diagnosis", name="diagnosis"),
                             rrb.TextDocumentView(origin="/info", name="machine"))
        return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*polars, name="polar plots"), trends, texts,
                                            column_shares=[2, 2, 1]), collapse_panels=True)

    def samples(self, df):
        """Log a samples DataFrame (columns t_s, probe, amplitude_um_pp, phase_lag_deg)."""
        for probe, g in df.groupby("probe", sort=False):
            t = g["t_s"].to_numpy(float)
            amp = g["amplitude_um_pp"].to_numpy(float)
            lag = g["phase_lag_deg"].to_numpy(float)
            z = 0.5 * amp * np.exp(-1j * np.deg2rad(lag))
            idx = [rr.TimeColumn(TIMELINE, timestamp=t)]
            p = _part(str(probe))
            self.rec.send_columns(f"/polar/{p}/samples", indexes=idx,
                                  columns=rr.Points2D.columns(positions=_xy(z), radii=np.full(len(z), 0.4)))
            self.rec.send_columns(f"/trend/amplitude/{p}", indexes=idx, columns=rr.Scalars.columns(scalars=amp))
            self.rec.send_columns(f"/trend/phase_lag/{p}", indexes=idx, columns=rr.Scalars.columns(scalars=lag))

    def estimates(self, estimates):
        """Log tracker estimates (SpiralEstimate values), with +-2 sigma bands."""
        est = [e for e in estimates if e is not None]
        if not est:
            return
        t = np.array([e.t for e in est])
        idx = [rr.TimeColumn(TIMELINE, timestamp=t)]

        def col(path, values):
            v = np.asarray(values, float)
            ok = np.isfinite(v)
            if ok.any():
                self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, timestamp=t[ok])],
                                      columns=rr.Scalars.columns(scalars=v[ok]))

        om = np.array([e.omega_rad_s for e in est])
        os_ = np.array([e.omega_std for e in est])
        al = np.array([e.alpha_per_s for e in est])
        as_ = np.array([e.alpha_std for e in est])
        col("/estimate/spiral_rate/omega", om)
        col("/estimate/spiral_rate/omega_lo", om - 2 * os_)
        col("/estimate/spiral_rate/omega_hi", om + 2 * os_)
        col("/estimate/growth/alpha", al)
        col("/estimate/growth/alpha_lo", al - 2 * as_)
        col("/estimate/growth/alpha_hi", al + 2 * as_)
        col("/estimate/period/period_min", np.array([e.period_s for e in est]) / 60.0)
        del idx
        for e in est:
            self.rec.set_time(TIMELINE, timestamp=e.t)
            for j, probe in enumerate(e.probes):
                p = _part(probe)
                c = e.centre_um[j]
                if np.isfinite(c):
                    self.rec.log(f"/polar/{p}/centre", rr.Points2D(_xy([c]), radii=1.0, colors=[[230, 120, 0]]))
                lam = e.alpha_per_s + 1j * e.omega_rad_s
                if e.state == "spiral confirmed" and np.isfinite(lam) and np.isfinite(e.b_um[j]) and e.t > e.t0:
                    ts = np.linspace(e.t0, e.t, 200) - e.t0
                    curve = c + e.b_um[j] * np.exp(lam * ts)
                    self.rec.log(f"/polar/{p}/spiral_fit", rr.LineStrips2D([_xy(curve)], colors=[[200, 0, 0]]))

    def alarm(self, alarm):
        """Log an Alarm (kind, state, probes, reason) as a text log line."""
        self.rec.set_time(TIMELINE, timestamp=alarm.t)
        level = _LEVEL.get(alarm.state, rr.TextLogLevel.INFO)
        self.rec.log("/alarms", rr.TextLog(f"{alarm.kind}: {alarm.state} ({', '.join(alarm.probes)}): {alarm.reason}",
                                           level=level))

    def diagnosis(self, markdown: str, t=None):
        if t is not None:
            self.rec.set_time(TIMELINE, timestamp=t)
        self.rec.log("/diagnosis", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))

    def close(self):
        self.rec.flush()
        self.rec.disconnect()
