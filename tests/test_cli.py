"""The ``spiralwatch`` command line: exit codes, JSON schemas, plots, error messages."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from monitor import cli

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
NPZ = DATA / "overhung_sr.matrices.npz"
NO_HOTSPOTS = DATA / "compressor.ross.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _no_nan(text: str):
    """Parse strict JSON: NaN / Infinity are rejected."""

    def bad(token):
        raise AssertionError(f"non-JSON constant {token} in output")

    return json.loads(text, parse_constant=bad)


def run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys, *argv):
    code, out, err = run(capsys, *argv, "--json")
    assert code == 0, err
    assert out.count("\n") == 1, "exactly one JSON line on stdout"
    return _no_nan(out), err


# --------------------------------------------------------------------------- parsing


def test_parse_speeds_range_and_list():
    assert np.allclose(cli.parse_speeds("1000:3000:3"), [1000, 2000, 3000])
    assert np.allclose(cli.parse_speeds(" 3200, 3500,3600 "), [3200, 3500, 3600])
    assert np.allclose(cli.parse_speeds("3600"), [3600])


@pytest.mark.parametrize(
    "text, needle",
    [("5:1:x", "'x'"), ("5:1:3", "STOP"), ("1:2", "START:STOP:COUNT"), ("100,-5", "-5"),
     ("3600,abc", "'abc'"), ("1:5:1", "COUNT=1"), ("nan", "finite"), ("1,,2", "empty"),
     ("1e300", "must be <= 100000 rpm"), ("0:2e5:3", "200000")],
)
def test_parse_speeds_errors_name_the_value(text, needle):
    with pytest.raises(cli.argparse.ArgumentTypeError, match=None) as err:
        cli.parse_speeds(text)
    assert needle in str(err.value)


# --------------------------------------------------------------------------- help and registry


def test_help_exits_zero_and_explains(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    assert "spiral vibration" in out and "model" in out
    code, out, _ = run(capsys, "model", "chart", "--help")
    assert code == 0
    for opt in ("--speeds", "--mechanisms", "--q", "--h-max", "--hotspots", "--json", "--plot"):
        assert opt in out
    assert "default" in out


def test_missing_command_is_a_usage_error(capsys):
    code, _, err = run(capsys)
    assert code == 2 and "error" in err
    code, _, err = run(capsys, "model")
    assert code == 2 and "SUBCOMMAND" in err


def test_registry_accepts_new_top_level_command(capsys, monkeypatch):
    def args(p):
        p.add_argument("--n", type=int, default=1)

    def run_hello(a):
        print("hello" * a.n)
        return 0

    extra = cli.Command("hello", None, run_hello, args, "say hello", "say hello")
    monkeypatch.setattr(cli, "COMMANDS", cli.COMMANDS + [extra])
    code, out, _ = run(capsys, "hello", "--n", "2")
    assert code == 0 and out.strip() == "hellohello"


# --------------------------------------------------------------------------- model info


def test_info_text_and_json(capsys):
    code, out, _ = run(capsys, "model", "info", "demo_sr")
    assert code == 0
    for word in ("DOFs", "shaft length", "bearings", "hot spots", "probes", "rated speed", "SR1"):
        assert word in out
    doc, _ = run_json(capsys, "model", "info", "demo_sr")
    assert doc["schema"] == "spiralwatch.model.info/1"
    assert doc["machine"] == "demo_sr"
    assert doc["dofs"] > 0 and doc["rated_speed_rpm"] == pytest.approx(3600)
    assert {h["name"] for h in doc["hotspots"]} >= {"SR1", "SR2"}
    assert all({"name", "kind", "table_speeds_rpm"} <= set(s) for s in doc["supports"])


def test_info_npz_has_no_nan(capsys):
    doc, err = run_json(capsys, "model", "info", str(NPZ))
    assert doc["rated_speed_rpm"] is None and "rated speed" in err
    assert doc["hotspots"][0]["um_per_K_h"] is None  # NaN in the model -> null


# --------------------------------------------------------------------------- model eig


def test_eig_text(capsys):
    code, out, _ = run(capsys, "model", "eig", "demo_sr", "--speeds", "3200,3600", "--h", "2")
    assert code == 0
    assert "3200 rpm" in out and "3600 rpm" in out
    assert "period (min)" in out and "probe pattern" in out
    assert ("forward" in out or "backward" in out) and ("growing" in out or "decaying" in out)


def test_eig_json_schema(capsys):
    doc, _ = run_json(capsys, "model", "eig", "demo_sr", "--mechanism", "displacement", "--h", "0.5",
                      "--q", "2e-3", "--hotspots", "SR1")
    assert doc["schema"] == "spiralwatch.model.eig/1"
    assert doc["mechanism"] == "displacement" and doc["h"] == 0.5 and doc["q_per_s"] == 2e-3
    assert doc["hotspots"] == ["SR1"]
    (res,) = doc["results"]
    assert res["speed_rpm"] == pytest.approx(3600)
    (mode,) = res["modes"]
    for key in ("alpha_per_s", "omega_rad_s", "period_s", "period_min", "direction", "growing", "probe_pattern"):
        assert key in mode
    pat = mode["probe_pattern"]
    assert max(p["amplitude_ratio"] for p in pat.values()) == pytest.approx(1.0)
    assert all(-180 < p["phase_lag_diff_deg"] <= 180 for p in pat.values())


def test_eig_zero_heat_ratio_gives_minus_q(capsys):
    doc, _ = run_json(capsys, "model", "eig", "demo_sr", "--h", "0", "--q", "1e-3", "--speeds", "3000",
                      "--hotspots", "SR1")
    (m,) = doc["results"][0]["modes"]
    assert m["alpha_per_s"] == pytest.approx(-1e-3, rel=1e-6)
    assert m["growing"] is False and m["direction"] is None  # omega = 0: no direction


def test_eig_h_zero_is_exact_with_two_hot_spots(capsys):
    # p = 0: every thermal eigenvalue is -q + iW exactly, even when they coincide
    doc, _ = run_json(capsys, "model", "eig", str(NPZ), "--h", "0", "--speeds", "3000")
    assert doc["results"][0]["method"] == "reduced"
    assert all(m["alpha_per_s"] == pytest.approx(-1e-3, rel=1e-12) for m in doc["results"][0]["modes"])
    assert all(m["direction"] is None for m in doc["results"][0]["modes"])


def test_eig_auto_falls_back_to_dense_when_reduced_fails(capsys, monkeypatch):
    real = cli.model.thermal_modes

    def flaky(system, speed, inputs, method="reduced"):
        if method == "reduced":
            raise cli.model.SolverError("two thermal modes converged to the same eigenvalue (test)")
        return real(system, speed, inputs, method)

    monkeypatch.setattr(cli.model, "thermal_modes", flaky)
    doc, err = run_json(capsys, "model", "eig", str(NPZ), "--h", "2", "--speeds", "3000")
    assert doc["results"][0]["method"] == "dense" and "dense" in err and doc["warnings"]
    code, _, err = run(capsys, "model", "eig", str(NPZ), "--h", "2", "--speeds", "3000", "--method", "reduced")
    assert code == 2 and err.startswith("spiralwatch: error:")


def test_eig_negative_h_is_rejected(capsys):
    code, out, err = run(capsys, "model", "eig", "demo_sr", "--h", "-1")
    assert code == 2 and out == ""
    assert "--h" in err and "-1" in err and "Traceback" not in err


def test_eig_unknown_hotspot(capsys):
    code, _, err = run(capsys, "model", "eig", "demo_sr", "--hotspots", "SR1,NOPE")
    assert code == 2
    assert err.startswith("spiralwatch: error:") and "NOPE" in err and "SR1" in err


def test_eig_without_hotspots_or_rated_speed(capsys):
    code, _, err = run(capsys, "model", "eig", str(NO_HOTSPOTS), "--speeds", "3000")
    assert code == 2 and "hot spots" in err
    code, _, err = run(capsys, "model", "eig", str(NPZ))
    assert code == 2 and "--speeds" in err


# --------------------------------------------------------------------------- model chart


def test_chart_json_and_plot(capsys, tmp_path):
    png = tmp_path / "chart.png"
    doc, _ = run_json(capsys, "model", "chart", "demo_sr", "--speeds", "1000:5000:3", "--plot", str(png))
    assert doc["schema"] == "spiralwatch.model.chart/1"
    assert doc["mechanisms"] == ["displacement", "velocity", "acceleration"]
    assert doc["speeds_rpm"] == pytest.approx([1000, 3000, 5000])
    n_hot = len(doc["hotspots"])
    assert len(doc["thresholds"]) == 3 * 3 * n_hot
    row = doc["thresholds"][0]
    assert {"mechanism", "speed_rpm", "mode", "h_star", "direction"} <= set(row)
    gov = doc["governing"]["velocity"]
    assert len(gov["h_star"]) == 3 and gov["at_rated"]["speed_rpm"] == pytest.approx(3600)
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
    assert doc["plot"] == str(png)


def test_chart_text_lists_rated_speed(capsys):
    code, out, _ = run(capsys, "model", "chart", "demo_sr", "--speeds", "2000,3000", "--mechanisms", "b")
    assert code == 0
    assert "velocity" in out and "displacement" not in out
    assert "rated" in out and "3600" in out


def test_chart_rejects_zero_speed_and_bad_speeds(capsys):
    code, _, err = run(capsys, "model", "chart", "demo_sr", "--speeds", "0,1000")
    assert code == 2 and "0 rpm" in err
    code, _, err = run(capsys, "model", "chart", "demo_sr", "--speeds", "5:1:x")
    assert code == 2 and "5:1:x" in err and "Traceback" not in err


def test_chart_bad_plot_path_fails_before_computing(capsys, tmp_path):
    code, out, err = run(capsys, "model", "chart", "demo_sr", "--plot", str(tmp_path / "no" / "x.png"))
    assert code == 2 and out == "" and "does not exist" in err
    code, _, err = run(capsys, "model", "chart", "demo_sr", "--plot", str(tmp_path / "x.pdf"))
    assert code == 2 and ".png" in err


def test_chart_compare_before_after(capsys, tmp_path):
    """--compare: the paper's fix raises the velocity threshold at rated speed (Fig. 11)."""
    png = tmp_path / "fig11.png"
    doc, _ = run_json(capsys, "model", "chart", "tg450", "--compare", "tg450-modified", "--mechanisms", "b",
                      "--speeds", "3000,3600", "--plot", str(png))
    before = doc["governing"]["velocity"]["at_rated"]["h_star"]
    cmp = doc["compare"]
    assert cmp["machine"] == "tg450-modified" and len(cmp["thresholds"]) == len(doc["thresholds"])
    after = cmp["governing"]["velocity"]["at_rated"]
    assert after["speed_rpm"] == pytest.approx(3600) and after["h_star"] > 3 * before
    assert png.read_bytes()[:8] == PNG_MAGIC
    code, out, _ = run(capsys, "model", "chart", "tg450", "--compare", "tg450-modified", "--mechanisms", "b",
                       "--speeds", "3600")
    assert code == 0 and "compare: tg450-modified" in out


