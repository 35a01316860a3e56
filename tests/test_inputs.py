"""Every bad input file is one clear error naming the file (issue 14): machine TOML,
ROSS TOML and matrix files that used to hang, allocate petabytes or raise RecursionError,
TypeError, IndexError or EOFError."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA

from model import load_machine
from model.errors import MachineFileError, SpiralwatchError
from model.machinefile import load_machine_file
from model.matrices import load_matrices
from model.ross import read_ross
from model.system import MAX_NODES
from model.tomlio import MAX_TOML_DEPTH, read_toml


def _write(tmp_path, text, name="m.toml"):
    f = tmp_path / name
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    return f


def _raises_quickly(fn, match, limit_s=5.0):
    t0 = time.perf_counter()
    with pytest.raises(MachineFileError, match=match) as info:
        fn()
    assert time.perf_counter() - t0 < limit_s
    return info.value


# --------------------------------------------------------------------------- machine TOML

BASE = ('[machine]\nname = "plain"\n[materials.s]\nE = 2e11\npoisson = 0.3\nrho = 7850\n'
        '[[shaft]]\nlength = 10.0\nod = 0.2\nmaterial = "s"\n'
        '[[bearing]]\nname = "A"\nz = 0\nkxx = 1e8\nkyy = 1e8\ncxx = 1e3\ncyy = 1e3\n'
        '[[bearing]]\nname = "B"\nz = 10\nkxx = 1e8\nkyy = 1e8\ncxx = 1e3\ncyy = 1e3\n')


@pytest.mark.parametrize("a,b,match", [
    ('material = "s"\n', 'material = "s"\nelements = 100000000\n', r"elements=100000000 must be <= 5000"),
    ('[[shaft]]', '[mesh]\nmax_element_length = 1e-7\n[[shaft]]', r"mesh would have 100000001 nodes, more than the 5000"),
    ("length = 10.0", "length = 1e300", r"length=1e\+300 m is beyond the 1000 m"),
    ("od = 0.2", "od = 1e300", r"od=1e\+300 m is beyond the 1000 m"),
])
def test_mesh_size_is_bounded(tmp_path, a, b, match):
    f = _write(tmp_path, BASE.replace(a, b, 1))
    err = _raises_quickly(lambda: load_machine(f), match)
    assert str(f) in str(err)


def test_the_largest_mesh_allowed_loads(tmp_path):
    """The bound is a bound, not a guess: exactly MAX_NODES nodes are accepted."""
    text = BASE.replace('material = "s"\n', f'material = "s"\nelements = {MAX_NODES - 1}\n', 1)
    rotor = load_machine_file(_write(tmp_path, text))
    assert rotor.n_nodes == MAX_NODES


@pytest.mark.parametrize("text,match", [
    ("a = " + "[" * 100_000 + "]" * 100_000, r"nested too deeply"),
    ("a = " + "[" * (MAX_TOML_DEPTH + 5) + "]" * (MAX_TOML_DEPTH + 5), rf"nested deeper than {MAX_TOML_DEPTH}"),
    ("a = " + "{b = " * 50_000 + "1" + "}" * 50_000, r"nested too deeply"),
    (b"\xff\xfe\x00binary", r"not UTF-8 text"),
    ("[machine\n", r"not valid TOML"),
])
@pytest.mark.parametrize("reader", [load_machine, load_machine_file, read_ross])
def test_bad_toml_is_a_machine_file_error(tmp_path, text, match, reader):
    f = _write(tmp_path, text)
    err = _raises_quickly(lambda: reader(f), match)
    assert str(f) in str(err)


def test_not_a_regular_file(tmp_path):
    with pytest.raises(MachineFileError, match="is not a regular file"):
        read_toml(tmp_path, "machine file")
    with pytest.raises(MachineFileError, match="is not a regular file"):
        read_toml("/dev/zero", "machine file")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(MachineFileError, match="is not a regular file"):  # and does not block
        load_machine(fifo)


def test_long_values_are_cut_in_messages(tmp_path):
    f = _write(tmp_path, BASE.replace("od = 0.2", 'od = "' + "x" * 100_000 + '"', 1))
    with pytest.raises(MachineFileError, match="must be a number") as info:
        load_machine(f)
    assert len(str(info.value)) < 400


def test_read_toml_can_raise_the_callers_error(tmp_path):
    class ConfigError(SpiralwatchError, ValueError):
        pass

    with pytest.raises(ConfigError, match=r"daemon config .*nothere.toml does not exist"):
        read_toml(tmp_path / "nothere.toml", "daemon config", ConfigError)


# --------------------------------------------------------------------------- ROSS TOML

ROSS = (DATA / "two_disk.ross.toml").read_text()


@pytest.mark.parametrize("edit,match", [
    (lambda t: t.replace("kxx = [ 1000000.0,]", 'kxx = "stiff"', 1), r"kxx='stiff' must be a number or a non-empty list"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = {a = 1}", 1), r"kxx=\{'a': 1\} must be a number or a non-empty list"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = [[1e6, 2e6]]", 1), r"kxx=\[\[1000000.0, 2000000.0\]\] must be a number or"),
    (lambda t: t.replace("kxx = [ 1000000.0,]", "kxx = []", 1), r"kxx=\[\] must be a number or a non-empty list"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 1e15\nscale_factor", 1), r"n=1e\+15 must be a whole number in 0\.\.5000"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 2.5\nscale_factor", 1), r"n=2.5 must be a whole number"),
    (lambda t: t.replace("n = 6\nscale_factor", "n = 1000000000000000\nscale_factor", 1), r"must be a whole number in 0\.\.5000"),
    (lambda t: t.replace("G_s = 81200000000.0", "Poisson = -1.0", 1), r"Poisson=-1 must be > -1"),
    (lambda t: t.replace("L = 0.25", "L = 1e300", 1), r"L=1e\+300 m must be <= 1000"),
])
def test_bad_ross_values_are_named(tmp_path, edit, match):
    text = edit(ROSS)
    assert text != ROSS
    f = _write(tmp_path, text, "bad.ross.toml")
    err = _raises_quickly(lambda: read_ross(f), match)
    assert "bad.ross.toml" in str(err)


# --------------------------------------------------------------------------- matrix files

NPZ = DATA / "two_disk.matrices.npz"


def _arrays():
    with np.load(NPZ) as d:
        return {k: d[k] for k in d.files}


def _save(tmp_path, arrays, name="m.npz"):
    f = tmp_path / name
    np.savez(f, **arrays)
    return f


@pytest.mark.parametrize("change,match", [
    (lambda a: a.update(M=np.array([[object()]], dtype=object)), r"array 'M' holds Python objects"),
    (lambda a: a.update(hotspot_names=np.array(["a", None], dtype=object)), r"'hotspot_names' holds Python objects"),
    (lambda a: a.update(M=a["M"].astype(str)), r"M has dtype <U\d+, expected real numbers"),
    (lambda a: a.update(K_R=a["K_R"].astype("S8")), r"K_R has dtype \|S8, expected real numbers"),
    (lambda a: a.update(speeds_rad_s=np.zeros(0)), r"speeds_rad_s must hold 1 to 1000 speeds"),
    (lambda a: a.update(speeds_rad_s=np.array([2.0, 1.0]), K_1=a["K_0"], D_1=a["D_0"]), r"strictly increasing"),
    (lambda a: a.update(M=np.zeros((3, 4))), r"M has shape \(3, 4\), expected square"),
    (lambda a: a.update(hotspot_nodes=np.array([0.5] * len(np.atleast_1d(a["hotspot_nodes"])))), r"hotspot_nodes has dtype float64, expected integers"),
    (lambda a: a.update(G=np.full_like(a["G"], np.inf)), r"G has non-finite entries"),
    (lambda a: a.pop("K_R"), r"missing array 'K_R'"),
])
def test_bad_arrays_are_named(tmp_path, change, match):
    arrays = _arrays()
    change(arrays)
    f = _save(tmp_path, arrays)
    with pytest.raises(MachineFileError, match=match) as info:
        load_matrices(f)
    assert str(f) in str(info.value)


def test_files_that_are_not_npz_archives(tmp_path):
    cases = {
        "empty.npz": (b"", r"is empty"),
        "single.npz": (None, r"is a single \.npy array, not an \.npz archive"),
        "text.npz": (b"M = [[1]]\n", r"is not an \.npz archive"),
        "cut.npz": (NPZ.read_bytes()[: NPZ.stat().st_size // 2], r"cannot read matrix file|not an \.npz archive"),
    }
    for name, (raw, match) in cases.items():
        f = tmp_path / name
        if raw is None:
            with f.open("wb") as fh:
                np.save(fh, np.eye(4))
        else:
            f.write_bytes(raw)
        with pytest.raises(MachineFileError, match=match):
            load_machine(f)
    with pytest.raises(MachineFileError, match="does not exist"):
        load_matrices(tmp_path / "nothere.npz")


def test_a_good_matrix_file_still_loads():
    system = load_matrices(NPZ)
    assert system.n == 28 and len(system.hotspots) >= 1


# --------------------------------------------------------------------------- recordings

def _csv_base(n=20):
    rows = ["time,probe,amplitude,phase,speed"]
    rows += [f"{1.7e9 + 10 * i},A,{10 + i},{20 + i},3000" for i in range(n)]
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize("bad,reason", [
    ('1.8e9,A,"12,3,3000', "a quoted field is not closed on its line"),
    ("1.8e9,A," + "9" * 200_000 + ",3,3000", "field larger than field limit"),
    ("1e300,A,1,1,1", "time out of range"),
    ("-1e300,A,1,1,1", "time out of range"),
    ("1.8e9,A,1e300,1,1", "amplitude too large"),
    ("1.8e9,A,1,1,1e9", "speed too large"),
])
def test_csv_bad_rows_are_counted_rejects(tmp_path, bad, reason):
    from monitor.io.csvfile import read_csv

    f = _write(tmp_path, _csv_base() + bad + "\n1.9e9,A,5,5,3000\n", "r.csv")
    rec = read_csv(f)
    assert len(rec.samples) == 21  # the row after the bad one is still read
    assert sum(rec.report.rejected.values()) == 1
    assert reason in json.dumps(rec.report.rejected) + json.dumps(rec.report.examples)


def test_write_csv_survives_times_datetime_cannot_hold(tmp_path):
    from monitor.io.csvfile import _iso_ms, read_csv, write_csv

    assert _iso_ms(1e300) == _iso_ms(-1e20) == _iso_ms(float("nan")) == ""
    from monitor.io.records import Sample

    rows = [Sample(1e12, "A", 1.0, 2.0, 3000.0, "good"), Sample(2e12, "A", 1.0, 2.0, 3000.0, "good")]
    write_csv(tmp_path / "o.csv", rows)
    assert read_csv(tmp_path / "o.csv").report.rejected == {"time out of range": 2}


def _crafted_mcap(path, payloads):
    from mcap.writer import Writer

    from monitor.io.records import TOPIC_VECTORS
    from monitor.io.schemas import BUILTIN_SCHEMAS, MESSAGE_ENCODING, SCHEMA_ENCODING

    name, schema = BUILTIN_SCHEMAS[TOPIC_VECTORS]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name=name, encoding=SCHEMA_ENCODING, data=json.dumps(schema).encode())
        cid = w.register_channel(topic=TOPIC_VECTORS, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        for k, data in enumerate(payloads):
            w.add_message(channel_id=cid, log_time=int(1.7e18) + k, publish_time=int(1.7e18) + k, data=data)
        w.finish()


def _vec(t, a=10.0, **kw):
    d = {"version": 1, "t_s": t, "probe": "A", "amplitude_um_pp": a, "phase_lag_deg": 20.0, "speed_rpm": 3000.0,
         "quality": "good"}
    d.update(kw)
    return json.dumps(d).encode()


def test_mcap_bad_messages_are_counted_and_the_file_stays_readable(tmp_path):
    from monitor.io.mcapfile import read_mcap

    bad = [b'{"a": ' + b"[" * 100_000 + b"]}", _vec(1.7e9 + 1, a=10**400), _vec(1e300), _vec(float("inf")),
           _vec(1.7e9 + 2, a=1e300), _vec(1.7e9 + 3, speed_rpm=-(10**30))]
    good = [_vec(1.7e9 + 10 + i) for i in range(5)]
    f = tmp_path / "bad.mcap"
    _crafted_mcap(f, bad + good)
    rec = read_mcap(f)
    assert len(rec.samples) == 5
    rej = rec.report.rejected
    assert rej.get("malformed message") == 2  # the nesting and the integer beyond the float range
    assert rej.get("time out of range") == 1 and rej.get("nan") == 1 and rej.get("amplitude too large") == 1
    assert "nested too deeply" in json.dumps(rec.report.examples)


def test_mcap_writer_refuses_times_out_of_range_clearly(tmp_path):
    from monitor.io.mcapfile import _ns
    from monitor.io.records import DataError

    for t in (1e300, -1.0, float("inf"), 2e10):
        with pytest.raises(DataError, match="MCAP"):
            _ns(t)
    assert _ns(1.5) == 1_500_000_000


def test_atomic_outputs_respect_the_umask(tmp_path):
    from monitor.io.atomic import atomic_path

    old = os.umask(0o027)
    try:
        with atomic_path(tmp_path / "o.txt") as t:
            Path(t).write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "o.txt").stat().st_mode & 0o777 == 0o640


@pytest.mark.parametrize("argv,match", [
    (["model", "campbell", "tg450", "--modes", "1000000"], "mode count 1000000 must be <= 200"),
    (["model", "chart", "tg450", "--workers", "100000"], "worker count 100000 must be <= 64"),
])
def test_option_bounds(argv, match, capsys):
    from monitor.cli import main

    assert main(argv) == 2
    assert match in capsys.readouterr().err


def test_whatif_pointing_at_a_binary_file(tmp_path, capsys):
    from monitor.cli import main

    rec = tmp_path / "r.csv"
    rec.write_text(_csv_base())
    f = _write(tmp_path, os.urandom(64) + b"\xff\xfe", "w.toml")
    assert main(["diagnose", str(rec), "--machine", "tg450", "--whatif", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "spiralwatch: error: modification file" in err and "not UTF-8" in err


# --------------------------------------------------------------------------- mutation properties

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from monitor.io.records import DataError  # noqa: E402

MUTATIONS = settings(max_examples=int(os.environ.get("SPIRALWATCH_PROPERTY_EXAMPLES", "25")), deadline=None,
                     derandomize=bool(os.environ.get("CI")), database=None,
                     suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@st.composite
def mutated(draw, base: bytes):
    """``base`` with bytes replaced, inserted or cut (the kinds of damage a file gets)."""
    b = bytearray(base)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "insert", "cut", "truncate"]))
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "flip" and b:
            b[i] = draw(st.integers(0, 255))
        elif op == "insert":
            b[i:i] = draw(st.sampled_from([b'"', b",", b"\n", b"[", b"{", b"=", b"1e999", b"-", b"\x00", b"nan",
                                           b"[" * 200, b"9" * 400, "é".encode()]))
        elif op == "cut":
            del b[i:i + draw(st.integers(1, 50))]
        else:
            del b[i:]
    return bytes(b)


CSV_BASE = _csv_base(8).encode()


@MUTATIONS
@given(data=mutated(CSV_BASE))
def test_csv_mutations_raise_only_data_error(tmp_path_factory, data):
    from monitor.io.csvfile import read_csv

    f = tmp_path_factory.mktemp("csv") / "r.csv"
    f.write_bytes(data)
    try:
        rec = read_csv(f)
    except DataError:
        return
    assert len(rec.samples) + sum(rec.report.rejected.values()) <= data.count(b"\n") + 1


def _mcap_base():
    buf = Path(tempfile.mkdtemp()) / "b.mcap"
    _crafted_mcap(buf, [_vec(1.7e9 + i) for i in range(6)])
    return buf.read_bytes()


@MUTATIONS
@given(data=mutated(_mcap_base()))
def test_mcap_mutations_raise_only_data_error(tmp_path_factory, data):
    from monitor.io.mcapfile import read_mcap

    f = tmp_path_factory.mktemp("mcap") / "r.mcap"
    f.write_bytes(data)
    try:
        read_mcap(f)
    except DataError:
        pass


MACHINE_BASE = BASE.encode()
ROSS_BASE = ROSS.encode()


@MUTATIONS
@given(data=st.one_of(mutated(MACHINE_BASE), mutated(ROSS_BASE)))
def test_toml_mutations_raise_only_machine_file_errors(tmp_path_factory, data):
    f = tmp_path_factory.mktemp("toml") / "m.toml"
    f.write_bytes(data)
    try:
        load_machine(f)
    except SpiralwatchError:  # MachineFileError, or ModelError/SolverError of an absurd but parseable machine
        pass


@MUTATIONS
@given(data=mutated(NPZ.read_bytes()), key=st.sampled_from(sorted(_arrays())),
       value=st.sampled_from(["drop", "empty", "str", "nan", "shape"]))
def test_npz_mutations_raise_only_machine_file_errors(tmp_path_factory, data, key, value):
    d = tmp_path_factory.mktemp("npz")
    (d / "bytes.npz").write_bytes(data)
    arrays = _arrays()
    if value == "drop":
        arrays.pop(key)
    else:
        arrays[key] = {"empty": np.zeros(0), "str": np.asarray(arrays[key]).astype(str),
                       "nan": np.full(np.shape(arrays[key]), np.nan), "shape": np.ones((2, 3))}[value]
    _save(d, arrays, "arrays.npz")
    for name in ("bytes.npz", "arrays.npz"):
        try:
            load_matrices(d / name)
        except SpiralwatchError:
            pass


# --------------------------------------------------------------------------- what the reader tells

def test_replay_reports_the_rows_rejected_while_reading(tmp_path, capsys):
    from monitor.apps.replay import replay, summary_text

    f = _write(tmp_path, _csv_base(30).replace("amplitude,phase", "amplitude_um_pp,phase_lag_deg")
               + "1.8e9,A,abc,1,3000\n", "r.csv")
    res = replay(f, out_dir=None, rrd=False, diagnose=False)
    assert res.n_samples == 30 and res.read_rejected == {"malformed row": 1}
    assert res.to_dict()["read_examples"]["malformed row"][0].startswith("row 32")
    assert "1 rejected while reading the file: malformed row 1 (row 32" in summary_text(res)


def test_unitless_and_negative_phase_columns_warn(tmp_path):
    from monitor.io.csvfile import UnitWarning, read_csv

    text = "time,probe,amplitude,phase,speed\n" + "".join(f"{1.7e9 + i},A,10,{-20 - i},3000\n" for i in range(4))
    with pytest.warns(UnitWarning) as got:
        read_csv(_write(tmp_path, text, "r.csv"))
    msgs = [str(w.message) for w in got]
    assert any("assumed um peak-to-peak" in m for m in msgs)
    assert any("assumed degrees of phase lag" in m for m in msgs)
    assert any("phase lead or signed phase" in m for m in msgs)
    import warnings as _w

    with _w.catch_warnings():
        _w.simplefilter("error")
        ok = text.replace("amplitude,phase", "amp (um pp),phase (deg lag)").replace(",-", ",")
        assert len(read_csv(_write(tmp_path, ok, "ok.csv")).samples) == 4


@pytest.mark.parametrize("layout", ["long", "wide"])
def test_csv_round_trip_keeps_the_metadata(tmp_path, layout):
    from monitor.io.csvfile import read_csv, write_csv
    from monitor.io.records import Metadata, ProbeInfo, Recording
    from monitor.io.mcapfile import samples_frame

    md = Metadata(machine="tg450", probes=(ProbeInfo("NDE X", z_m=11.3, angle_deg=45.0, kind="relative", bearing="NDE"),
                                           ProbeInfo("B", kind="absolute")),
                  start_time=1.6e9, source="historian export\nline 2", description="brushes in, 3600 rpm",
                  extra={"operator": "x", "n": 3})
    rows = [(1.6e9 + 10 * i, p, 10.0 + i, 20.0, 3600.0, "good") for i in range(3) for p in ("NDE X", "B")]
    rec = Recording(samples=samples_frame(rows), events=(), metadata=md, truth=None)
    write_csv(tmp_path / "r.csv", rec, layout=layout)
    back = read_csv(tmp_path / "r.csv")
    assert back.metadata == md
    assert len(back.samples) == 6


def test_an_unreadable_metadata_line_warns_and_is_ignored(tmp_path):
    from monitor.io.csvfile import METADATA_PREFIX, UnitWarning, read_csv

    text = METADATA_PREFIX + "{not json\n" + _csv_base().replace("amplitude,phase", "amplitude_um_pp,phase_lag_deg")
    with pytest.warns(UnitWarning, match="metadata comment line is unreadable"):
        rec = read_csv(_write(tmp_path, text, "r.csv"))
    assert len(rec.samples) == 20
