"""False alarms on a machine without a spiral that a dropout used to cause (issue 12).

A vector oscillating along a line (load cycles) that reverses inside a 518 s dropout: a
spiral fit may turn round inside the dropout, the alias of the reversal. Short at the
regime's slow rate, the dropout was not counted as one, so the rotation was counted as
seen across it: "spiral confirmed" (and a phase-convention data alarm) on a quiet
machine. tests/data/line_reversal_in_dropout.csv is 1.2 h of the benchmark's stream
"cycles, daily, dropouts" (seed 101, 2 probes, 10 s; every motion along a line per probe).

Two more recordings (tests/data/README.md) of 2-day no-spiral streams made like the
benchmark's, which raised a rotation alarm before: a ramp fitted as a rotation decaying
several times faster than it turned, and a probe coming back after an outage with an
offset, where the H0 fit sat in a worse local minimum and made z 13 of a 2.3.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from monitor.io.records import Sample
from monitor.tracking.quality import opposite_probes
from monitor.tracking.tracker import SpiralTracker

DATA = Path(__file__).parent / "data" / "line_reversal_in_dropout.csv"


def _replay(name):
    rows = list(csv.DictReader((Path(__file__).parent / "data" / name).open()))
    tr = SpiralTracker()
    for r in rows:
        tr.update(Sample(float(r["t_s"]), r["probe"], float(r["amplitude_um_pp"]), float(r["phase_lag_deg"]),
                         float(r["speed_rpm"]), r.get("quality", "good")))
    assert tr.counters["samples"] + sum(tr.counters["rejected"].values()) == len(rows)
    return tr, rows


def test_a_line_motion_reversing_in_a_dropout_raises_no_alarm():
    rows = list(csv.DictReader(DATA.open()))
    tr = SpiralTracker()
    for r in rows:
        tr.update(Sample(float(r["t_s"]), r["probe"], float(r["amplitude_um_pp"]), float(r["phase_lag_deg"]),
                         float(r["speed_rpm"])))
    t = [float(r["t_s"]) for r in rows]
    assert max(np.diff(sorted(t))) > 500  # the dropout is in the data
    assert tr.counters["samples"] == len(rows)
    assert not [a for a in tr.alarms if a.kind in ("suspected", "confirmed", "data")], tr.alarms


def test_opposite_probes_does_not_infer_a_direction_across_a_dropout():
    """Probe 0 turns forward throughout; probe 1 moves out along a line and back, the
    turnaround inside a dropout of 1/3 turn: only probe 0 has a direction."""
    rng = np.random.default_rng(3)
    lam = complex(0.0, 2 * math.pi / 1200)
    t = np.arange(0.0, 1800.0, 10.0)
    t = t[(t < 600) | (t >= 1000)]
    line = np.exp(0.6j) * np.where(t < 800, t, 1600 - t) / 100.0  # out, and back after the dropout
    Z = np.stack([20 + 5 * np.exp(lam * t), 10 + line], 1) + 0.05 * (rng.standard_normal((t.size, 2))
                                                                     + 1j * rng.standard_normal((t.size, 2)))
    T = np.repeat(t[:, None], 2, 1)
    W = np.full(Z.shape, 1 / 0.005)
    fwd, bwd = opposite_probes(T, Z, W, 0.0, lam, threshold=30.0)
    assert fwd == [0] and bwd == []


def test_a_ramp_fitted_as_a_fast_decaying_rotation_raises_no_suspicion():
    """quiet_ramps_cycles.csv: at 11.6 h a ramp starting inside the regime was fitted as a
    372 min rotation decaying 3.7 times faster than it turned (z 4.8): "rotation suspected"."""
    tr, _ = _replay("quiet_ramps_cycles.csv")
    assert [a.kind for a in tr.alarms if a.kind in ("suspected", "confirmed")] == []


def test_a_probe_back_with_an_offset_raises_no_alarm():
    """probe_back_offset.csv: P0 is silent for 3.2 h and comes back 6 um away. The refit
    right after gave z 13.2 ("spiral confirmed", backward, 450 min) because the H0 fit,
    started from its previous lambda, sat in a local minimum; H0 at H1's onset gives z 2.3."""
    tr, rows = _replay("probe_back_offset.csv")
    t0 = [float(r["t_s"]) for r in rows if r["probe"] == "P0"]
    assert max(np.diff(t0)) > 3 * 3600  # the outage is in the data
    assert [a for a in tr.alarms if a.kind == "probe" and "P0 back" in a.reason]  # P0 came back
    assert [a.kind for a in tr.alarms if a.kind in ("suspected", "confirmed")] == []
