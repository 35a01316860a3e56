"""``spiralwatch simulate --raw``, ``extract`` and ``plot`` through the real entry point."""

from __future__ import annotations

import json

import numpy as np
import pytest

from monitor import cli
from monitor.io.mcapfile import iter_messages, read_mcap

SCENARIO = """
[scenario]
name = "raw_cli"
machine = "demo_sr"
start = "2026-03-01T10:00:00Z"
duration = 90

[sampling]
interval_s = 1
truth_interval_s = 0.25
min_speed_rpm = 10
ramp_step_rpm = 10

[[unbalance]]
z = 0.5
me_kg_m = 0.5
angle_deg = 0

[[schedule]]
t = 0
speed_rpm = 300
[[schedule]]
t = 10
speed_rpm = 3000
ramp_s = 60

[probes]
names = ["DE X", "NDE X"]
runout = [3.0, 40.0]
"""


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("rawcli")
    sc = d / "raw_cli.toml"
    sc.write_text(SCENARIO)
    code = cli.main(["simulate", str(sc), "-o", str(d / "sim.mcap"), "--raw", str(d / "raw.wav"),
                     "--raw-window", "2:48", "--raw-fs", "12800"])
    assert code == 0
    return d


def _truth(d, probe, t):
    tr = read_mcap(d / "sim.mcap").truth
    tt = tr["t_s"].to_numpy()
    return np.interp(t, tt, tr[f"z_re_um[{probe}]"]) + 1j * np.interp(t, tt, tr[f"z_im_um[{probe}]"])


def test_simulate_raw_then_extract_matches_the_truth(sim, capsys):
    assert (sim / "raw.channels.toml").is_file()
    code, out, err = run(capsys, "extract", sim / "raw.wav", "-o", sim / "v.mcap", "--per-revs", "4",
                         "--machine", "demo_sr", "--json")
    assert code == 0, err
    js = json.loads(out)
    assert js["schema"] == "spiralwatch.extract/1" and js["keyphasor"]["channel"] == "0"
    assert js["revolutions_invalid"] == 0 and all(p["good"] == p["vectors"] > 50 for p in js["probes"])
    rec = read_mcap(sim / "v.mcap")
    assert rec.report.n_rejected == 0 and rec.metadata.machine == "demo_sr"
    assert [p.angle_deg for p in rec.metadata.probes] == [45.0, 45.0]
    s = rec.samples
    for probe in ("DE X", "NDE X"):
        d = s[s["probe"] == probe]
        z = 0.5 * d["amplitude_um_pp"].to_numpy() * np.exp(-1j * np.deg2rad(d["phase_lag_deg"].to_numpy()))
        zt = _truth(sim, probe, d["t_s"].to_numpy())
        np.testing.assert_array_less(np.abs(np.abs(z) / np.abs(zt) - 1), 0.01)
        np.testing.assert_array_less(np.abs(np.rad2deg(np.angle(z / zt))), 1.0)
    extra = [obj for topic, _t, obj in iter_messages(sim / "v.mcap") if topic == "/vibration/extract"]
    assert len(extra) == len(s) and {tuple(e["flags"]) for e in extra} == {()}
    np.testing.assert_allclose([e["gap"] for e in extra], -8.0, atol=0.01)


def _write_raw(sim, path, **kw):
    from monitor.apps.rawsim import RawSpec, synthesize
    from monitor.io.raw import write_raw

    write_raw(path, synthesize(read_mcap(sim / "sim.mcap"), RawSpec(**kw)).raw)


@pytest.mark.parametrize("fmt", [".csv", ".mcap", ".tdms"])
def test_other_formats_and_csv_output(sim, capsys, fmt, tmp_path):
    raw = tmp_path / f"raw{fmt}"
    _write_raw(sim, raw, t_start_s=75.0, duration_s=2.0, fs_hz=8192.0)
    code, out, err = run(capsys, "extract", raw, "-o", tmp_path / "v.csv", "--per-revs", "2")
    assert code == 0, err
    assert "2/2" not in out and "wrote" in out
    from monitor.io.csvfile import read_csv

    rec = read_csv(tmp_path / "v.csv")
    assert rec.report.n_rejected == 0 and len(rec.samples) > 40
    np.testing.assert_allclose(rec.samples["speed_rpm"], 3000.0, rtol=1e-3)


def test_slow_roll_is_subtracted_and_recorded(sim, capsys):
    code, out, err = run(capsys, "extract", sim / "raw.wav", "-o", sim / "sr.mcap", "--per-revs", "2",
                         "--slow-roll-rpm", "250:350", "--json")
    assert code == 0, err
    js = json.loads(out)
    assert set(js["slow_roll"]) == {"DE X", "NDE X"} and js["slow_roll"]["DE X"]["n"] >= 3
    rec = read_mcap(sim / "sr.mcap")
    assert rec.metadata.extra["slow_roll"]["DE X"]["source"] == "measured 250-350 rpm"
    s = rec.samples
    slow = s[s["speed_rpm"] < 350]
    assert slow["amplitude_um_pp"].max() < 0.5  # the runout (3 um pp) is gone at slow roll
    code, out, err = run(capsys, "extract", sim / "raw.wav", "-o", sim / "sr2.mcap", "--slow-roll", "DE X=3@40")
    assert code == 0, err and "slow roll DE X" in out


