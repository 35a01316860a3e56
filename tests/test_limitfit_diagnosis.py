"""Issue 19: a spiral that levels off on a limit circle gives h0 and s_sat (with uncertainty)
through the diagnosis, in `diagnose` text and --json, and the report draws the predicted circle.

The recording is simulated here (monitor/apps/simulate.py, rational saturation law): tg450 at
3600 rpm, velocity heat input at both slip rings, h0 = 1.2 (threshold 0.966), s_sat = 20 um pp,
a small residual unbalance (0.4 um pp at SR1, so that the circle is nearly centred: a large
unbalance response deforms it, docs/limit.md), brushes in for 6 h.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

import model
from monitor.cli import main

from test_diagnosis_consistency import tg450_scenario

H0, S_SAT = 1.2, 20.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    if "tg450" not in model.available_machines():
        pytest.skip("machine tg450 not shipped")
    d = tmp_path_factory.mktemp("limit")
    (d / "lc.toml").write_text(tg450_scenario([(0, 3600)], [(40, "brushes_in"), (400, "brushes_out")], duration="9 h",
                                              seed=7, hotspots=("SR1", "SR2"), h=H0, saturation_um_pp=S_SAT,
                                              unbalance_orbit_um_pp=0.4))
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["simulate", str(d / "lc.toml"), "-o", str(d / "lc.mcap")]) == 0
    return d / "lc.mcap"


def _diagnose(rec, *extra):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["diagnose", str(rec), "--machine", "tg450", *extra]) == 0
    return buf.getvalue()


def test_limit_circle_gives_h0_and_s_sat_with_uncertainty(recording):
    d = json.loads(_diagnose(recording, "--json"))
    assert d["schema"] == "spiralwatch.diagnose/2"
    assert d["identifiable"] and d["diagnosis"]["answer"]["mechanism"] == "velocity"
    obs = d["diagnosis"]["observations"]
    assert any(o["growth"] == "limit_circle" for o in obs)  # not "decaying"
    sat = d["diagnosis"]["saturation"]
    assert sat is not None and sat["status"] == "identified" and sat["law"] == "rational"
    # tolerances: s_sat within 20 % of the simulator's truth and within 3 of its 1-sigma factors;
    # h0 within 5 % (the early growth rate is read while the spiral already starts to saturate)
    assert abs(sat["s_sat_um_pp"] / S_SAT - 1) < 0.20
    assert abs(np.log(sat["s_sat_um_pp"] / S_SAT)) < 3 * np.log(sat["s_sat_factor"])
    assert abs(sat["h0"] / H0 - 1) < 0.05
    assert 1 < sat["h0_factor"] < 1.5 and 1 < sat["s_sat_factor"] < 2
    # the predicted circle reproduces the measured one at its probe
    lc = next(o for o in obs if o["growth"] == "limit_circle")
    measured = 2 * abs(complex(*lc["b"][sat["probes"][0]]))  # b: 0-peak phasor of the rotating part
    assert abs(sat["predicted_radius_um_pp"][0] / measured - 1) < 0.02
    text = _diagnose(recording)
    assert "limit circle (rational saturation law assumed" in text and "s_sat = " in text
    assert "predicted circle radius at" in text


def test_report_draws_the_predicted_limit_circle(recording):
    from monitor.apps.report import figures
    from monitor.apps.report.report import build_report
    from monitor.sinks.polar import probe_angles

    ctx = build_report(recording, "tg450", default_whatif=False, campbell_points=0, _compute_only=True)
    assert ctx.limit_circles, "the diagnosis has a limit circle: the report must have its prediction"
    c = ctx.limit_circles[0]
    assert len(c["radius"]) >= 4 and all(r > 0 for r in c["radius"].values())
    in_piece = np.ones(ctx.t.size, bool)
    fig = figures.polar_plots(ctx.probes, ctx.t, ctx.Z, in_piece, ctx.fits, ctx.rec.events, ctx.t_ref,
                              angles=probe_angles(ctx.rec.metadata, ctx.probes), circles=ctx.limit_circles)
    drawn = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_color() == figures.LIMIT_COLOUR]
    assert len(drawn) == len(c["radius"])
    # the circle drawn has the predicted radius (um pp) about the fitted centre
    ln = drawn[0]
    xy = np.asarray(ln.get_xydata())[:-1]  # the last point closes the ring
    r = np.hypot(xy[:, 0] - xy[:, 0].mean(), xy[:, 1] - xy[:, 1].mean())
    assert np.allclose(r, r[0], rtol=1e-6) and any(abs(r[0] - v) < 1e-6 * v for v in c["radius"].values())


def test_report_states_the_limit_circle(recording, tmp_path):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["report", str(recording), "--machine", "tg450", "-o", str(tmp_path / "r.html"), "--no-whatif",
                     "--campbell-points", "4", "--json"]) == 0
    d = json.loads(buf.getvalue())
    lc = [f for f in d["findings"] if f.startswith("Limit circle:")]
    assert lc and "s_sat = " in lc[0] and "rational law assumed" in lc[0]
    html = (tmp_path / "r.html").read_text()
    assert "Purple dashed: the limit circle the diagnosis predicts" in html
