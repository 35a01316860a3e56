"""Raw waveform readers and writers: round trips, channel maps, bad and mutated files."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from monitor.io.raw import (RawChannel, RawRecording, apply_channel_map, load_channel_map, parse_channel_map, read_raw,
                            sidecar_map, write_raw)
from monitor.io.records import DataError

FS = 5120.0
CI = bool(os.environ.get("CI"))


def _raw(n=2048, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    th = 2 * np.pi * 20 * t
    kp = -8.0 - 4.0 * (((th / (2 * np.pi)) % 1.0) < 0.05)
    x = -8.0 + 0.1 * np.cos(th - 1.0) + 0.001 * rng.standard_normal(n)
    y = -7.5 + 0.08 * np.cos(th - 2.0)
    return RawRecording(sample_rate_hz=FS, start_time_s=1772359200.25, machine="demo_sr", source="test", channels=(
        RawChannel(name="KP", data=kp, unit="V", role="keyphasor"),
        RawChannel(name="NDE X", data=x, unit="V", um_per_unit=127.0, role="probe", angle_deg=45.0),
        RawChannel(name="NDE Y", data=y, unit="V", um_per_unit=127.0, role="probe", angle_deg=135.0)))


@pytest.mark.parametrize("suffix,atol", [(".mcap", 0), (".tdms", 0), (".csv", 5e-9 * 12), (".wav", 20.0 / 2 ** 23)])
def test_round_trip(tmp_path, suffix, atol):
    raw = _raw()
    path = tmp_path / f"r{suffix}"
    mp = write_raw(path, raw)
    assert (mp is not None) == (suffix in (".csv", ".wav"))
    back = read_raw(path, load_channel_map(mp) if mp else None)
    back = apply_channel_map(back, load_channel_map(mp) if mp else None)
    assert back.sample_rate_hz == pytest.approx(FS)
    assert back.start_time_s == pytest.approx(raw.start_time_s, abs=1e-6)
    assert [c.name for c in back.channels] == ["KP" if suffix != ".wav" else "0", "NDE X", "NDE Y"]
    for a, b in zip(raw.channels, back.channels):
        np.testing.assert_allclose(b.data, a.data, atol=atol, rtol=0)
    for a, b in zip(raw.channels[1:], back.channels[1:]):
        assert b.um_per_unit == pytest.approx(a.um_per_unit, rel=1e-12)
        assert b.angle_deg == a.angle_deg
    if suffix == ".wav":  # PCM: the acquisition range is known, for clipping
        assert back.channels[1].full_scale == pytest.approx((-20.0, 20.0 * (1 - 2.0 ** -23)))


def test_channel_map_scales_names_and_sources(tmp_path):
    raw = _raw()
    path = tmp_path / "r.tdms"
    write_raw(path, raw)
    m = tmp_path / "map.toml"
    m.write_text('[raw]\nkeyphasor = 0\n\n[[channel]]\nname = "B X"\nsource = "NDE X"\nsensitivity_mv_per_mil = 200\n'
                 'invert = true\n\n[[channel]]\nname = "B Y"\nsource = 2\nsensitivity_mv_per_um = 7.87\nunit = "mV"\n'
                 'full_scale_v = [-24, 0]\n')
    r = apply_channel_map(read_raw(path), load_channel_map(m))
    assert [c.name for c in r.channels] == ["KP", "B X", "B Y"]
    assert r.channels[1].um_per_unit == pytest.approx(-25.4 / 0.2)
    assert r.channels[2].um_per_unit == pytest.approx(1 / 7.87)
    assert r.channels[2].full_scale == (-24.0, 0.0)


def test_keyphasor_found_by_name_and_probes_need_a_scale(tmp_path):
    raw = _raw()
    chans = tuple(RawChannel(name=n, data=c.data, unit="V") for n, c in zip(("Keyphasor", "a", "b"), raw.channels))
    r = RawRecording(sample_rate_hz=FS, start_time_s=0.0, channels=chans, source="x.csv")
    with pytest.raises(DataError, match="probe 'a' .* is in V: give its sensitivity"):
        apply_channel_map(r)
    chans = tuple(RawChannel(name=n, data=c.data, unit=u) for n, c, u in zip(("Keyphasor", "a", "b"), raw.channels,
                                                                              ("V", "um", "mil")))
    r = apply_channel_map(RawRecording(sample_rate_hz=FS, start_time_s=0.0, channels=chans, source="x.csv"))
    assert r.channels[0].name == "Keyphasor" and [c.um_per_unit for c in r.channels[1:]] == [1.0, 25.4]
    anon = RawRecording(sample_rate_hz=FS, start_time_s=0.0, source="x.wav",
                        channels=tuple(RawChannel(name=str(i), data=c.data) for i, c in enumerate(raw.channels)))
    with pytest.raises(DataError, match="which channel is the keyphasor"):
        apply_channel_map(anon)


def test_csv_time_column_and_bad_rows(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("t_s,KP [V],X [um]\n0.0,0,1\n0.001,-1,2\n0.002,0,3\n")
    r = read_raw(p)
    assert r.sample_rate_hz == pytest.approx(1000.0) and r.names() == ("KP", "X") and r.channels[1].unit == "um"
    p.write_text("t_s,KP [V],X [um]\n0.0,0,1\n0.001,-1\n0.002,0,3\n")
    with pytest.raises(DataError, match="row 3 has 2 fields, the header has 3"):
        read_raw(p)
    p.write_text("KP,X\n0,1\n1,2\n")
    with pytest.raises(DataError, match="no sample rate"):
        read_raw(p)
    p.write_text("t_s,KP,X\n0,1,1\n0.001,2,2\n0.005,1,1\n")
    with pytest.raises(DataError, match="not uniformly sampled"):
        read_raw(p)


def test_tdms_mismatched_lengths(tmp_path):
    from nptdms import ChannelObject, TdmsWriter

    p = tmp_path / "m.tdms"
    with TdmsWriter(str(p)) as w:
        w.write_segment([ChannelObject("g", "KP", np.zeros(100), properties={"wf_increment": 1e-3}),
                         ChannelObject("g", "X", np.zeros(90), properties={"wf_increment": 1e-3})])
    with pytest.raises(DataError, match=r"different lengths \('KP': 100, 'X': 90 samples\)"):
        read_raw(p)


def test_bad_channel_maps(tmp_path):
    for text, msg in (("[raw]\nfoo = 1\n", "unknown key"), ("[[channel]]\nsource = 1\n", "name .* is required"),
                      ('[[channel]]\nname = "a"\nsensitivity_mv_per_um = -1\n', "must be a number > 0"),
                      ('[[channel]]\nname = "a"\nunit = "g"\n', "must be V, mV, um or mil"),
                      ("[raw\n", "not valid TOML")):
        m = tmp_path / "m.toml"
        m.write_text(text)
        with pytest.raises(DataError, match=msg):
            load_channel_map(m)
    assert sidecar_map(tmp_path / "x.wav").name == "x.channels.toml"
    assert parse_channel_map({}).probes == ()


def test_mcap_without_raw_topic_and_gaps(tmp_path):
    from monitor.io.mcapfile import McapSink

    p = tmp_path / "v.mcap"
    with McapSink(p) as s:
        s.write("/other", "x", {"a": 1}, 1.0)
    with pytest.raises(DataError, match="no /vibration/raw messages"):
        read_raw(p)


_SUFFIXES = (".csv", ".tdms", ".mcap", ".wav")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("raw")
    raw = _raw(n=512)
    out = {}
    for suf in _SUFFIXES:
        write_raw(d / f"r{suf}", raw)
        out[suf] = (d / f"r{suf}").read_bytes()
    return out


@settings(max_examples=60, deadline=None, derandomize=CI, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(suf=st.sampled_from(_SUFFIXES), cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0),
                                                                                       st.integers(0, 255)), max_size=6))
def test_mutated_files_never_crash(files, tmp_path_factory, suf, cut, flips):
    """Truncated or bit-flipped files: a DataError with a message, or a valid recording."""
    data = bytearray(files[suf])
    for pos, val in flips:
        data[int(pos * (len(data) - 1))] = val
    data = data[: max(0, int(cut * len(data)))] if cut < 0.98 else data
    p = tmp_path_factory.mktemp("m") / f"x{suf}"
    p.write_bytes(bytes(data))
    try:
        r = read_raw(p)
    except DataError as err:
        assert str(err)
        return
    assert r.n_samples >= 2 and len({c.data.size for c in r.channels}) == 1
    assert all(np.all(np.isfinite(c.data)) for c in r.channels)
