"""Slow roll in the daemon: given vectors subtracted from every sample, recorded in the MCAP metadata."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from monitor.apps.daemon import config as dconfig
from monitor.apps.daemon import core as dm
from monitor.io.mcapfile import read_mcap
from test_daemon import _inproc_config


def _cfg(tmp_path, slow_roll):
    return _inproc_config(tmp_path, f"""
[[machine]]
name = "TG1"
probes = ["X", "Y"]
slow_roll = "{slow_roll}"
[sources.tcp]
host = "127.0.0.1"
port = 0
[sinks.mcap]
dir = "rec"
""")


def test_daemon_subtracts_and_records_the_slow_roll(tmp_path):
    cfg = _cfg(tmp_path, "X=4@90")
    assert cfg.machines[0].slow_roll["X"].amplitude_um_pp == 4.0
    t0 = time.time() - 100.0

    async def run():
        d = dm.Daemon(cfg)
        await d.start()
        try:
            for k in range(5):
                for probe in ("X", "Y"):
                    assert d.process({"machine": "TG1", "t": t0 + k, "probe": probe, "amplitude_um_pp": 10.0,
                                      "phase_lag_deg": 90.0, "speed_rpm": 3000.0}, "test")
        finally:
            await d.shutdown()

    asyncio.run(run())
    files = sorted((tmp_path / "rec").rglob("*.mcap"))
    assert files
    rec = read_mcap(files[0])
    assert rec.metadata.extra["slow_roll"]["X"]["phase_lag_deg"] == 90.0
    s = rec.samples
    np.testing.assert_allclose(s[s["probe"] == "X"]["amplitude_um_pp"], 6.0)  # 10 at 90 minus 4 at 90
    np.testing.assert_allclose(s[s["probe"] == "Y"]["amplitude_um_pp"], 10.0)


@pytest.mark.parametrize("text,match", [("Z=1@2", "probe 'Z' is not one of X, Y"), ("X=1", "NAME=AMPLITUDE@PHASE")])
def test_daemon_slow_roll_config_errors(tmp_path, text, match):
    with pytest.raises(dconfig.DaemonConfigError, match=match):
        _cfg(tmp_path, text)
