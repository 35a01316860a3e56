"""Recording I/O: MCAP and CSV round trips, validation, truncated files, the CLI."""

from __future__ import annotations

import json
import math
import shutil
import struct

import numpy as np
import pandas as pd
import pytest
from mcap.reader import NonSeekingReader, make_reader

from monitor import cli
from monitor.io.csvfile import read_csv, write_csv
from monitor.io.mcapfile import BUILTIN_SCHEMAS, McapSink, ReadCounter, iter_messages, iter_samples, read_mcap, write_mcap
from monitor.io.recover import recover_mcap
from monitor.io.records import (
    SAMPLE_COLUMNS,
    TOPIC_EVENTS,
    TOPIC_METADATA,
    TOPIC_STATE,
    TOPIC_TRUTH,
    TOPIC_VECTORS,
    DataError,
    Event,
    Metadata,
    ProbeInfo,
    Sample,
)

T0 = 1.77e9  # 2026-02-01
PROBES = ("DE X", "DE Y", "NDE X", "NDE Y")
META = Metadata("demo_sr", tuple(ProbeInfo(p, z_m=0.3, angle_deg=45.0 + 90 * (i % 2)) for i, p in enumerate(PROBES)),
                source="test", description="unit test", extra={"seed": 1, "q": 1e-3})


def make_samples(n_times=50, probes=PROBES, seed=0, irregular=False):
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.5, 20.0, n_times) if irregular else np.full(n_times, 10.0)
    t = T0 + np.cumsum(dt) + rng.uniform(0, 1e-3, n_times)  # not round: exactness matters
    rows = {"t_s": np.repeat(t, len(probes)), "probe": list(probes) * n_times,
            "amplitude_um_pp": rng.uniform(5, 80, n_times * len(probes)),
            "phase_lag_deg": rng.uniform(0, 360, n_times * len(probes)),
            "speed_rpm": np.repeat(3000.0 + np.floor(np.arange(n_times) / 7), len(probes)),
            "quality": ["good"] * (n_times * len(probes))}
    df = pd.DataFrame(rows)
    df.loc[3, "quality"] = "suspect"
    return df