def test_chart_compare_needs_the_same_hotspots(capsys):
    code, out, err = run(capsys, "model", "chart", "tg450", "--compare", "compressor_seal", "--speeds", "3600")
    assert code == 2 and out == "" and "'SR1'" in err and "compressor_seal" in err and "DRUM" in err


def test_chart_from_npz_path(capsys):
    doc, _ = run_json(capsys, "model", "chart", str(NPZ), "--speeds", "2000,3000", "--mechanisms",
                      "displacement", "--h-max", "100")
    assert doc["machine"] == "overhung_sr" and doc["rated_speed_rpm"] is None
    assert doc["h_max"] == 100 and doc["governing"]["displacement"]["at_rated"] is None


# --------------------------------------------------------------------------- model campbell


def test_campbell_json_and_plot(capsys, tmp_path):
    png = tmp_path / "campbell.png"
    doc, _ = run_json(capsys, "model", "campbell", "demo_sr", "--speeds", "0,2500,3600", "--modes", "4",
                      "--plot", str(png))
    assert doc["schema"] == "spiralwatch.model.campbell/1"
    assert doc["speeds_rpm"] == pytest.approx([0, 2500, 3600])
    # branches: at least the 4 requested; modes entering the window later are extra branches
    assert len(doc["modes"]) >= 4
    for s in range(3):
        assert sum(m["wd_rad_s"][s] is not None for m in doc["modes"]) >= 4
    assert {"wd_rad_s", "damping_ratio", "whirl", "horizontal_fraction"} <= set(doc["modes"][0])
    assert isinstance(doc["critical_speeds"], list)
    assert len(doc["at_rated"]["modes"]) == 4
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000