def test_plot_bode_and_polar(sim, capsys, tmp_path):
    for kind in ("bode", "polar"):
        code, out, err = run(capsys, "plot", kind, sim / "sim.mcap", "--machine", "demo_sr", "-o", tmp_path / f"{kind}.png",
                             "--json")
        assert code == 0, err
        js = json.loads(out)
        assert js["schema"] == f"spiralwatch.plot.{kind}/1" and js["samples"] > 100
        assert any(2000 < c < 3000 for c in js["critical_speeds_rpm"])  # demo_sr's first forward critical
        assert (tmp_path / f"{kind}.png").read_bytes()[:4] == b"\x89PNG"


def test_runup_bode_returns_a_figure(sim):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from monitor.apps.report.runup import runup_bode

    fig = runup_bode(read_mcap(sim / "sim.mcap"))
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    assert fig.axes[1].get_ylabel() == "1x phase lag (deg)"


def test_bad_input_is_one_error_line(capsys, tmp_path):
    p = tmp_path / "flat.csv"
    p.write_text("# sample_rate_hz: 1000\nKP [V],X [um]\n" + "0,1\n" * 50)
    code, out, err = run(capsys, "extract", p, "-o", tmp_path / "v.mcap")
    assert code == 2 and err.count("\n") == 1 and "no keyphasor edges in channel 'KP'" in err, err
    p.write_text("# sample_rate_hz: 1000\nKP [V],X [um]\n0,1\n0\n")
    code, out, err = run(capsys, "extract", p, "-o", tmp_path / "v.mcap")
    assert code == 2 and "row 4 has 1 fields, the header has 2" in err
    code, out, err = run(capsys, "extract", tmp_path / "nope.wav", "-o", tmp_path / "v.mcap")
    assert code == 2 and "no such file" in err
    code, out, err = run(capsys, "extract", p, "-o", tmp_path / "v.txt")
    assert code == 2 and "must end in .mcap or .csv" in err
    code, out, err = run(capsys, "plot", "bode", p, "-o", tmp_path / "b.png")
    assert code == 2 and err.startswith("spiralwatch: error:")


def test_sample_rate_too_low_is_flagged(sim, capsys, tmp_path):
    raw = tmp_path / "slow.mcap"
    _write_raw(sim, raw, t_start_s=75.0, duration_s=2.0, fs_hz=1200.0)
    code, out, err = run(capsys, "extract", raw, "-o", tmp_path / "v.mcap", "--json")
    assert code == 0
    js = json.loads(out)
    assert all(p["good"] == 0 and p["flags"]["sample_rate_low"] == p["vectors"] for p in js["probes"])
    assert "every vector is flagged" in err
    rec = read_mcap(tmp_path / "v.mcap")
    assert set(rec.samples["quality"]) == {"bad"}


def test_replay_and_report_with_slow_roll(sim, capsys, tmp_path):
    """Extracted vectors replay; the slow roll is subtracted and recorded in the output metadata."""
    assert run(capsys, "extract", sim / "raw.wav", "-o", tmp_path / "v.mcap", "--per-revs", "8")[0] == 0
    code, out, err = run(capsys, "replay", tmp_path / "v.mcap", "--out", tmp_path / "out", "--no-rrd",
                         "--no-diagnosis", "--slow-roll-rpm", "250:350", "--json")
    assert code == 0, err
    assert json.loads(out)["n_samples"] > 100
    rec = read_mcap(tmp_path / "out" / "v.replay.mcap")
    assert set(rec.metadata.extra["slow_roll"]) == {"DE X", "NDE X"}
    assert rec.samples[rec.samples["speed_rpm"] < 350]["amplitude_um_pp"].max() < 0.5
    code, out, err = run(capsys, "report", tmp_path / "v.mcap", "-o", tmp_path / "r.html", "--no-whatif",
                         "--campbell-points", "0", "--slow-roll", "DE X=3@40", "--json")
    assert code == 0, err
    assert "slow roll subtracted: DE X 3 um pp at 40.0 deg (given)" in err
    js = json.loads(out)
    assert js["slow_roll"]["DE X"]["amplitude_um_pp"] == 3.0 and js["recording"] == str(tmp_path / "v.mcap")
    code, out, err = run(capsys, "replay", tmp_path / "v.mcap", "--out", tmp_path / "out", "--slow-roll-rpm", "9000:9100")
    assert code == 2 and "no probe has 3 good vectors between 9000 and 9100 rpm" in err