def messages(path):
    """(topic, log_time, data) of every message, via mcap's own reader."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]


def run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------- MCAP round trip


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_round_trip_is_exact(tmp_path, compression):
    df = make_samples()
    events = [Event(T0 + 5, "brushes_in", None, "brushes in"), Event(T0 + 100, "load", 310.5),
              Event(T0 + 200, "operator", float("nan"), "note")]
    truth = pd.DataFrame({"t_s": df["t_s"].unique()[::5]})
    truth["omega_rad_s"] = np.linspace(1e-3, 2e-3, len(truth))
    truth["mode"] = "forward"
    truth["n"] = np.arange(len(truth))
    truth.loc[1, "omega_rad_s"] = np.nan
    path = tmp_path / "rec.mcap"
    n = write_mcap(path, df, events=events, metadata=META, truth=truth, compression=compression, chunk_size=2048)
    msgs = messages(path)
    assert n == len(msgs)
    rec = read_mcap(path)
    pd.testing.assert_frame_equal(rec.samples, df)
    assert list(rec.samples.columns) == list(SAMPLE_COLUMNS)
    assert rec.metadata == META
    assert rec.events[:2] == tuple(events[:2]) and math.isnan(events[2].value) and rec.events[2].value is None
    pd.testing.assert_frame_equal(rec.truth, truth)
    assert rec.report.accepted == len(df) and rec.report.rejected == {} and not rec.report.truncated
    topics = [m[0] for m in msgs]
    assert topics[0] == TOPIC_METADATA and topics.count(TOPIC_METADATA) == 1
    assert topics.count(TOPIC_STATE) == df["speed_rpm"].nunique() + 1  # speed changes + the load event
    for topic, lt, data in msgs:
        d = json.loads(data)
        if "t_s" in d:
            assert lt == int(d["t_s"] * 1e9)


def test_samples_iterable_and_streaming_reader(tmp_path):
    df = make_samples(10)
    samples = [Sample(*r) for r in df.itertuples(index=False)]
    path = tmp_path / "s.mcap"
    write_mcap(path, samples, metadata=META)
    counter = ReadCounter("s")
    got = list(iter_samples(path, report=counter))
    assert got == samples
    assert counter.report().accepted == len(samples) and counter.topics[TOPIC_VECTORS] == len(samples)
    kinds = [type(obj).__name__ for _t, _tt, obj in iter_messages(path)]
    assert kinds[0] == "Metadata" and kinds.count("Sample") == len(samples)


# --------------------------------------------------------------------------- JSON schemas

_JSON_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,),
               "object": (dict,), "array": (list,), "null": (type(None),)}


def conforms(schema, value, where="$"):
    """Tiny JSON-schema check: type, const, enum, required, properties, items."""
    types = schema.get("type")
    if types is not None:
        types = types if isinstance(types, list) else [types]
        ok = any(isinstance(value, _JSON_TYPES[t]) and not (t in ("number", "integer") and isinstance(value, bool))
                 for t in types)
        assert ok, f"{where}: {value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"], where
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for k in schema.get("required", []):
            assert k in value, f"{where}: required field {k!r} missing"
        props = schema.get("properties", {})
        for k, v in value.items():
            if k in props:
                conforms(props[k], v, f"{where}.{k}")
            elif isinstance(schema.get("additionalProperties"), dict):
                conforms(schema["additionalProperties"], v, f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            conforms(schema["items"], v, f"{where}[{i}]")


def test_json_schemas_describe_every_message(tmp_path):
    df = make_samples(20)
    path = tmp_path / "rec.mcap"
    truth = pd.DataFrame({"t_s": df["t_s"].unique(), "h": 1.5, "tag": "x"})
    write_mcap(path, df, events=[Event(T0 + 1, "speed", 3001.0)], metadata=META, truth=truth)
    seen = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.schemas) == len(BUILTIN_SCHEMAS)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            name, builtin = BUILTIN_SCHEMAS[channel.topic]
            assert schema.name == name and name.startswith("spiralwatch.")
            js = json.loads(schema.data)
            assert js == builtin and js["properties"]["version"]["const"] == 1
            conforms(js, json.loads(message.data), channel.topic)
            seen.add(channel.topic)
    assert seen == set(BUILTIN_SCHEMAS)


def test_checker_catches_a_bad_message():
    schema = BUILTIN_SCHEMAS[TOPIC_VECTORS][1]
    good = {"version": 1, "t_s": 1.0, "probe": "A", "amplitude_um_pp": 1.0, "phase_lag_deg": 2.0,
            "speed_rpm": 3.0, "quality": "good"}
    conforms(schema, good)
    for bad in ({**good, "amplitude_um_pp": "1"}, {k: v for k, v in good.items() if k != "probe"},
                {**good, "quality": "fine"}):
        with pytest.raises(AssertionError):
            conforms(schema, bad)


# --------------------------------------------------------------------------- streaming sink


def test_sink_flushes_so_a_crash_keeps_the_data(tmp_path):
    path = tmp_path / "live.mcap"
    df = make_samples(30)
    samples = [Sample(*r) for r in df.itertuples(index=False)]
    est_schema = {"type": "object", "properties": {"t_s": {"type": "number"}, "omega": {"type": "number"}},
                  "required": ["t_s", "omega"]}
    with McapSink(path, META, compression="zstd", chunk_size=1 << 20, flush_interval_s=None) as sink:
        sink.register("/estimates", "spiralwatch.Estimate", est_schema)
        for s in samples[:60]:
            sink.write_sample(s)
        sink.write_event(Event(samples[59].t, "brushes_out"))
        sink.write("/estimates", "spiralwatch.Estimate", {"t_s": samples[59].t, "omega": np.float64(0.5)},
                   samples[59].t)
        sink.flush()
        crash = tmp_path / "crash.mcap"
        shutil.copy(path, crash)  # what a crash right now would leave
        for s in samples[60:]:
            sink.write_sample(s)  # still in memory
        with pytest.raises(DataError):
            sink.register("/estimates", "other.Name", est_schema)
    rec = read_mcap(crash)
    assert rec.report.truncated and "did not close" in rec.report.lost
    assert [Sample(*r) for r in rec.samples.itertuples(index=False)] == samples[:60]
    assert [e.kind for e in rec.events] == ["brushes_out"]
    full = read_mcap(path)
    assert not full.report.truncated and len(full.samples) == len(samples)
    est = [obj for topic, _t, obj in iter_messages(path) if topic == "/estimates"]
    assert est == [{"t_s": samples[59].t, "omega": 0.5}]
    with open(path, "rb") as f:
        names = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "spiralwatch.Estimate" in names


# --------------------------------------------------------------------------- truncated files


def top_level_records(data):
    """(opcode, start, end) of the top-level records of an MCAP file."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        out.append((op, pos, pos + 9 + ln))
        if op == 0x02:
            break
        pos += 9 + ln
    return out


