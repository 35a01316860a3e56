"""A machine that moves partition takes its tracker with it: the new owner adopts the newest
checkpointed state of the machine from the other daemons' checkpoint directories
(``[daemon] adopt_from``, by default the other partitions of a ``"{partition}"``
checkpoint_dir; monitor/apps/daemon/checkpoint.py)."""

from __future__ import annotations

import asyncio
import json

from monitor.apps.daemon import checkpoint as dcheckpoint
from monitor.apps.daemon import config as dconfig
from monitor.apps.daemon import core as dm
from test_daemon import _toml, _until

T0 = 1.75e9
BODY = """
[daemon]
checkpoint_dir = "state-{{partition}}"
flush_interval_s = 0.05
partition = "{partition}"
[limits]
machine_rate = 0
[[machine]]
name = "M1"
probes = ["X", "Y"]
[[machine]]
name = "M2"
probes = ["X", "Y"]
[[sources.tail]]
path = "in/m1.csv"
machine = "M1"
poll_interval_s = 0.02
[sinks.mcap]
dir = "rec-{{partition}}"
"""


def _row(k, probe):
    return f"{T0 + 10 * k:.3f},{probe},{20 + 0.1 * k},{(3 * k) % 360},3000\n"


def test_a_moved_machine_continues_from_the_old_owners_checkpoint(tmp_path):
    assert dconfig.partition_of("M1", 2) == 1 and dconfig.partition_of("M2", 2) == 0
    (tmp_path / "in").mkdir()
    csv = tmp_path / "in" / "m1.csv"
    one = dconfig.load_config(_toml(tmp_path, BODY.format(partition="0 of 1"), name="one.toml"))  # owns M1, M2
    two = dconfig.load_config(_toml(tmp_path, BODY.format(partition="1 of 2"), name="two.toml"))  # owns M1
    assert two.adopt_from == (str(tmp_path / "state-*"),) and two.checkpoint_dir == tmp_path / "state-1"

    async def run(cfg, n_rows):
        d = dm.Daemon(cfg)
        await d.start()
        try:
            await _until(lambda: d.machines["M1"].accepted == n_rows, what=f"{n_rows} samples")
        finally:
            await d.shutdown()
        return d

    csv.write_text("time,probe,amplitude (um pp),phase (deg lag),speed\n" + "".join(_row(k, p) for k in range(30) for p in "XY"))
    asyncio.run(run(one, 60))
    old = dcheckpoint.read_machine_state(tmp_path / "state-0", "M1")
    assert old is not None and old["last_t"]["X"] == T0 + 290
    # repartitioned: M1 now belongs to partition 1 of 2, a new daemon with its own (empty) state dir
    csv.write_text("time,probe,amplitude (um pp),phase (deg lag),speed\n")  # nothing new yet: the state must be the old one
    d = asyncio.run(run(two, 0))
    assert d.ck_stats.get("adopted") == 1 and d.machines["M1"].restored_clean
    new = dcheckpoint.read_machine_state(tmp_path / "state-1", "M1")
    assert json.dumps(new["tracker"], sort_keys=True) == json.dumps(old["tracker"], sort_keys=True)
    assert new["last_t"] == old["last_t"]  # resent samples up to there are "already recorded"


def test_the_newest_state_wins_and_the_own_dir_is_never_adopted(tmp_path):
    for name, t in (("state-0", 100.0), ("state-1", 300.0), ("state-2", 200.0)):
        d = tmp_path / name
        (d / "machines").mkdir(parents=True)
        dcheckpoint.write_json_atomic(d / "machines" / "M1.json", {"tracker": {"n": t}, "last_t": {"X": t}})
        dcheckpoint.write_json_atomic(d / "checkpoint.json", {"schema": dcheckpoint.CHECKPOINT_SCHEMA, "machines": {
            "M1": {"file": "machines/M1.json"}}})
    (tmp_path / "state-3").mkdir()  # no checkpoint: skipped
    (tmp_path / "state-4").mkdir()
    (tmp_path / "state-4" / "checkpoint.json").write_text("{broken")  # unreadable: skipped (logged)
    st, where = dcheckpoint.adoptable_state([str(tmp_path / "state-*")], tmp_path / "state-2", "M1")
    assert where == tmp_path / "state-1" and st["tracker"] == {"n": 300.0}
    st, where = dcheckpoint.adoptable_state([str(tmp_path / "state-*")], tmp_path / "state-1", "M1")
    assert where == tmp_path / "state-2"
    assert dcheckpoint.adoptable_state([str(tmp_path / "state-*")], tmp_path / "state-1", "M9") is None
