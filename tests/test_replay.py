"""End to end: replay of every shipped recording, outputs read back and checked."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("CI", "true")  # rerun: no banner, no analytics files

from mcap.reader import make_reader  # noqa: E402

from monitor import cli  # noqa: E402
from monitor.apps.replay import replay
from monitor.sinks.topics import SCHEMAS  # noqa: E402

ROOT = Path(__file__).parents[1]
REC = ROOT / "recordings"
RERUN = Path(sys.executable).parent.parent / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" \
    / "site-packages" / "rerun_cli" / "rerun"

# recording, machine, expected (location kind, mechanism, direction) or None for no spiral
CASES = [
    ("paper_test_3600rpm.mcap", "tg450", ("slip rings", "velocity", "forward")),
    ("speed_survey.mcap", "tg450", ("slip rings", "velocity", "forward")),
    ("modified_3600rpm.mcap", "tg450-modified", "small"),
    ("long_steady_no_spiral.mcap", "tg450", None),
    ("displacement_backward.mcap", "compressor_seal", ("seal", "displacement", "backward")),
]


def _rerun_bin():
    import shutil

    return str(RERUN) if RERUN.exists() else shutil.which("rerun")


@pytest.mark.parametrize("name,machine,expected", CASES)
def test_replay_shipped_recording(tmp_path, name, machine, expected):
    res = replay(REC / name, machine=machine, out_dir=tmp_path)
    # the MCAP output: the input plus estimates, states, alarms, diagnosis, each with a schema
    with open(res.outputs["mcap"], "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}
    schemas = {summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert topics["/vibration/1x"] == res.n_samples > 100
    assert topics["/spiralwatch/estimate"] > 0
    assert {SCHEMAS[t][0] for t in ("/spiralwatch/estimate",)} <= schemas
    # the rerun recording passes `rerun rrd verify`
    rerun = _rerun_bin()
    assert rerun, "rerun CLI not found"
    out = subprocess.run([rerun, "rrd", "verify", str(res.outputs["rrd"])], capture_output=True, text=True,
                         env={**os.environ, "CI": "true"})
    assert out.returncode == 0, out.stderr
    confirmed = [a for a in res.alarms if a.kind == "confirmed"]
    if expected == "small":  # after the modification: at most a small spiral, never a runaway
        assert res.final is None or res.final.growth != "growing" or res.final.state != "spiral confirmed" \
            or max(abs(res.final.rotating_um)) < 10.0
        return
    if expected is None:  # a week without a hot spot: no spiral confirmed, nothing diagnosed
        assert not confirmed, [str(a) for a in confirmed]
        assert res.diagnosis is None or not res.diagnosis.identifiable
        return
    kind, mechanism, direction = expected
    assert confirmed and confirmed[0].estimate.direction == direction
    assert topics["/spiralwatch/alarms"] >= 1 and topics["/spiralwatch/diagnosis"] == 1
    d = res.diagnosis.to_dict()
    assert d["identifiable"], d["reason"]
    assert d["answer"]["mechanism"] == mechanism and d["answer"]["direction"] == direction
    assert kind in (d["answer"]["kind"] or "")


def test_replay_cli_json(tmp_path, capsys):
    code = cli.main(["replay", str(REC / "displacement_backward.mcap"), "--machine", "compressor_seal",
                     "--out", str(tmp_path), "--no-rrd", "--json"])
    import json

    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["schema"] == "spiralwatch.replay/1"
    assert doc["outputs"]["mcap"].endswith(".replay.mcap") and "rrd" not in doc["outputs"]


def test_replay_cli_errors(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["replay", "--speed", "fast"]) == 2


def test_modification_makes_the_spiral_small():
    """The paper's fix: the same test on tg450-modified moves the 1x vector far less."""
    from monitor.io.csvfile import read_any

    import numpy as np

    def excursion(name):  # largest movement of any probe's 1x vector from its start, um
        df = read_any(REC / name).samples
        out = 0.0
        for _, g in df.groupby("probe"):
            z = 0.5 * g["amplitude_um_pp"].to_numpy() * np.exp(-1j * np.deg2rad(g["phase_lag_deg"].to_numpy()))
            out = max(out, float(np.max(np.abs(z - z[:20].mean()))))
        return out

    assert excursion("modified_3600rpm.mcap") < 0.3 * excursion("paper_test_3600rpm.mcap")


def test_replay_says_why_a_csv_without_machine_is_not_diagnosed(tmp_path, capsys):
    code = cli.main(["replay", str(REC / "paper_test_3600rpm.csv"), "--out", str(tmp_path), "--no-rrd"])
    out = capsys.readouterr().out
    assert code == 0 and "diagnosis skipped: no machine" in out and "--machine" in out


def test_diagnose_takes_the_machine_from_the_metadata(capsys):
    import json

    code = cli.main(["diagnose", str(REC / "displacement_backward.mcap"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["machine"] == "compressor_seal"
    assert cli.main(["diagnose", str(REC / "paper_test_3600rpm.csv")]) == 2
    assert "names no machine" in capsys.readouterr().err


def test_convert_to_csv_does_not_claim_events(tmp_path, capsys):
    out = tmp_path / "d.csv"
    assert cli.main(["convert", str(REC / "displacement_backward.mcap"), str(out)]) == 0
    cap = capsys.readouterr()
    assert "4 events" in cap.err and "were not written" in cap.err
    assert "events" not in cap.out and "8436 samples" in cap.out
