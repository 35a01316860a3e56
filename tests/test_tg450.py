"""Regression tests of the calibrated turbogenerator models (issue 3; docs/tg450.md).

tg450 (Eckert et al.: 450 MVA, 3600 rpm, slip-ring spiral), its fix tg450-modified, and
the second machine tg1180 (1180 MVA, 3000 rpm) with its fix tg1180-modified. Tolerances
are the issue's: frequencies within 2 %, damping ratios within 30 % relative or
1 percentage point (whichever is looser), thermal deflections within 10 %.
"""

import numpy as np
import pytest

from model import load_machine, modes, shared_heat_ratio, stability_chart, thermal_modes

RPM = np.pi / 30

# Eckert et al., Table 2 (3600 rpm): label -> (Hz, damping ratio)
TABLE2 = {
    "GEN1h": (9.99, 0.005), "GEN1v": (10.75, 0.003),
    "GEN2h": (26.57, 0.038), "GEN2v": (30.02, 0.002),
    "SRh": (55.19, 0.154), "SRv": (82.35, 0.025),
}
UM_PER_K = {"SR1": (2.8, 2.9), "SR2": (3.2, 3.3)}
H_PAPER = 6.64          # estimated p W^2 / q at rated speed (paper, section 4.3)
Q_1H = 4.66e-4          # 1/s: with h = 6.64 the velocity spiral at 3600 rpm turns in ~1 h
H_1180 = 1.22           # p W^2 / q: unstable at 2350 and 3000 rpm, stable at 3200 rpm (tg1180)
CHART_RPM = np.arange(1000, 6001, 50.0)
MECHS = ("displacement", "velocity", "acceleration")


@pytest.fixture(scope="module")
def machines():
    names = ("tg450", "tg450-modified", "tg1180", "tg1180-modified")
    return {n: load_machine(n) for n in names}


@pytest.fixture(scope="module")
def chart450(machines):
    return stability_chart(machines["tg450"], CHART_RPM * RPM, MECHS, q=1e-3)


def damping_ok(model, paper):
    return abs(model - paper) <= max(0.3 * paper, 0.01)


# ----------------------------------------------------------------------------- helpers


def _geometry(system):
    """z of the DE, NDE and END bearings (sorted), from the assembled system."""
    z = np.sort(system.nodes_z[list(system.bearing_nodes)])
    assert len(z) == 3
    return z


def _energy_shares(system, m):
    """Kinetic-energy shares (generator, slip-ring shaft, pedestals) of each mode, (k, 3).

    The slip-ring shaft is everything beyond the NDE bearing (+ 5 cm).
    """
    z = system.nodes_z
    nr = system.rotor_dofs
    znde = _geometry(system)[1]
    node = np.repeat(np.arange(len(z)), 4)
    e = np.real(np.conj(m.shapes) * (system.M @ m.shapes.T).T)  # (k, n)
    sr = e[:, :nr][:, z[node] > znde + 0.05].sum(1)
    ped = e[:, nr:].sum(1)
    gen = e[:, :nr].sum(1) - sr
    tot = gen + sr + ped
    return np.stack([gen / tot, sr / tot, ped / tot], axis=1)


def classify(system, m):
    """Label every mode of ``m`` by its shape: 'GEN1h', 'GEN2v', 'SRh', 'PEDv', ...

    Kinetic-energy shares decide where the motion is: on the slip-ring shaft (beyond the
    NDE bearing), on the generator (up to it) or in the pedestals. Direction: h if
    horizontal_fraction > 0.5. Generator modes are 1st (U shape: the points a quarter and
    three quarters of the DE-NDE span move in phase) or 2nd bending (S shape).
    """
    z = system.nodes_z
    nr = system.rotor_dofs
    zde, znde, _ = _geometry(system)
    share = _energy_shares(system, m)
    qa = int(np.argmin(np.abs(z - (0.75 * zde + 0.25 * znde))))
    qb = int(np.argmin(np.abs(z - (0.25 * zde + 0.75 * znde))))
    labels = []
    for i in range(len(m.wd_rad_s)):
        d = "h" if m.horizontal_fraction[i] > 0.5 else "v"
        u = m.shapes[i, (0 if d == "h" else 1) : nr : 4]
        u = (u * np.exp(-1j * np.angle(u[np.argmax(np.abs(u))]))).real
        top = int(np.argmax(share[i]))
        if top == 1:
            labels.append("SR" + d)
        elif top == 2:
            labels.append("PED" + d)
        else:
            labels.append(("GEN1" if u[qa] * u[qb] > 0 else "GEN2") + d)
    return labels