def nonseeking_prefix(path):
    out = []
    with open(path, "rb") as f:
        try:
            for _s, c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((c.topic, m.log_time, m.data))
        except Exception:  # noqa: BLE001 - the break
            pass
    return out


@pytest.fixture(scope="module")
def big_recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("trunc")
    df = make_samples(2500)  # 10 000 samples
    path = d / "full.mcap"
    write_mcap(path, df, events=[Event(T0 + 300, "brushes_in")], metadata=META, chunk_size=4096)
    return path, df, messages(path)


def _cuts(data):
    recs = top_level_records(data)
    chunks = [(s, e) for op, s, e in recs if op == 0x06]
    data_end = next(s for op, s, e in recs if op == 0x0F)
    mid = chunks[len(chunks) // 2]
    return {"inside magic": 5, "mid first chunk": (chunks[0][0] + chunks[0][1]) // 2,
            "mid chunk": (mid[0] + mid[1]) // 2, "chunk header": mid[0] + 4,
            "after chunk": mid[1], "after message index": chunks[len(chunks) // 2 + 1][0],
            "at data end": data_end, "mid summary": (data_end + len(data)) // 2, "one byte short": len(data) - 1}


def test_truncated_mcap_yields_every_message_before_the_break(tmp_path, big_recording):
    path, df, full = big_recording
    data = path.read_bytes()
    chunk_ends = [e for op, _s, e in top_level_records(data) if op == 0x06]
    for label, cut in _cuts(data).items():
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        rec = read_mcap(cut_path)
        rep = rec.report
        assert rep.truncated, label
        assert rep.lost and "Traceback" not in rep.lost
        # every sample the truncated file holds is a prefix of the original, in order
        n = len(rec.samples)
        pd.testing.assert_frame_equal(rec.samples, df.iloc[:n].reset_index(drop=True), obj=label)
        theirs = nonseeking_prefix(cut_path)  # mcap's own reader, up to its exception
        assert n >= sum(t == TOPIC_VECTORS for t, _lt, _d in theirs), label
        if cut >= chunk_ends[-1]:
            assert n == len(df), label  # every chunk intact: no sample lost
        if label != "inside magic":
            assert ("last good message at log time" in rep.lost or "no message could be read" in rep.lost), label
            assert any(w in rep.lost for w in ("could not be read", "did not close", "all ")), label
        # recover: a valid file with the same messages
        out = tmp_path / f"rec{cut}.mcap"
        rr = recover_mcap(cut_path, out)
        assert rr.truncated and rr.lost == rep.lost
        with open(out, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics.message_count == rr.accepted
        ours = messages(out)
        assert ours == full[:len(ours)] and len(ours) >= len(theirs), label
        assert rr.accepted == len(ours)
        back = read_mcap(out)
        assert not back.report.truncated
        pd.testing.assert_frame_equal(back.samples, rec.samples)
        assert {s.name for s in summary.schemas.values()} <= {v[0] for v in BUILTIN_SCHEMAS.values()}


def test_mid_chunk_cut_salvages_complete_messages_of_an_uncompressed_chunk(tmp_path):
    df = make_samples(400)
    path = tmp_path / "big.mcap"
    write_mcap(path, df, metadata=META, compression="none", chunk_size=1 << 20)  # one chunk
    data = path.read_bytes()
    (s, e), = [(s, e) for op, s, e in top_level_records(data) if op == 0x06]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:(s + e) // 2])
    rec = read_mcap(cut)
    assert 0.4 * len(df) < len(rec.samples) < 0.6 * len(df)
    pd.testing.assert_frame_equal(rec.samples, df.iloc[:len(rec.samples)].reset_index(drop=True))
    assert "salvaged" in rec.report.lost and rec.metadata == META


def test_not_mcap_and_empty_files_are_clear_errors(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_text("time,probe\n")
    with pytest.raises(DataError, match="not an MCAP file"):
        read_mcap(bad)
    bad.write_bytes(b"")
    with pytest.raises(DataError, match="empty"):
        read_mcap(bad)


# --------------------------------------------------------------------------- validation


BAD_ROWS = [  # (t offset, probe, A, phi, speed, reason)
    (1, "DE X", float("nan"), 10.0, 3000.0, "nan"),
    (2, "DE X", -1.0, 10.0, 3000.0, "negative amplitude"),
    (3, "DE X", 10.0, 360.5, 3000.0, "phase out of range"),
    (4, "DE X", 10.0, 360.0, 3000.0, "phase out of range"),
    (5, "BRG 9", 10.0, 10.0, 3000.0, "unknown probe"),
    (6, "DE X", 10.0, 10.0, float("inf"), "nan"),
]


def bad_frame():
    rows = [(T0 + 0, "DE X", 10.0, 10.0, 3000.0, "good")]
    reasons = []
    for dt, p, a, ph, sp, why in BAD_ROWS:
        rows.append((T0 + dt, p, a, ph, sp, "good"))
        reasons.append(why)
    rows.append((T0 + 10, "DE X", 11.0, 10.0, 3000.0, "good"))
    rows.append((T0 + 10, "DE X", 11.0, 10.0, 3000.0, "good"))  # exact duplicate
    reasons.append("duplicate")
    rows.append((T0 + 8, "DE X", 12.0, 10.0, 3000.0, "good"))  # back in time
    reasons.append("time backwards")
    rows.append((T0 + 11, "DE Y", 12.0, 359.999, 3000.0, "good"))
    return pd.DataFrame(rows, columns=list(SAMPLE_COLUMNS)), reasons


def expected_counts(reasons):
    out = {}
    for r in reasons:
        out[r] = out.get(r, 0) + 1
    return out


def test_mcap_reader_rejects_and_counts_bad_samples(tmp_path):
    df, reasons = bad_frame()
    path = tmp_path / "bad.mcap"
    write_mcap(path, df, metadata=META)
    rec = read_mcap(path)
    rep = rec.report
    assert rep.rejected == expected_counts(reasons)
    assert rep.accepted == 3 and rep.accepted + rep.n_rejected == len(df)
    assert rep.examples["negative amplitude"] == ["message 5"]  # metadata, state, good, nan, negative
    assert "phase out of range" in rep.summary()
    # an explicit probe list overrides the metadata's
    rec2 = read_mcap(path, probes=["DE X", "DE Y", "BRG 9"])
    assert "unknown probe" not in rec2.report.rejected and rec2.report.accepted == 4


def test_csv_reader_rejects_and_counts_bad_samples(tmp_path):
    df, reasons = bad_frame()
    path = tmp_path / "bad.csv"
    write_csv(path, df)
    rec = read_csv(path, probes=PROBES)
    assert rec.report.rejected == expected_counts(reasons)
    assert rec.report.examples["nan"] == ["row 3", "row 8"] and rec.report.accepted == 3


def test_csv_malformed_rows_have_row_numbers(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text(
        "time,probe,amplitude,phase,speed\n"           # row 1
        "2026-03-01T10:00:00,DE X,10,20,3000\n"        # 2 ok
        "2026-03-01T10:00:01,DE X,10,20\n"             # 3 too few fields
        "2026-03-01T10:00:02,DE X,ten,20,3000\n"       # 4 not a number
        "yesterday,DE X,10,20,3000\n"                  # 5 bad time
        "\n"                                           # 6 blank: skipped
        "2026-03-01T10:00:03,DE X,10,20,3000,extra\n"  # 7 too many
        "2026-03-01T10:00:04,,10,20,3000\n"            # 8 no probe
        "2026-03-01T10:00:05,DE X,11,21,3000\n")       # 9 ok
    rep = read_csv(path).report
    assert rep.accepted == 2 and rep.rejected == {"malformed row": 5}
    assert [e.split(" (")[0] for e in rep.examples["malformed row"]] == ["row 3", "row 4", "row 5", "row 7", "row 8"]
    assert "'ten' is not a number" in rep.examples["malformed row"][1]


# --------------------------------------------------------------------------- CSV layouts


@pytest.mark.parametrize("layout", ["long", "wide"])
def test_csv_round_trip_is_exact(tmp_path, layout):
    df = make_samples(40, irregular=True)
    df = df.drop(index=[5, 6, 17]).reset_index(drop=True)  # irregular per probe too
    path = tmp_path / f"{layout}.csv"
    write_csv(path, df, layout=layout)
    rec = read_csv(path)
    pd.testing.assert_frame_equal(rec.samples, df)
    assert rec.report.n_rejected == 0 and not rec.report.truncated
    head = path.read_text().splitlines()[0]
    if layout == "long":
        assert head == "time,t_s,probe,amplitude_um_pp,phase_lag_deg,speed_rpm,quality"
        assert path.read_text().splitlines()[1].split(",")[0].endswith("Z")
    else:
        assert head.startswith("time,t_s,speed_rpm,DE X_amplitude_um_pp,DE X_phase_lag_deg,DE X_quality")


def test_iso_timestamps_with_and_without_timezone(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("Timestamp,Tag,Amp,Phase Lag,RPM\n"
                    "2026-03-01 10:00:00,A,1,2,3000\n"          # naive = UTC
                    "2026-03-01T12:00:01+02:00,A,1,2,3000\n"    # = 10:00:01 UTC
                    "2026-03-01T10:00:02.250Z,A,1,2,3000\n"
                    "1772359203.5,A,1,2,3000\n")                # seconds
    t = read_csv(path).samples["t_s"].tolist()
    base = pd.Timestamp("2026-03-01T10:00:00Z").timestamp()
    assert t == [base, base + 1, base + 2.25, 1772359203.5]
    assert base + 3.5 == 1772359203.5


def test_header_synonyms_units_and_wide_detection(tmp_path):
    path = tmp_path / "w.csv"
    path.write_text("# historian export\n"
                    "Time (UTC);NDE X 1X Amp (mil pp);NDE X Phase;NDE Y Amplitude (um 0-pk);NDE Y phase lead;"
                    "Speed (Hz);Load (MW)\n"
                    "2026-03-01T10:00:00Z;1,5;45;10;10;60;300\n"
                    "2026-03-01T10:00:07Z;1,6;44;;;;300\n"      # NDE Y absent, speed repeats
                    "2026-03-01T10:00:09Z;;;12;20;61;300\n")
    rec = read_csv(path)
    s = rec.samples
    assert list(s["probe"]) == ["NDE X", "NDE Y", "NDE X", "NDE Y"]
    assert s["amplitude_um_pp"].tolist() == pytest.approx([38.1, 20.0, 40.64, 24.0])
    assert s["phase_lag_deg"].tolist() == pytest.approx([45.0, 350.0, 44.0, 340.0])
    assert s["speed_rpm"].tolist() == [3600.0, 3600.0, 3600.0, 3660.0]
    assert rec.metadata.probe_names() == ("NDE X", "NDE Y")


def test_missing_speed_needs_an_argument(tmp_path):
    path = tmp_path / "ns.csv"
    path.write_text("t_s,point,amplitude_um_pp,phase_lag_deg,status\n1.0,A,3,4,ok\n2.0,A,3,4,uncertain\n")
    with pytest.raises(DataError, match="no speed column"):
        read_csv(path)
    rec = read_csv(path, speed_rpm=3600)
    assert rec.samples["speed_rpm"].tolist() == [3600.0, 3600.0]
    assert rec.samples["quality"].tolist() == ["good", "suspect"]
    with pytest.raises(DataError, match="column pairs"):
        read_csv(path, layout="wide", speed_rpm=1)


def test_unrecognized_header_and_velocity_units_fail_clearly(tmp_path):
    path = tmp_path / "u.csv"
    path.write_text("when,what,how much\n1,2,3\n")
    with pytest.raises(DataError, match="cannot tell the CSV layout"):
        read_csv(path)
    path.write_text("time,probe,amplitude (mm/s),phase,speed\n1,A,2,3,4\n")
    with pytest.raises(DataError, match="not a displacement"):
        read_csv(path)


def test_newest_first_export_is_reversed(tmp_path):
    df = make_samples(5, probes=("A",))
    path = tmp_path / "r.csv"
    write_csv(path, df)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0]] + lines[:0:-1]) + "\n")
    rec = read_csv(path)
    pd.testing.assert_frame_equal(rec.samples, df)
    assert rec.report.n_rejected == 0


# --------------------------------------------------------------------------- CLI


def test_cli_convert_csv_mcap_csv(tmp_path, capsys):
    df = make_samples(30, irregular=True)
    src = tmp_path / "in.csv"
    write_csv(src, df, layout="wide")
    mc = tmp_path / "out.mcap"
    code, out, err = run(["convert", src, mc, "--machine", "demo_sr", "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["schema"] == "spiralwatch.convert/1" and doc["samples"] == len(df)
    assert doc["report"]["accepted"] == len(df) and doc["machine"] == "demo_sr"
    assert "samples accepted" in err
    rec = read_mcap(mc)
    pd.testing.assert_frame_equal(rec.samples, df)
    assert rec.metadata.machine == "demo_sr" and "NDE X" in rec.metadata.probe_names()
    back = tmp_path / "back.csv"
    code, out, err = run(["convert", mc, back], capsys)
    assert code == 0 and "wrote" in out
    pd.testing.assert_frame_equal(read_csv(back).samples, df)
    wide = tmp_path / "wide.csv"
    assert run(["convert", back, wide, "--layout", "wide"], capsys)[0] == 0
    pd.testing.assert_frame_equal(read_csv(wide).samples, df)


def test_cli_convert_errors_and_strict(tmp_path, capsys):
    df, _ = bad_frame()
    src = tmp_path / "bad.csv"
    write_csv(src, df)
    code, out, err = run(["convert", src, tmp_path / "bad.mcap"], capsys)
    assert code == 0 and "rejected (negative amplitude" in err
    code, out, err = run(["convert", src, tmp_path / "bad2.mcap", "--strict"], capsys)
    assert code == 1 and (tmp_path / "bad2.mcap").exists()
    code, out, err = run(["convert", tmp_path / "missing.csv", tmp_path / "x.mcap"], capsys)
    assert code == 2 and "does not exist" in err
    code, out, err = run(["convert", src, tmp_path / "x.parquet"], capsys)
    assert code == 2 and "unknown file type" in err
    code, out, err = run(["convert", src, src], capsys)
    assert code == 2 and "is the input" in err
    nospeed = tmp_path / "ns.csv"
    nospeed.write_text("time,probe,amp,phase\n1,A,1,2\n")
    code, out, err = run(["convert", nospeed, tmp_path / "ns.mcap"], capsys)
    assert code == 2 and "no speed column" in err and "Traceback" not in err
    code, out, err = run(["convert", nospeed, tmp_path / "ns.mcap", "--speed-rpm", "3000"], capsys)
    assert code == 0
    assert not list(tmp_path.glob("*.tmp"))


def test_cli_recover(tmp_path, capsys, big_recording):
    path, df, _full = big_recording
    data = path.read_bytes()
    cut = tmp_path / "crash.mcap"
    cut.write_bytes(data[:len(data) // 2])
    code, out, err = run(["recover", cut], capsys)
    assert code == 0 and "recovered" in out and "lost:" in out
    dst = tmp_path / "crash.recovered.mcap"
    with open(dst, "rb") as f:
        assert make_reader(f).get_summary() is not None
    code, out, err = run(["recover", cut, "-o", tmp_path / "r.mcap", "--json"], capsys)
    doc = json.loads(out)
    assert code == 0 and doc["schema"] == "spiralwatch.recover/1" and doc["truncated"]
    assert doc["messages"] == sum(doc["topics"].values()) and doc["topics"][TOPIC_EVENTS] == 1
    assert TOPIC_TRUTH not in doc["topics"]
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    code, out, err = run(["recover", bad], capsys)
    assert code == 2 and "not an MCAP file" in err


def test_timed_flush_and_streaming_read_of_a_crashed_file(tmp_path):
    path = tmp_path / "live.mcap"
    samples = [Sample(*r) for r in make_samples(5).itertuples(index=False)]
    sink = McapSink(path, META, flush_interval_s=1e-9)  # every message reaches the disk
    for s in samples:
        sink.write_sample(s)
    crash = tmp_path / "crash.mcap"
    shutil.copy(path, crash)
    sink.close()
    counter = ReadCounter(str(crash))
    assert list(iter_samples(crash, report=counter)) == samples
    rep = counter.report()
    assert rep.truncated and rep.accepted == len(samples) and "did not close" in rep.lost


def test_data_contract_pastes_the_actual_schemas():
    from pathlib import Path

    text = (Path(__file__).parent.parent / "docs" / "data-contract.md").read_text()
    for topic, (name, schema) in BUILTIN_SCHEMAS.items():
        head = f"### `{topic}` — `{name}`"
        assert head in text, head
        block = text.split(head, 1)[1].split("```json", 1)[1].split("```", 1)[0]
        assert json.loads(block) == schema, topic
