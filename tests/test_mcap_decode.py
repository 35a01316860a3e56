"""The MCAP reader's fast decoding paths give what the general ones give (issue 16: diagnose speed).

``monitor.io.mcapfile`` decodes a message that starts with "{" without json's encoding
sniffing, and a ``/vibration/1x`` message with plain float and string fields without the
per-field checks. Messages with ints, nulls, bools, missing or empty fields, and JSON in
other encodings must come out exactly as before: the same values, rejects and examples.
"""

from __future__ import annotations

import codecs
import json

import pytest
from mcap.writer import Writer

from monitor.io.mcapfile import _loads, read_mcap
from monitor.io.records import SCHEMA_VERSION, TOPIC_METADATA, TOPIC_VECTORS
from monitor.io.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING

T0 = 1.7e9


@pytest.mark.parametrize("data", [
    b'{"a": 1.5, "b": [1, null, "x"]}',
    b'{"a":1}   ',
    b'{"a": "\\ud800"}',                         # lone surrogate escape
    '{"a": "\u00e9\u4e2d"}'.encode(),            # multi-byte UTF-8
    '{"a": 2}'.encode("utf-16-le"),               # "{" then NUL: json sniffs UTF-16
    '{"a": 3}'.encode("utf-16"),                  # BOM
    codecs.BOM_UTF8 + b'{"a": 4}',
    b"[1, 2]", b"7", b'"s"', b" {}",
])
def test_loads_equals_json_loads(data):
    assert _loads(data) == json.loads(data)


@pytest.mark.parametrize("data", [b"{", b'{"a": 1} x', b"{\xff}", b"", b"{}{}", b'{"a": 1,}'])
def test_loads_rejects_what_json_loads_rejects(data):
    with pytest.raises(ValueError) as ours:
        _loads(data)
    with pytest.raises(ValueError) as ref:
        json.loads(data)
    assert type(ours.value) is type(ref.value)


def _write(path, payloads):
    """An MCAP file with the metadata message, then one raw /vibration/1x payload per item."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        sid = w.register_schema(name="s", encoding=SCHEMA_ENCODING, data=b"{}")
        cm = w.register_channel(topic=TOPIC_METADATA, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        cv = w.register_channel(topic=TOPIC_VECTORS, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        meta = {"version": SCHEMA_VERSION, "t_s": T0, "machine": "m", "probes": [{"name": "DE X"}]}
        w.add_message(channel_id=cm, log_time=int(T0 * 1e9), data=json.dumps(meta).encode(), publish_time=0)
        for i, p in enumerate(payloads):
            t = int((T0 + i + 0.5) * 1e9)
            data = p if isinstance(p, bytes) else json.dumps(p).encode()
            w.add_message(channel_id=cv, log_time=t, data=data, publish_time=t)
        w.finish()


def _vec(i, **kw):
    d = {"version": SCHEMA_VERSION, "t_s": T0 + i, "probe": "DE X", "amplitude_um_pp": 10.0 + i,
         "phase_lag_deg": 20.0, "speed_rpm": 3000.0, "quality": "good"}
    d.update(kw)
    return {k: v for k, v in d.items() if v is not ...}


def test_plain_and_general_vector_messages_decode_alike(tmp_path):
    payloads = [
        _vec(1),                                   # fast path
        _vec(2, amplitude_um_pp=12, speed_rpm=3000),   # ints: general path, same floats
        _vec(3, t_s=...),                          # no t_s: the log time
        _vec(4, amplitude_um_pp=None),             # null -> nan -> rejected "nan"
        _vec(5, phase_lag_deg=True),               # bool: malformed
        _vec(6, probe=""),                         # empty probe: malformed
        _vec(7, quality=3),                        # not a string: malformed
        _vec(8, speed_rpm=...),                    # missing field: malformed
        _vec(9, probe="NDE Y"),                    # unknown probe (metadata lists DE X only)
        _vec(10, quality="bad"),                   # kept (quality is data), filtered by readers later
        _vec(11, version=99),                      # unsupported version
        b"{not json",                              # not JSON
        _vec(12, amplitude_um_pp=-1.0),            # negative amplitude
        _vec(13),
    ]
    path = tmp_path / "mixed.mcap"
    _write(path, payloads)
    rec = read_mcap(path)
    s = rec.samples
    assert list(s["t_s"]) == [T0 + 1, T0 + 2, int((T0 + 2.5) * 1e9) / 1e9, T0 + 10, T0 + 13]
    assert list(s["amplitude_um_pp"]) == [11.0, 12.0, 13.0, 20.0, 23.0]
    assert all(type(v) is float for v in s["speed_rpm"].tolist())
    assert list(s["quality"]) == ["good", "good", "good", "bad", "good"]
    rep = rec.report
    assert rep.accepted == 5
    assert rep.rejected == {"nan": 1, "malformed message": 5, "unknown probe": 1, "unsupported version": 1,
                            "negative amplitude": 1}
    # message numbers count the metadata message first
    assert rep.examples["nan"] == ["message 5"]
    assert rep.examples["unknown probe"] == ["message 10"]
    assert rep.examples["negative amplitude"] == ["message 14"]
    mal = rep.examples["malformed message"]
    assert [m.split(" (")[0] for m in mal] == ["message 6", "message 7", "message 8", "message 9", "message 13"]
    assert "phase_lag_deg is bool, not a number" in mal[0]
    assert "empty probe name" in mal[1]
    assert "quality is int, not a string" in mal[2]
    assert "missing field 'speed_rpm'" in mal[3]
    assert "not JSON" in mal[4]