def test_campbell_compare_side_by_side(capsys, tmp_path):
    png = tmp_path / "fig10.png"
    doc, _ = run_json(capsys, "model", "campbell", "tg450", "--compare", "tg450-modified", "--speeds",
                      "0:6000:13", "--modes", "8", "--plot", str(png))
    crit = [c["speed_rpm"] for c in doc["compare"]["critical_speeds"]]
    assert doc["compare"]["machine"] == "tg450-modified" and doc["compare"]["speeds_rpm"] == doc["speeds_rpm"]
    assert any(c > 3600 * 1.1 for c in crit)
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000


def test_campbell_text(capsys):
    code, out, _ = run(capsys, "model", "campbell", "demo_sr", "--speeds", "2000,3600", "--modes", "3")
    assert code == 0
    assert "critical speeds" in out and "modes at rated speed" in out
    assert "cpm" in out and "damping (%)" in out


# --------------------------------------------------------------------------- errors, progress


def test_unknown_machine(capsys):
    code, out, err = run(capsys, "model", "info", "no_such_machine")
    assert code == 2 and out == ""
    assert err.startswith("spiralwatch: error:") and "no_such_machine" in err
    assert err.count("\n") == 1


def test_progress_only_on_a_terminal(capsys, monkeypatch):
    p = cli.Progress("x")
    p(1, 2)
    assert capsys.readouterr().err == ""

    class Tty:
        def __init__(self):
            self.text = ""

        def isatty(self):
            return True

        def write(self, s):
            self.text += s

        def flush(self):
            pass

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    with cli.Progress("chart") as p:
        p(1, 4)
        p(4, 4)
    assert "\rchart: 1/4" in tty.text and "4/4" in tty.text and tty.text.endswith("\r")


def test_subprocess_entry_point():
    env_cmd = [sys.executable, "-m", "monitor.cli", "model", "eig", "demo_sr", "--speeds", "3600", "--json"]
    res = subprocess.run(env_cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    doc = _no_nan(res.stdout)
    assert doc["schema"] == "spiralwatch.model.eig/1"
    res = subprocess.run([sys.executable, "-m", "monitor.cli", "model", "chart", "nope_machine"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 2
    assert "nope_machine" in res.stderr and "Traceback" not in res.stderr
    assert res.stdout == ""
