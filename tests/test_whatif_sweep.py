"""What-if sweeps (``diagnose --sweep``, repeatable ``--whatif``): the sweep spec, the physics of
the points, serial against a real Dask LocalCluster of 2 workers, and the errors."""

from __future__ import annotations

import contextlib
import io
import json
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

import model
from monitor.apps.whatifs import run_whatifs
from monitor.diagnosis.whatif import WhatIfError, parse_modification, sweep_modifications

ROOT = Path(__file__).resolve().parents[1]
HOT = ["SR1", "SR2"]


@pytest.fixture(scope="module")
def demo():
    return model.load_machine("demo_sr")


def _qp(system):
    q = 1e-3
    return q, 12.0 * q / system.rated_speed ** 2  # h = 12 at rated speed (velocity: h = p W^2 / q)


def test_sweep_spec_points():
    mods = sweep_modifications("bearing.DE.kxx_factor+kyy_factor=0.5:2:7:log")
    vals = [m.bearings[0]["kxx_factor"] for m in mods]
    assert vals == pytest.approx(np.geomspace(0.5, 2, 7)) and vals[3] == pytest.approx(1.0)
    assert all(m.bearings[0] == {"name": "DE", "kxx_factor": v, "kyy_factor": v} for m, v in zip(mods, vals))
    assert [m.pedestals[0]["mass"] for m in sweep_modifications("pedestal.NDE.mass=100:400:4")] == [100, 200, 300, 400]
    heat = sweep_modifications("heat.ratio_factor=0.2, 0.5")
    assert [m.heat_ratio_factor for m in heat] == [0.2, 0.5] and heat[1].name == "heat.ratio_factor = 0.5"
    span = sweep_modifications("span.END.shift_m=-0.1:0.1:3")
    assert [s.span[0]["shift_m"] for s in span] == [-0.1, 0.0, 0.1] and span[0].span[0]["bearing"] == "END"


@pytest.mark.parametrize(("spec", "named"), [
    ("bearing.DE.kxx_factor=0.5:2:x", "'x'"),
    ("bearing.DE.kxx_factor=0.5:2:1", "N=1"),
    ("bearing.DE.kxx_factor=-1,1", "kxx_factor=-1.0"),
    ("bearing.DE.kx_factor=1,2", "'kx_factor'"),
    ("pedestal.DE.mass=0:100:3", "mass=0.0"),
    ("heat.ratio_factor=0:1:3:log", "START and STOP > 0"),
    ("rotor.DE.kxx=1", "'rotor'"),
    ("bearing.kxx_factor=1", "bearing.NAME.FIELD"),
    ("bearing.DE.kxx_factor", "KEY=START:STOP:N"),
    ("span.END.z=1,2", "shift_m"),
])
def test_bad_sweep_specs_name_the_value(spec, named):
    with pytest.raises(WhatIfError, match="--sweep") as err:
        sweep_modifications(spec)
    assert named in str(err.value)


def test_sweep_points_physics(demo):
    q, p = _qp(demo)
    mods = [*sweep_modifications("heat.ratio_factor=0.5,1"),
            *sweep_modifications("bearing.END.kxx_factor+kyy_factor=1,5")]
    st = run_whatifs("demo_sr", demo, HOT, "velocity", q, p, mods)
    base, rows = st.to_dict()["as_built"], st.rows()
    assert base["h_rated"] == pytest.approx(12.0)
    half, one, stiff1, stiff5 = rows
    assert half["h_rated"] == pytest.approx(6.0) and half["h_star_rated"] == pytest.approx(base["h_star_rated"])
    # factor 1 is the machine as built: the same chart, exactly
    for r in (one, stiff1):
        assert r["h_star_rated"] == base["h_star_rated"] and r["h_star_change"] == 0.0
        assert r["first_unstable_rpm"] == base["first_unstable_rpm"]
    assert st.results[3].after["chart"]["h_star"] != st.results[3].before["chart"]["h_star"]
    assert stiff5["h_star_change"] > 0.05  # a stiffer end bearing moves the SR mode away: a higher threshold
    assert half["margin_rated"] == pytest.approx(2 * base["margin_rated"])
    json.dumps(st.to_dict(), allow_nan=False)