def table2_modes(system, rpm=3600.0, n_modes=16):
    """{label: (Hz, damping ratio, index)} of the Table 2 modes at ``rpm``.

    GEN modes: the lowest mode of each label. SR modes: of the h (v) modes, the one whose
    kinetic energy lies most on the slip-ring shaft ("SR 1st bending"; in tg450 the
    vertical one shares its energy about equally with the generator's NDE end).
    """
    m = modes(system, rpm * RPM, n_modes)
    out = {}
    for i, lab in enumerate(classify(system, m)):
        if lab.startswith("GEN"):
            out.setdefault(lab, (float(m.wd_hz[i]), float(m.damping_ratio[i]), i))
    share = _energy_shares(system, m)[:, 1]
    for d in "hv":
        idx = [i for i in range(len(m.wd_hz)) if (m.horizontal_fraction[i] > 0.5) == (d == "h")]
        i = max(idx, key=lambda k: share[k])
        assert share[i] > 0.4, f"no slip-ring {d} mode at {rpm} rpm"
        out["SR" + d] = (float(m.wd_hz[i]), float(m.damping_ratio[i]), i)
    return out


def sr_crossing(system, d, rpms):
    """(rpm, damping ratio) where the SR mode of direction d crosses 1x (linear interp.)."""
    f, z = [], []
    for n in rpms:
        got = table2_modes(system, n)
        f.append(got["SR" + d][0]), z.append(got["SR" + d][1])
    g = np.array(f) - np.asarray(rpms) / 60
    for k in range(len(rpms) - 1):
        if g[k] >= 0 > g[k + 1]:
            t = g[k] / (g[k] - g[k + 1])
            return rpms[k] + t * (rpms[k + 1] - rpms[k]), z[k] + t * (z[k + 1] - z[k])
    return np.nan, np.nan


def governing(chart, mech):
    """(threshold, direction, shape) of the governing thermal mode per speed."""
    a = chart.mechanisms.index(mech)
    h = np.where(np.isnan(chart.h_star[a]), np.inf, chart.h_star[a])
    j = np.argmin(h, axis=1)
    s = np.arange(len(j))
    hs = np.where(np.isfinite(h[s, j]), h[s, j], np.nan)
    return hs, chart.direction[a][s, j], chart.shapes[a][s, j]


def in_phase(shape):
    """SR1 and SR2 bow in phase: shape = (SR1 h, SR1 v, SR2 h, SR2 v)."""
    return np.real(np.vdot(shape[:2], shape[2:])) > 0


# ----------------------------------------------------------------------------- tg450


def test_tg450_layout_hot_spots_and_probes(machines):
    """Three bearings on pedestals, the two slip rings as hot spots, the paper's probes."""
    s = machines["tg450"]
    assert s.rated_speed == pytest.approx(3600 * RPM)
    assert len(s.bearing_nodes) == 3 and s.M.shape[0] - s.rotor_dofs == 6  # 3 pedestals x (x, y)
    assert [h.name for h in s.hotspots] == ["SR1", "SR2"]
    z_nde, z_end = _geometry(s)[1:]
    nr = s.rotor_dofs
    probes = {p.name: p for p in s.probes}
    expected = {f"{b} {a}" for b in ("DE", "NDE", "END") for a in "XY"} | {"NDE H", "DE pedestal H"}
    assert expected <= set(probes)
    for name in expected - {"DE pedestal H"}:  # shaft relative to its pedestal
        c = probes[name].c
        assert np.abs(c[:nr]).sum() > 0 and np.abs(c[nr:]).sum() > 0
        assert np.isclose(c[:nr].sum(), -c[nr:].sum())
    c = probes["DE pedestal H"].c  # absolute pedestal motion, horizontal
    assert np.abs(c[:nr]).sum() == 0 and np.abs(c[nr:]).sum() > 0
    for h in s.hotspots:  # on the slip-ring shaft, between the NDE and END bearings
        assert z_nde < h.z < z_end


