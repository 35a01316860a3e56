"""Sinks read back: rerun (.rrd through rerun's chunk reader, `rerun rrd verify`, a live
stream to a headless `rerun --save` sink) and MCAP (foxglove.Log, per-probe estimates)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("CI", "true")  # rerun: no banner, no analytics files

from mcap.reader import make_reader  # noqa: E402

from monitor import cli  # noqa: E402
from monitor.apps.replay import replay  # noqa: E402
from monitor.io.mcapfile import McapSink  # noqa: E402
from monitor.io.records import Metadata, ProbeInfo, Sample  # noqa: E402
from monitor.sinks import polar  # noqa: E402
from monitor.sinks.topics import (  # noqa: E402
    ALARM_LEVELS,
    SCHEMAS,
    TOPIC_LOG,
    TOPIC_PROBE_ESTIMATE,
    VERSIONS,
    alarm_text,
)

RERUN = Path(sys.executable).parent.parent / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" \
    / "site-packages" / "rerun_cli" / "rerun"
ANGLES = {"A": 45.0, "B": 135.0}
T0 = 1.75e9
PERIOD_S = 3600.0


def _spiral_recording(path, hours=3.0, dt=20.0, seed=1):
    """Two probes (at 45 and 135 deg) seeing a forward growing spiral of period 1 h after
    40 steady minutes, at 3600 rpm, then 3000 rpm for the last 10 minutes."""
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(0.0, hours * 3600.0, dt)
    on = t >= T0 + 2400.0
    tau = np.where(on, t - (T0 + 2400.0), 0.0)
    md = Metadata(machine="", probes=tuple(ProbeInfo(p, angle_deg=a) for p, a in ANGLES.items()), start_time=T0)
    rows = []
    with McapSink(path, md, flush_interval_s=None) as sink:
        for k, (probe, c, b) in enumerate((("A", 20 + 5j, 4 - 1j), ("B", -8 + 12j, 3j))):
            z = c + np.where(on, b * np.exp((2e-4 + 2j * np.pi / PERIOD_S) * tau) - b, 0)
            z = z + 0.05 * (rng.standard_normal(t.size) + 1j * rng.standard_normal(t.size))
            for i in range(t.size):
                speed = 3000.0 if t[i] > t[-1] - 600 else 3600.0
                rows.append(Sample.from_phasor(t[i] + 0.1 * k, probe, z[i], speed))
        for s in sorted(rows, key=lambda s: s.t):
            sink.write_sample(s)
    return path


@pytest.fixture(scope="module")
def spiral(tmp_path_factory):
    return _spiral_recording(tmp_path_factory.mktemp("rec") / "spiral.mcap")


@pytest.fixture(scope="module")
def replayed(spiral, tmp_path_factory):
    return replay(spiral, out_dir=tmp_path_factory.mktemp("out"), diagnose=False)


def _chunks(rrd):
    from rerun.chunk import RrdReader

    out = {}
    for ch in RrdReader(str(rrd)).stream():
        d = ch.to_record_batch().to_pydict()
        out.setdefault(str(ch.entity_path), []).append(d)
    return out


def _column(chunks, path, component):
    vals, times = [], []
    for d in chunks.get(path, []):
        if component in d:
            vals += d[component]
            times += d.get("time", [None] * len(d[component]))
    return vals, times


def test_polar_math_bently_and_fixed():
    z = 7.0 * np.exp(-1j * np.deg2rad(30.0))  # 14 um pp at 30 deg lag
    w = polar.plot_vector(z, 45.0)
    assert abs(w) == pytest.approx(14.0) and np.degrees(np.angle(w)) == pytest.approx(15.0)
    assert polar.plot_vector(z, 45.0, "fixed") == pytest.approx(2 * z)
    # 0 deg lag sits at the probe; lag increases against rotation (rotation: +x toward +y)
    assert polar.lag_direction(0.0, 135.0) == pytest.approx(np.exp(1j * np.deg2rad(135.0)))
    assert np.angle(polar.lag_direction(10.0, 0.0)) < 0
    with pytest.raises(ValueError, match="orientation 'up'"):
        polar.plot_vector(z, 0.0, "up")


def test_rrd_polar_radius_is_amplitude_pp_speed_and_period(replayed, spiral):
    from monitor.io.csvfile import read_any

    res = replayed
    rrd = res.outputs["rrd"]
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True,
                            env={**os.environ, "CI": "true"})
    assert verify.returncode == 0, verify.stderr
    chunks = _chunks(rrd)
    df = read_any(spiral).samples
    for probe, angle in ANGLES.items():
        g = df[df["probe"] == probe].sort_values("t_s")
        pos, _ = _column(chunks, f"/polar/{probe}/samples", "Points2D:positions")
        xy = np.array([p[0] for p in pos])
        assert len(xy) == len(g)
        w = xy[:, 0] - 1j * xy[:, 1]  # logged y-down
        order = np.argsort(np.abs(w))  # compare as sets of vectors: radius = A_pp, angle = probe - lag
        expect = g["amplitude_um_pp"].to_numpy() * np.exp(1j * np.deg2rad(angle - g["phase_lag_deg"].to_numpy()))
        np.testing.assert_allclose(np.sort(np.abs(w)), np.sort(g["amplitude_um_pp"].to_numpy()), rtol=1e-5)
        np.testing.assert_allclose(w[order], expect[np.argsort(np.abs(expect))], rtol=1e-4, atol=1e-4)
        rings, _ = _column(chunks, f"/polar/{probe}/rings", "LineStrips2D:strips")
        outer = max(np.hypot(*np.array(s).T).max() for s in rings[-1])
        assert outer >= g["amplitude_um_pp"].max()  # the rings enclose the data
        labels, _ = _column(chunks, f"/polar/{probe}/lag_labels", "Points2D:labels")
        assert labels[-1] == ["0° lag", "90° lag", "180° lag", "270° lag"]
        fit, _ = _column(chunks, f"/polar/{probe}/spiral_fit", "LineStrips2D:strips")
        pred, _ = _column(chunks, f"/polar/{probe}/spiral_predicted", "LineStrips2D:strips")
        assert fit and pred
    speed, _ = _column(chunks, "/speed/rpm", "Scalars:scalars")
    assert {v[0] for v in speed} == {3600.0, 3000.0}
    # the period is plotted only while a spiral is confirmed, near the true 60 min
    period, _ = _column(chunks, "/estimate/period/period_min", "Scalars:scalars")
    confirmed = [e for e in res.estimates if e.state == "spiral confirmed"]
    assert 0 < len(period) == len(confirmed) < len(res.estimates)
    assert np.median([p[0] for p in period]) == pytest.approx(PERIOD_S / 60, rel=0.2)


def _messages(path, topic):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {summary.schemas[ch.schema_id].name for ch in summary.channels.values() if ch.topic == topic}
        msgs = [(m.log_time, json.loads(m.data)) for _s, _c, m in reader.iter_messages(topics=[topic])]
    return schemas, msgs


def test_mcap_alarms_on_foxglove_log(replayed):
    res = replayed
    assert res.alarms
    schemas, msgs = _messages(res.outputs["mcap"], TOPIC_LOG)
    assert schemas == {"foxglove.Log"}
    got = [m for _t, m in msgs]
    assert [m["message"] for m in got] == [alarm_text(a.to_dict()) for a in res.alarms]
    assert [m["level"] for m in got] == [ALARM_LEVELS[a.kind] for a in res.alarms]
    for m, a in zip(got, res.alarms):
        assert m["timestamp"]["sec"] + 1e-9 * m["timestamp"]["nsec"] == pytest.approx(a.t, abs=1e-6)
        assert set(m) == {"timestamp", "level", "message", "name", "file", "line"}
    assert any(m["level"] == 3 and m["message"].startswith("confirmed") for m in got)


def test_mcap_probe_estimates_flat_and_equal_to_frame(replayed):
    res = replayed
    schemas, msgs = _messages(res.outputs["mcap"], TOPIC_PROBE_ESTIMATE)
    assert schemas == {SCHEMAS[TOPIC_PROBE_ESTIMATE][0]}
    rows = [m for _t, m in msgs]
    assert len(rows) == 2 * len(res.estimates) and {r["probe"] for r in rows} == set(ANGLES)
    assert all(r["version"] == VERSIONS[TOPIC_PROBE_ESTIMATE] for r in rows)
    assert all(not isinstance(v, (list, dict)) for r in rows for v in r.values())  # flat: plottable by path
    frame = res.to_frame()
    assert len(frame) == len(rows)
    a = frame[frame["probe"] == "A"]["amplitude_um_pp"].to_numpy(float)
    b = np.array([r["amplitude_um_pp"] for r in rows if r["probe"] == "A"], float)
    np.testing.assert_allclose(a, b)
    # while confirmed the centre of probe A is the true centre (20+5j, 0-peak) at pp scale
    conf = frame[(frame["probe"] == "A") & (frame["state"] == "spiral confirmed")]
    assert conf["centre_um_pp"].median() == pytest.approx(2 * abs(20 + 5j - (4 - 1j)), rel=0.1)
    assert conf["period_min"].notna().all() and frame[frame["state"] == "steady"]["period_min"].isna().all()


def test_replay_connect_streams_to_a_headless_viewer_as_it_runs(spiral, tmp_path, capsys, rerun_viewer):
    try:
        wall = time.monotonic()
        code = cli.main(["replay", str(spiral), "--out", str(tmp_path), "--no-rrd", "--no-diagnosis",
                         "--speed", "x5400", "--connect", rerun_viewer.url])
        wall = time.monotonic() - wall
        out = capsys.readouterr().out
    finally:
        rerun_viewer.stop()
    rrd = rerun_viewer.rrd
    assert code == 0
    assert wall >= 0.9 * 3 * 3600 / 5400  # paced: 3 h of recording at x5400 take at least 2 s
    lines = out.splitlines()
    first_alarm = next(i for i, line in enumerate(lines) if "confirmed" in line)
    assert first_alarm < next(i for i, line in enumerate(lines) if "samples replayed" in line)  # printed live
    chunks = _chunks(rrd)
    for probe in ANGLES:
        pos, _ = _column(chunks, f"/polar/{probe}/samples", "Points2D:positions")
        assert len(pos) == 3 * 3600 / 20
    speed, _ = _column(chunks, "/speed/rpm", "Scalars:scalars")
    assert {v[0] for v in speed} == {3600.0, 3000.0}
    assert chunks.get("/alarms")


def test_replay_cli_viewer_errors(capsys):
    assert cli.main(["replay", "--connect", "http://x", "--no-diagnosis"]) == 2
    assert "rerun+http://" in capsys.readouterr().err
    assert cli.main(["replay", "--connect", "--spawn"]) == 2


def test_shipped_foxglove_layout_plots_fields_that_exist():
    import re

    from monitor.io.mcapfile import read_mcap
    from monitor.io.schemas import BUILTIN_SCHEMAS as INPUT_SCHEMAS
    from monitor.sinks.foxglove import TG450_PROBES, layout

    root = Path(__file__).parents[1]
    shipped = json.loads((root / "docs" / "foxglove-layout.json").read_text())
    assert shipped == layout(TG450_PROBES)
    assert TG450_PROBES == read_mcap(root / "recordings" / "paper_test_3600rpm.mcap").metadata.probe_names()
    all_schemas = {**{t: s for t, (_n, s) in INPUT_SCHEMAS.items()}, **{t: s for t, (_n, s) in SCHEMAS.items()}}
    n = 0
    for cfg in shipped["configById"].values():
        for p in cfg.get("paths", []):
            topic, field = re.fullmatch(r"(/[\w/]+)(?:\{probe==\"[^\"]+\"\})?\.(\w+)", p["value"]).groups()
            assert field in all_schemas[topic]["properties"], p["value"]
            n += 1
    assert n == 3 * len(TG450_PROBES) + 4  # amplitude, phase, rotating per probe; speed, period, growth, state
    assert any(cfg.get("topicToRender") == TOPIC_LOG for cfg in shipped["configById"].values())