def test_cluster_equals_serial_and_errors_are_rows(demo):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_whatif import _max_rel_diff

    assert _max_rel_diff({"a": [1.0, "x"]}, {"a": [1.0 + 1e-15, "x"]}) < 1e-14
    assert _max_rel_diff({"a": [1.0, "x"]}, {"a": [1.0, "y"]}) == float("inf")
    q, p = _qp(demo)
    mods = [*sweep_modifications("pedestal.END.kx_factor=0.5:2:3:log"),
            parse_modification({"name": "no damping", "bearing": [{"name": "END", "cxx": -1.0}]}, "bad.toml"),
            parse_modification({"heat": {"ratio_factor": 0.7}, "analysis": {"speeds_rpm": [1000, 5000, 9]}}, "h.toml")]
    serial = run_whatifs("demo_sr", demo, HOT, "velocity", q, p, mods)
    cluster = run_whatifs("demo_sr", demo, HOT, "velocity", q, p, mods, workers=2)  # a real LocalCluster
    assert serial.cluster == "serial" and cluster.cluster == "LocalCluster(2)"
    a, b = serial.to_dict(), cluster.to_dict()
    for d in (a, b):
        d.pop("seconds"), d.pop("cluster")
    # every text, flag, shape and None equal; numbers equal up to the last digits a BLAS
    # with another thread count may change (Dask workers run one; bench_whatif.py shows
    # both bit for bit with OMP_NUM_THREADS=1)
    assert _max_rel_diff(a, b) < 1e-9
    assert a["n"] == 5 and a["n_errors"] == 1
    assert "cxx would be negative" in a["rows"][3]["error"] and a["rows"][3]["h_star_rated"] is None
    assert a["rows"][3]["name"] == "no damping" and a["results"][3] is None
    assert a["results"][4]["after"]["chart"]["speeds_rpm"][0] == 1000.0  # its own grid, its own "before"


def test_unknown_bearing_fails_at_start(demo):
    q, p = _qp(demo)
    with pytest.raises(WhatIfError, match=r"--sweep 'bearing.XX.kxx_factor=1,2': \[\[bearing\]\] 'XX': no such"):
        run_whatifs("demo_sr", demo, HOT, "velocity", q, p, sweep_modifications("bearing.XX.kxx_factor=1,2"))


def _main(*argv):
    from monitor.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def test_cli_bad_sweep_is_one_line(tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_text("x\n")
    rc, _, err = _main("diagnose", str(rec), "--machine", "demo_sr", "--sweep", "bearing.DE.kxx_factor=1:2:many")
    assert rc == 2 and err.count("\n") == 1
    assert err.startswith("spiralwatch: error: --sweep 'bearing.DE.kxx_factor=1:2:many'") and "'many'" in err
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # checked before the recording is read (this one is not a recording) and the diagnosis runs
    rc, _, err = _main("diagnose", str(rec), "--machine", "demo_sr", "--sweep", "heat.ratio_factor=0.5",
                       "--scheduler", f"tcp://127.0.0.1:{port}")
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"spiralwatch: error: Dask scheduler 'tcp://127.0.0.1:{port}' is unreachable")


def test_cli_report_bad_sweep_is_one_line_before_the_replay(tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_text("x\n")  # never read: the sweep is checked first
    rc, _, err = _main("report", str(rec), "--machine", "demo_sr", "-o", str(tmp_path / "r.html"),
                       "--sweep", "heat.ratio_factor=0.5:2:3:geom")
    assert rc == 2 and err.count("\n") == 1 and "'0.5:2:3:geom'" in err and not (tmp_path / "r.html").exists()


def test_cli_sweep_and_whatifs_table_and_json(tmp_path):
    rec = ROOT / "recordings" / "displacement_backward.mcap"
    if not rec.exists():
        pytest.skip("recordings/displacement_backward.mcap not generated")
    mod = tmp_path / "half.toml"
    mod.write_text('name = "heat halved"\n[heat]\nratio_factor = 0.5\n')
    rc, out, err = _main("diagnose", str(rec), "--machine", "compressor_seal", "--whatif", str(mod),
                         "--sweep", "heat.ratio_factor=0.25,1", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["schema"] == "spiralwatch.diagnose/2" and d["whatif"]["name"] == "heat halved"  # /2: the first one
    st = d["whatif_study"]
    assert st["schema"] == "spiralwatch.whatif.study/1" and st["n"] == 3 and st["n_errors"] == 0
    assert [r["name"] for r in st["rows"]] == ["heat halved", "heat.ratio_factor = 0.25", "heat.ratio_factor = 1"]
    assert st["rows"][2]["margin_rated"] == pytest.approx(st["as_built"]["margin_rated"])
    assert st["rows"][1]["margin_rated"] == pytest.approx(4 * st["as_built"]["margin_rated"])
    from monitor.cli.diagnose import _whatif_table

    text = _whatif_table(st)  # what the command prints without --json
    assert "what-ifs for DRUM / displacement" in text and "heat.ratio_factor = 0.25" in text
    assert text.count("\n") == 1 + 1 + 4  # title, header, as built and the three rows