def test_table2_modes_at_rated_speed(machines):
    got = table2_modes(machines["tg450"])
    for lab, (f, zeta) in TABLE2.items():
        fm, zm, _ = got[lab]
        assert abs(fm - f) <= 0.02 * f, (lab, fm, f)
        assert damping_ok(zm, zeta), (lab, zm, zeta)


def test_table2_mode_order(machines):
    """The four lowest modes are the GEN modes of Table 2, in the paper's order (k = 1..4)."""
    s = machines["tg450"]
    m = modes(s, 3600 * RPM, 16)
    assert classify(s, m)[:4] == ["GEN1h", "GEN1v", "GEN2h", "GEN2v"]


# Table 2's mode numbers k (1 = lowest at 3600 rpm): SR v is the paper's 8th mode
PAPER_K = {"GEN1h": 1, "GEN1v": 2, "GEN2h": 3, "GEN2v": 4, "SRh": 5, "SRv": 8}


def test_table2_mode_numbers(machines):
    """The Table 2 modes are the model's modes k = 1-5 and 8 at 3600 rpm, in the paper's order.

    The five lowest modes are Table 2's first five (no other mode below SR h: issue 16's
    52 Hz DE pedestal mode is gone), each within the tolerances, and exactly two modes
    (the paper's unreported k = 6, 7) lie between SR h and SR v.
    """
    s = machines["tg450"]
    got = table2_modes(s)
    m = modes(s, 3600 * RPM, 16)
    order = np.argsort(m.wd_hz)
    k = {lab: int(np.flatnonzero(order == i)[0]) + 1 for lab, (_, _, i) in got.items()}
    assert k == PAPER_K
    lowest = [lab for lab in PAPER_K if PAPER_K[lab] <= 5]
    assert [got[lab][2] for lab in lowest] == list(order[:5])
    for lab, (f, zeta) in TABLE2.items():
        assert abs(got[lab][0] - f) <= 0.02 * f and damping_ok(got[lab][1], zeta), lab
    # the nearest modes not in Table 2 keep clear of the SR modes
    others = np.sort([m.wd_hz[i] for i in range(len(m.wd_hz)) if i not in {v[2] for v in got.values()}])
    assert others[0] > 1.02 * got["SRh"][0] and others[2] > 1.02 * got["SRv"][0]


def test_horizontal_sr_mode_at_its_critical_speed(machines):
    n, zeta = sr_crossing(machines["tg450"], "h", [3200.0, 3300.0, 3400.0, 3500.0])
    assert abs(n - 3310) <= 0.02 * 3310
    assert damping_ok(zeta, 0.20), zeta  # "about 20 %"


def test_thermal_deflection_per_kelvin(machines):
    s = machines["tg450"]
    for h in s.hotspots:
        for val, paper in zip(h.um_per_K, UM_PER_K[h.name]):
            assert abs(val - paper) <= 0.1 * paper, (h.name, val, paper)
        for paper in UM_PER_K[h.name]:  # within 10 % of both the h and the v figure
            assert abs(h.um_per_K[0] - paper) <= 0.1 * paper


def test_chart_displacement_backward_low_then_steep(chart450):
    h, d, _ = governing(chart450, "displacement")
    n = CHART_RPM
    assert np.all(np.isfinite(h))
    assert np.all(d == -1)                # backward only, 1000-6000 rpm
    below = np.nanmin(h[n <= 3300])
    above = h[(n >= 3600) & (n <= 3800)]
    assert below < 1.0                    # low below the h SR resonance
    # and rising steeply above it (the model: x2.9-3.5 the minimum, x2.25-2.7 the 3000 rpm value)
    assert np.all(above >= 2.75 * below)
    assert np.all(above >= 2.2 * h[n == 3000])


