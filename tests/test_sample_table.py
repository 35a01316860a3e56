"""The readers' ``frame=False`` (a SampleTable of numpy columns, no pandas) against the default
DataFrame: the same samples, truth and phasor table for the diagnosis."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from monitor.diagnosis.observe import phasor_table
from monitor.io.csvfile import read_any
from monitor.io.mcapfile import write_mcap
from monitor.io.records import Event, Metadata, ProbeInfo, SampleTable, samples_frame

ROOT = Path(__file__).resolve().parents[1]


def _rows():
    rng = np.random.default_rng(3)
    rows = []
    for k in range(60):
        t = 1.7e9 + 20.0 * k
        for p in ("A", "B"):
            q = "good" if k % 7 else "suspect"
            rows.append((t, p, float(10 + rng.random()), float(360 * rng.random()), 3000.0 + (k > 30), q))
    rows[10], rows[11] = rows[11], rows[10]  # same time, swapped probes: ties keep their order
    return rows


def test_from_rows_sorts_as_the_dataframe():
    rows = _rows()
    rows = rows[40:] + rows[:40]  # out of time order
    tab = SampleTable.from_rows(rows)
    pd.testing.assert_frame_equal(tab.to_frame(), samples_frame(rows))
    assert len(tab) == len(rows)
    assert np.all(np.diff(tab.t_s) >= 0)
    empty = SampleTable.from_rows([])
    assert len(empty) == 0 and len(empty.to_frame()) == 0


@pytest.mark.parametrize("suffix", [".mcap", ".csv"])
def test_frame_false_reads_the_same(tmp_path, suffix):
    rows = _rows()
    md = Metadata(machine="demo", probes=(ProbeInfo("A"), ProbeInfo("B")), start_time=1.7e9)
    path = tmp_path / f"rec{suffix}"
    if suffix == ".mcap":
        truth = pd.DataFrame({"t_s": [1.7e9 + 100.0, 1.7e9 + 50.0], "alpha": [1e-4, 2e-4]})
        write_mcap(path, samples_frame(rows), events=[Event(1.7e9 + 30, "brushes_in")], metadata=md, truth=truth)
    else:
        from monitor.io.csvfile import write_csv
        from monitor.io.records import Recording

        write_csv(path, Recording(samples=samples_frame(rows), metadata=md))
    a, b = read_any(path), read_any(path, frame=False)
    assert isinstance(b.samples, SampleTable)
    pd.testing.assert_frame_equal(b.samples.to_frame(), a.samples)
    assert a.events == b.events and a.metadata == b.metadata
    assert a.report.to_dict() == b.report.to_dict()
    if a.truth is None:
        assert b.truth is None
    else:
        assert [r["t_s"] for r in b.truth] == a.truth["t_s"].tolist()
        pd.testing.assert_frame_equal(pd.DataFrame.from_records(list(b.truth)), a.truth)
    ta, tb = phasor_table(a.samples), phasor_table(b.samples)
    np.testing.assert_array_equal(ta[0], tb[0])
    np.testing.assert_array_equal(ta[1], tb[1])
    assert ta[2] == tb[2]
    np.testing.assert_array_equal(ta[3], tb[3])


def test_diagnose_imports_no_pandas():
    """``spiralwatch diagnose`` reads with frame=False: neither pandas nor pyarrow is imported."""
    code = ("import sys, runpy, io, contextlib\n"
            f"sys.argv = ['spiralwatch', 'diagnose', {str(ROOT / 'recordings' / 'speed_survey.mcap')!r}, '--json']\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        runpy.run_module('monitor.cli', run_name='__main__')\n"
            "    except SystemExit as e:\n        assert not e.code, e.code\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'pandas', 'pyarrow'}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip().splitlines()[-1] == "[]"
