"""Fleet runs over an archive: a real Dask LocalCluster on 127.0.0.1 against a serial run."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from monitor.apps.fleet import FleetError, find_recordings, load_machine_map, machine_for, run_fleet, write_fleet
from monitor.io.csvfile import write_csv
from monitor.io.mcapfile import samples_frame

T0 = 1.7e9


def _spiral_rows(seed, *, turning, n=400, dt=10.0, probes=("A X", "A Y")):
    """1x samples: a steady vector plus, when ``turning``, a forward spiral of 40 min period."""
    rng = np.random.default_rng(seed)
    rows = []
    omega, alpha = 2 * np.pi / 2400.0, 2e-4
    for k in range(n):
        t = k * dt
        for j, p in enumerate(probes):
            c = (20 + 5 * j) * np.exp(-1j * np.deg2rad(40 + 90 * j))
            b = (8.0 if turning else 0.0) * np.exp(-1j * np.deg2rad(90 * j))
            z = c + b * np.exp((alpha + 1j * omega) * t) + 0.05 * (rng.normal() + 1j * rng.normal())
            rows.append((T0 + t, p, 2 * abs(z), float(np.rad2deg(-np.angle(z)) % 360.0), 3600.0, "good"))
    return rows


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    root = tmp_path_factory.mktemp("archive")
    (root / "TG1").mkdir()
    (root / "TG2" / "deep").mkdir(parents=True)
    write_csv(root / "TG1" / "spiral.csv", samples_frame(_spiral_rows(1, turning=True)))
    write_csv(root / "TG1" / "quiet.csv", samples_frame(_spiral_rows(2, turning=False)))
    write_csv(root / "TG2" / "deep" / "spiral2.csv", samples_frame(_spiral_rows(3, turning=True)))
    (root / "TG2" / "broken.csv").write_text("this is not,a recording\n1,2\n")
    (root / "TG2" / "old.replay.mcap").write_bytes(b"replay output: never analysed")
    (root / ".hidden").mkdir()
    (root / ".hidden" / "x.csv").write_text("t_s,probe\n")
    return root


def test_find_recordings_skips_outputs_and_hidden(archive):
    rels = [p.relative_to(archive).as_posix() for p in find_recordings(archive)]
    assert rels == ["TG1/quiet.csv", "TG1/spiral.csv", "TG2/broken.csv", "TG2/deep/spiral2.csv"]
    with pytest.raises(FleetError, match="is not a directory"):
        find_recordings(archive / "nope")


def test_machine_map(tmp_path):
    m = tmp_path / "map.toml"
    m.write_text('[[map]]\npattern = "TG1/*"\nmachine = "tg450"\n\n[[map]]\npattern = "*"\nmachine = "m/x.toml"\n')
    mapping = load_machine_map(m)
    assert machine_for("TG1/a.mcap", mapping) == "tg450"
    assert machine_for("TG2/b.csv", mapping) == str((tmp_path / "m" / "x.toml").resolve())
    assert machine_for("TG2/b.csv", mapping[:1]) is None
    for text, match in [('[[map]]\npattern = "x"\n', "exactly the keys"), ("maps = 1\n", "unknown key"),
                        ("[[map]\n", "not valid TOML"), ("a = " + "[" * 2000 + "]" * 2000 + "\n", "unknown key|TOML")]:
        m.write_text(text)
        with pytest.raises(FleetError, match=match):
            load_machine_map(m)
    with pytest.raises(FleetError, match="does not exist"):
        load_machine_map(tmp_path / "none.toml")


def test_cluster_equals_serial(archive, tmp_path):
    serial = run_fleet(archive, workers=0)
    cluster = run_fleet(archive, workers=2)  # a real LocalCluster of 2 worker processes on 127.0.0.1
    assert cluster.cluster == "LocalCluster(2)" and serial.cluster == "serial"
    assert [it["result"] for it in cluster.items] == [it["result"] for it in serial.items]
    assert cluster.rows == serial.rows
    rows = {r["recording"]: r for r in serial.rows}
    assert rows["TG2/broken.csv"]["error"] and "layout" in rows["TG2/broken.csv"]["error"]
    assert rows["TG1/spiral.csv"]["confirmed"] and rows["TG1/spiral.csv"]["direction"] == "forward"
    assert rows["TG1/spiral.csv"]["period_min"] == pytest.approx(40.0, rel=0.1)
    assert not rows["TG1/quiet.csv"]["confirmed"] and rows["TG1/quiet.csv"]["error"] is None
    out = write_fleet(serial, tmp_path / "fleet")
    summary = json.loads((tmp_path / "fleet" / "summary.json").read_text())
    assert summary["schema"] == "spiralwatch.fleet/1" and summary["n_recordings"] == 4 and summary["n_errors"] == 1
    assert (tmp_path / "fleet" / "recordings" / "TG2" / "deep" / "spiral2.csv.json").exists()
    html = (tmp_path / "fleet" / "index.html").read_text()
    assert html.count("<tr class=") == 4 and 'class="err"' in html
    assert serial.to_frame().shape == (4, len(summary["columns"]))
    assert set(out) == {"recordings", "json", "csv", "html"}


def _cli(*argv, timeout=120):
    code = "import sys; from monitor.cli import main; raise SystemExit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=timeout)


def test_cli_json_and_unreachable_scheduler(archive, tmp_path):
    res = _cli("fleet", str(archive), "--workers", "0", "-o", str(tmp_path / "f"), "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["schema"] == "spiralwatch.fleet/1" and d["n_recordings"] == 4 and d["outputs"]["html"].endswith("index.html")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    res = _cli("fleet", str(archive), "--scheduler", f"tcp://127.0.0.1:{port}", "-o", str(tmp_path / "g"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("spiralwatch: error: Dask scheduler") and "unreachable" in res.stderr
    res = _cli("fleet", str(tmp_path / "nothing"), "-o", str(tmp_path / "h"))
    assert res.returncode == 2 and "is not a directory" in res.stderr


# --------------------------------------------------------------------------- diagnose --uncertainty


@pytest.fixture(scope="module")
def paper_obs():
    from pathlib import Path

    from monitor.diagnosis.observe import observations_from_recording
    from monitor.io.mcapfile import read_mcap

    rec = read_mcap(Path(__file__).resolve().parents[1] / "recordings" / "paper_test_3600rpm.mcap")
    obs, _, _ = observations_from_recording(rec)
    assert obs
    return obs


def test_perturbed_machines_are_seeded_and_bounded():
    from monitor.apps.uncertainty import UncertaintyRanges, perturbed_system

    r = UncertaintyRanges(bearing_sd=0.1, pedestal_sd=0.1)
    def sig(s):  # every bearing table, the pedestals (in K0, C0, M) and the hot-spot shapes
        parts = [s.K0.toarray().ravel(), s.C0.toarray().ravel(), s.M.toarray().ravel()]
        parts += [np.ravel(getattr(t, k)) for t in s.tables for k in ("K", "C")]
        parts += [np.ravel(h.T) for h in s.hotspots]
        return np.concatenate(parts)

    a, b, c = (sig(perturbed_system("tg450", r, s)) for s in (7, 7, 8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    import model

    assert np.array_equal(sig(perturbed_system("tg450", UncertaintyRanges(0, 0), 3)), sig(model.load_machine("tg450")))
    with pytest.raises(model.ModelError, match="bearing_sd=-1"):
        UncertaintyRanges(bearing_sd=-1)


def test_uncertainty_study_zero_spread_and_cluster(paper_obs):
    from monitor.apps.uncertainty import UncertaintyRanges, run_draws

    still = run_draws("tg450", paper_obs, 2, ranges=UncertaintyRanges(0, 0))
    assert still.agreement == 1.0 and still.nominal["answer"] == "SR1+SR2 / velocity"
    assert all(d["margin"] == still.nominal["margin"] for d in still.draws)
    r = UncertaintyRanges(bearing_sd=0.05, pedestal_sd=0.05)
    serial = run_draws("tg450", paper_obs, 2, ranges=r, seed=11)
    cluster = run_draws("tg450", paper_obs, 2, ranges=r, seed=11, workers=2)
    assert cluster.to_dict() == serial.to_dict()
    assert len({d["margin"] for d in serial.draws}) == 2  # the draws differ from each other
    d = serial.to_dict()
    assert d["schema"] == "spiralwatch.diagnose.uncertainty/1" and d["n"] == 2 and sum(d["answers"].values()) == 2