def test_chart_velocity(chart450):
    h, d, shape = governing(chart450, "velocity")
    n = CHART_RPM
    assert np.all(np.isfinite(h[n >= 2000]))
    # falling toward the horizontal SR resonance ...
    fall = h[(n >= 2100) & (n <= 3400)]
    assert fall[0] > 4 * fall[-1] and np.all(np.diff(fall) < 0)
    # ... and staying low above it (below the paper's estimated 6.64 up to 6000 rpm)
    assert np.all(h[n >= 3300] < H_PAPER)
    # forward below the vertical SR resonance (~4950 rpm), backward above
    assert np.all(d[(n >= 2000) & (n < 4900)] == 1)
    assert np.all(d[n > 5000] == -1)
    # the in-phase thermal mode (SR1 and SR2 bowing together) governs
    assert all(in_phase(x) for x in shape[n >= 2000])


def test_chart_acceleration_only_above_vertical_resonance(chart450):
    a = chart450.mechanisms.index("acceleration")
    h, d, _ = governing(chart450, "acceleration")
    n = CHART_RPM
    assert np.all(np.isnan(h[n < 4900]))
    assert np.all(np.isfinite(h[n > 5000])) and np.all(d[n > 5000] == 1)
    assert np.all(np.isnan(chart450.h_star[a][:, 1]))  # second thermal mode never unstable


def test_two_thermal_modes_in_and_out_of_phase(chart450):
    a = chart450.mechanisms.index("velocity")
    s = int(np.flatnonzero(CHART_RPM == 3600)[0])
    h = chart450.h_star[a, s]
    assert np.all(np.isfinite(h)) and h[0] < h[1]
    assert in_phase(chart450.shapes[a, s, 0]) and not in_phase(chart450.shapes[a, s, 1])


def test_observed_forward_spirals_and_one_hour_period(machines):
    s = machines["tg450"]
    ch = stability_chart(s, np.array([3200.0, 3500.0, 3600.0]) * RPM, ("velocity",), q=1e-3)
    h, d, _ = governing(ch, "velocity")
    assert np.all(d == 1)                 # forward at 3200, 3500, 3600 rpm
    assert h[-1] < H_PAPER                # 6.64 lies in the unstable region at rated speed
    assert 1e-4 <= Q_1H <= 1e-2
    W = 3600 * RPM
    tm = thermal_modes(s, W, shared_heat_ratio(s, W, "velocity", H_PAPER, Q_1H))
    lead = int(np.argmax(tm.alpha_per_s))
    assert tm.alpha_per_s[lead] > 0 and tm.direction[lead] == "forward"
    assert abs(tm.period_s[lead] - 3600.0) <= 0.05 * 3600.0


# ----------------------------------------------------------------------------- fixes


def test_modified_bearings_move_sr_mode_and_unstable_region(machines, chart450):
    mod = machines["tg450-modified"]
    assert table2_modes(machines["tg450"])["SRh"][0] < 60.0
    f_mod = table2_modes(mod)["SRh"][0]
    assert f_mod >= 1.1 * 60.0            # horizontal SR mode well above rated speed (60 Hz)
    n_crit, _ = sr_crossing(mod, "h", [3900.0, 4100.0, 4300.0, 4500.0])
    assert n_crit >= 1.1 * 3600
    chm = stability_chart(mod, CHART_RPM * RPM, ("velocity",), q=1e-3)
    h0, _, _ = governing(chart450, "velocity")
    h1, _, _ = governing(chm, "velocity")
    n = CHART_RPM
    i36 = int(np.flatnonzero(n == 3600)[0])
    assert h1[i36] > h0[i36]              # higher threshold at rated speed

    def onset(h):  # lowest speed (>= 2000 rpm) from which h* < 6.64 (paper's heat ratio)
        ok = np.flatnonzero((n >= 2000) & (np.nan_to_num(h, nan=np.inf) < H_PAPER))
        return n[ok[0]] if len(ok) else np.inf

    assert onset(h1) >= onset(h0) + 1000  # unstable region moved to higher speed


def test_tg1180_spiral_directions(machines):
    s = machines["tg1180"]
    n_crit, _ = sr_crossing(s, "v", [2700.0, 2800.0, 2900.0, 3000.0])
    assert abs(n_crit - 2830) <= 0.02 * 2830
    ch = stability_chart(s, np.array([2350.0, 3000.0, 3200.0]) * RPM, ("velocity",), q=1e-3)
    h, d, _ = governing(ch, "velocity")
    assert d[0] == 1 and h[0] < H_1180          # forward and unstable at 2350 rpm
    assert d[1] == -1 and h[1] < H_1180         # backward and unstable at 3000 rpm
    assert not h[2] < H_1180                    # stable at 3200 rpm (or no threshold)


def test_tg1180_longer_span_removes_the_spiral(machines):
    orig, mod = machines["tg1180"], machines["tg1180-modified"]
    span = lambda s: np.ptp(_geometry(s)[1:])  # noqa: E731  NDE-END distance
    assert span(mod) - span(orig) > 1.0
    grid = list(np.arange(1200.0, 3001.0, 100.0))
    for d in "hv":
        n0, _ = sr_crossing(orig, d, grid)
        n1, _ = sr_crossing(mod, d, grid)
        assert n1 < 3000 and n1 < n0            # both SR critical speeds below rated, lower
    ch = stability_chart(mod, np.array([3000.0]) * RPM, ("velocity",), q=1e-3)
    h, _, _ = governing(ch, "velocity")
    assert not h[0] < H_1180                    # no spiral at 3000 rpm with the same heat ratio


def test_eig_h_at_keeps_p_and_q_fixed(capsys):
    """`model eig --h H --h-at RPM`: one brush (p, q fixed), so h ~ n^2 for velocity heat input."""
    import json

    from monitor.cli import main

    assert main(["model", "eig", "tg450", "--h", "6.64", "--h-at", "3600", "--speeds", "3200,3600", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["h_at_rpm"] == 3600 and out["h"] == 6.64
    hs = [r["h"] for r in out["results"]]
    assert hs == pytest.approx([6.64 * (3200 / 3600) ** 2, 6.64], rel=1e-12)
    s = load_machine("tg450")
    W0 = 3600 * RPM
    p = shared_heat_ratio(s, W0, "velocity", 6.64)[0].p  # p at the reference speed
    for r in out["results"]:
        W = r["speed_rad_s"]
        inputs = shared_heat_ratio(s, W, "velocity", r["h"])
        assert all(i.p == pytest.approx(p, rel=1e-12) for i in inputs)
        tm = thermal_modes(s, W, inputs)
        assert [m["alpha_per_s"] for m in r["modes"]] == pytest.approx(list(tm.alpha_per_s), rel=1e-9)


def test_tg1180_one_brush_cannot_explain_all_three_observations(machines):
    """With p, q fixed (h ~ n^2) no single p gives the three observations on this tg1180;
    with h held across speed h = 1.22 does (docs/tg450.md says which)."""
    rpm = np.array([2350.0, 3000.0, 3200.0])
    h, _, _ = governing(stability_chart(machines["tg1180"], rpm * RPM, ("velocity",), q=1e-3), "velocity")
    scale = (rpm / 3000.0) ** 2  # h(n) = h_3000 (n / 3000)^2
    lo = max(h[0] / scale[0], h[1] / scale[1])  # unstable at 2350 and 3000 rpm
    hi = h[2] / scale[2]                          # stable at 3200 rpm
    assert lo > hi                                # empty: no single p
    assert max(h[0], h[1]) < H_1180 < h[2]        # constant h: 1.22 fits
