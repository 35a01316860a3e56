"""Parametrised machine-file generator for the turbogenerator models (tg450, tg1180).

Shared by ``calibrate_tg450.py`` and ``make_tg1180.py``. ``build(params)`` returns the TOML
text of one machine; ``load(params)`` assembles it (through a temporary file) so that a
calibration can evaluate it in milliseconds. Everything is SI; speeds in rpm.

Geometry (z from the DE coupling face, m); see docs/tg450.md for the public figures
behind the numbers:

    DE coupling | DE journal (DE bearing) | seal/fan shaft | end-winding shaft (retaining
    ring) | rotor body | end-winding shaft | seal/fan shaft | NDE journal (NDE bearing) |
    coupling flange | slip-ring shaft: SR1, SR2, radial fan | end journal (END bearing)

The rotor body is an *equivalent section*: its full outer diameter with a material whose
Young's modulus is ``body_E_factor`` times that of the forging (the winding slots take
stiffness but not mass) and whose density ``body_rho`` carries the copper winding,
insulation and wedges as distributed mass. Retaining rings with their end windings,
fans, slip rings and couplings are rigid disks.

Bearing coefficients are tabulated over speed with power laws about the rated speed
(k ~ n^e_k, c ~ n^e_c), the usual trend of plain journal bearings (damping falling
about as 1/n, cross-coupling growing with speed); tilting-pad bearings get no
cross-coupling and a flatter speed dependence.
"""

from __future__ import annotations

import copy
import math
import tempfile
from pathlib import Path

import numpy as np

TABLE_RPM = [600, 1200, 1800, 2400, 3000, 3300, 3600, 3900, 4200, 4800, 5400, 6000]


# Calibrated parameters of the 450 MVA machine (output of calibrate_tg450.py --fit --params-out).
TG450 = {
    "name": "tg450",
    "description": "450 MVA 3600 rpm 2-pole H2-cooled generator rotor with slip-ring shaft (Eckert et al.), three plain journal bearings in free-standing pedestals",
    "rated_rpm": 3600,
    # --- generator rotor
    "E": 2.06e+11, "rho": 7850, "alpha_th": 1.2e-05,
    "body_od": 1.1, "body_length": 5.8, "body_E_factor": 0.6966, "body_rho": 7700,  # equivalent body section
    "journal_od": 0.5, "journal_len": 0.6,
    "shaft_end_od": 0.5, "shaft_end_len": 0.4,  # DE shaft end (coupling side)
    "seal_od": 0.4825, "seal_len": 1.1,  # H2 seal and fan hub
    "ew_od": 0.551, "ew_len": 1,  # shaft under the retaining ring
    "nde_ew_od": 0.5528, "nde_seal_od": 0.486,  # the NDE shaft end may differ from the DE end
    "ring_mass": 3000, "ring_od": 1.1, "ring_id": 0.75,  # retaining ring + end winding, per end
    "fan_mass": 500, "fan_od": 1,
    "coupling_mass": 700, "coupling_od": 0.9,
    "flange_od": 0.65, "flange_len": 0.2,  # coupling flange to the slip-ring shaft
    # --- slip-ring shaft (positions from the NDE bearing)
    "sr_od": 0.304, "sr_span": 2.735,  # span = NDE bearing to END bearing
    "sr1_pos": 1.909, "sr2_pos": 1.094,  # ring centres
    "ring_width": 0.18, "sr_ring_od": 0.4208, "sr_ring_mass": 228.7,  # seat = ring width; D = ring OD
    "srfan_pos": 1.135, "srfan_mass": 316.2, "srfan_od": 0.8,
    "end_journal_od": 0.2231, "end_journal_len": 0.4, "stub_len": 0.2,
    # --- bearings at rated speed (N/m, N s/m); speed exponents ek_*, ec (k ~ n^ek, c ~ n^ec)
    "DE": {"kxx": 1.189e+09, "kyy": 2.418e+09, "kxy": 4e+07, "kyx": -8e+07, "cxx": 2.017e+06, "cyy": 7.008e+06, "cxy": 0, "cyx": 0, "ek_xx": 0.1, "ek_yy": -0.2, "ek_x": 0.5, "ec": -1},
    "NDE": {"kxx": 5.738e+08, "kyy": 6.971e+09, "kxy": 4e+07, "kyx": -8e+07, "cxx": 1.399e+06, "cyy": 9.8e+06, "cxy": 0, "cyx": 0, "ek_xx": 0.1, "ek_yy": -0.2, "ek_x": 0.5, "ec": -1},
    "END": {"kxx": 2.63e+08, "kyy": 2.015e+09, "kxy": 1e+07, "kyx": -3e+07, "cxx": 1.38e+05, "cyy": 1.96e+06, "cxy": 0, "cyx": 0, "ek_xx": 0, "ek_yy": 0.2, "ek_x": 0.5, "ec": -0.6098},
    # --- pedestals (kg, N/m); zeta = damping as a fraction of the pedestal's own critical
    "ped_DE": {"mx": 6000, "my": 6000, "kx": 1.448e+09, "ky": 3.583e+09, "zeta": 0.03},
    "ped_NDE": {"mx": 6000, "my": 6000, "kx": 2.998e+09, "ky": 4.213e+09, "zeta": 0.03},
    "ped_END": {"mx": 1500, "my": 1500, "kx": 6.916e+08, "ky": 4.999e+09, "zeta": 0.03},
    "mesh": 0.2,
}


def tg450_modified(p):
    """The paper's fix: five-pad tilting-pad bearings, load between pads, at NDE and END.

    A 5-pad LBP bearing is nearly isotropic, has negligible cross-coupling and a stiffness
    set by the preload rather than by the Sommerfeld number (flat speed dependence).
    """
    q = copy.deepcopy(p)
    q["name"] = p["name"] + "-modified"
    q["description"] = p["description"].replace("three plain journal bearings",
                                                "plain DE bearing, five-pad tilting-pad NDE and END bearings")
    q["NDE"] = {"kind": "five-pad tilting-pad bearing, load between pads",
                "kxx": 3.5e9, "kyy": 4.0e9, "cxx": 2.5e6, "cyy": 2.8e6,
                "ek_xx": 0.15, "ek_yy": 0.1, "ec": -0.3}
    q["END"] = {"kind": "five-pad tilting-pad bearing, load between pads",
                "kxx": 6e8, "kyy": 7e8, "cxx": 1.5e5, "cyy": 1.7e5,
                "ek_xx": 0.15, "ek_yy": 0.1, "ec": -0.3}
    return q


HEADER_450 = """450 MVA, 3600 rpm two-pole hydrogen-cooled turbogenerator rotor with slip-ring shaft,
modelled after Eckert et al. (spiral vibration case history): GEN rotor on DE and NDE
bearings, slip-ring shaft (SR1, SR2, radial fan) between NDE and END bearing, three plain
journal bearings in free-standing pedestals (mass-spring-damper per direction).
GENERATED by docs/calibration/calibrate_tg450.py --write (parameters in
docs/calibration/tgbuild.py); edit those, not this file. Paper vs model: docs/tg450.md.
Rotor body: equivalent section (full 1.10 m OD, E reduced by body_E_factor for the winding
slots, winding mass carried in the density). Probes: relative shaft X/Y at 45/135 deg at
every bearing, relative shaft horizontal at NDE (paper Fig. 2b/3), DE pedestal horizontal
absolute (paper Fig. 2a)."""

HEADER_450M = """tg450 with the paper's fix (Eckert et al., section 4.5): five-pad tilting-pad bearings
(load between pads) at the NDE and END bearing: stiffer horizontally, no cross-coupling;
the horizontal slip-ring mode moves well above rated speed. Everything else as tg450.
GENERATED by docs/calibration/calibrate_tg450.py --write; see docs/tg450.md."""


def geometry(p):
    """Axial stations of the model (m)."""
    z = {}
    z["shaft_end"] = (0.0, p["shaft_end_len"])
    a = p["shaft_end_len"]
    z["DE_journal"] = (a, a + p["journal_len"]); a += p["journal_len"]
    z["DE_seal"] = (a, a + p["seal_len"]); a += p["seal_len"]
    z["DE_ew"] = (a, a + p["ew_len"]); a += p["ew_len"]
    z["body"] = (a, a + p["body_length"]); a += p["body_length"]
    z["NDE_ew"] = (a, a + p["ew_len"]); a += p["ew_len"]
    z["NDE_seal"] = (a, a + p["seal_len"]); a += p["seal_len"]
    z["NDE_journal"] = (a, a + p["journal_len"]); a += p["journal_len"]
    z["flange"] = (a, a + p["flange_len"]); a += p["flange_len"]
    zDE = 0.5 * sum(z["DE_journal"])
    zNDE = 0.5 * sum(z["NDE_journal"])
    zEND = zNDE + p["sr_span"]
    z["sr"] = (a, zEND - 0.5 * p["end_journal_len"])
    z["end_journal"] = (z["sr"][1], z["sr"][1] + p["end_journal_len"])
    z["stub"] = (z["end_journal"][1], z["end_journal"][1] + p["stub_len"])
    z["bearings"] = {"DE": zDE, "NDE": zNDE, "END": zEND}
    z["SR1"] = zNDE + p["sr1_pos"]
    z["SR2"] = zNDE + p["sr2_pos"]
    z["srfan"] = zNDE + p["srfan_pos"]
    return z


def _f(v):
    return f"{v:.6g}"


def _table(b, rated):
    """Speed table of one bearing from its rated values and power-law exponents."""
    n = np.asarray(TABLE_RPM, float) / rated
    out = {}
    out["kxx"] = b["kxx"] * n ** b.get("ek_xx", 0.0)
    out["kyy"] = b["kyy"] * n ** b.get("ek_yy", 0.0)
    out["kxy"] = b.get("kxy", 0.0) * n ** b.get("ek_x", 0.0)
    out["kyx"] = b.get("kyx", 0.0) * n ** b.get("ek_x", 0.0)
    ec = b.get("ec", 0.0)
    for c in ("cxx", "cyy", "cxy", "cyx"):
        out[c] = b.get(c, 0.0) * n ** b.get("ec_" + c[1:], ec)
    return out


def _arr(vals):
    vals = np.asarray(vals, float)
    if np.all(vals == vals[0]):
        return _f(vals[0])
    return "[" + ", ".join(f"{v:.4g}" for v in vals) + "]"


def build(p, header: str = "") -> str:
    """TOML text of the machine described by the parameter dict ``p``."""
    g = geometry(p)
    L = []
    w = L.append
    for line in header.strip("\n").splitlines():
        w(f"# {line}".rstrip())
    w("")
    w("[machine]")
    w(f'name = "{p["name"]}"')
    w(f'description = "{p["description"]}"')
    w(f"rated_speed_rpm = {_f(p['rated_rpm'])}")
    w("")
    w("[materials.forging]  # rotor forging steel (NiCrMoV / 26NiCrMoV14-5 class)")
    w(f"E = {_f(p['E'])}\npoisson = 0.3\nrho = {_f(p['rho'])}\nalpha_th = {_f(p['alpha_th'])}")
    w("")
    w("[materials.body]  # equivalent section of the slotted, wound body: reduced E, winding mass in rho")
    w(f"E = {_f(p['E'] * p['body_E_factor'])}\npoisson = 0.3\nrho = {_f(p['body_rho'])}\nalpha_th = {_f(p['alpha_th'])}")
    w("")
    w("[mesh]")
    w(f"max_element_length = {_f(p['mesh'])}")
    secs = [
        ("DE shaft end", "shaft_end", p["shaft_end_od"], "forging"),
        ("DE journal", "DE_journal", p["journal_od"], "forging"),
        ("DE seal and fan shaft", "DE_seal", p["seal_od"], "forging"),
        ("DE end-winding shaft", "DE_ew", p["ew_od"], "forging"),
        ("rotor body", "body", p["body_od"], "body"),
        ("NDE end-winding shaft", "NDE_ew", p.get("nde_ew_od") or p["ew_od"], "forging"),
        ("NDE seal and fan shaft", "NDE_seal", p.get("nde_seal_od") or p["seal_od"], "forging"),
        ("NDE journal", "NDE_journal", p["journal_od"], "forging"),
        ("coupling flange", "flange", p["flange_od"], "forging"),
        ("slip-ring shaft", "sr", p["sr_od"], "forging"),
        ("end journal", "end_journal", p["end_journal_od"], "forging"),
        ("end stub", "stub", p["end_journal_od"], "forging"),
    ]
    for i, (nm, key, od, mat) in enumerate(secs):
        z0, z1 = g[key]
        w("")
        w("[[shaft]]")
        w(f'name = "{nm}"')
        if i == 0:
            w(f"z0 = {_f(z0)}")
        w(f"length = {_f(z1 - z0)}")
        w(f"od = {_f(od)}")
        w(f'material = "{mat}"')

    def disk_geom(nm, z, m, od, idd, width):
        ip = m / 8 * (od**2 + idd**2)
        idd_ = ip / 2 + m * width**2 / 12
        w("")
        w("[[disk]]")
        w(f'name = "{nm}"\nz = {_f(z)}\nmass = {_f(m)}\nId = {_f(idd_)}\nIp = {_f(ip)}')

    disk_geom("DE coupling", 0.0, p["coupling_mass"], p["coupling_od"], p["shaft_end_od"], 0.15)
    disk_geom("DE fan", 0.5 * sum(g["DE_seal"]) + 0.2, p["fan_mass"], p["fan_od"], p["seal_od"], 0.1)
    disk_geom("DE retaining ring + end winding", 0.5 * sum(g["DE_ew"]), p["ring_mass"], p["ring_od"], p["ring_id"], p["ew_len"])
    disk_geom("NDE retaining ring + end winding", 0.5 * sum(g["NDE_ew"]), p["ring_mass"], p["ring_od"], p["ring_id"], p["ew_len"])
    disk_geom("NDE fan", 0.5 * sum(g["NDE_seal"]) - 0.2, p["fan_mass"], p["fan_od"], p["seal_od"], 0.1)
    ring_half = 0.5 * p["ring_width"]
    disk_geom("slip ring 1", g["SR1"], p["sr_ring_mass"], p["sr_ring_od"], p["sr_od"], p["ring_width"])
    disk_geom("slip ring 2", g["SR2"], p["sr_ring_mass"], p["sr_ring_od"], p["sr_od"], p["ring_width"])
    disk_geom("slip-ring fan", g["srfan"], p["srfan_mass"], p["srfan_od"], p["sr_od"], 0.1)
    rated = p["rated_rpm"]
    for nm in ("DE", "NDE", "END"):
        b = p[nm]
        t = _table(b, rated)
        w("")
        w(f"[[bearing]]  # {b.get('kind', 'plain (two-lobe) journal bearing')}")
        w(f'name = "{nm}"\nz = {_f(g["bearings"][nm])}')
        w("speeds_rpm = [" + ", ".join(str(int(s)) for s in TABLE_RPM) + "]")
        for c in ("kxx", "kxy", "kyx", "kyy", "cxx", "cxy", "cyx", "cyy"):
            w(f"{c} = {_arr(t[c])}")
        pd = p["ped_" + nm]
        w("")
        cx = pd.get("cx", 2 * pd.get("zeta", 0.0) * math.sqrt(pd["kx"] * pd["mx"]))
        cy = pd.get("cy", 2 * pd.get("zeta", 0.0) * math.sqrt(pd["ky"] * pd["my"]))
        w(f"[bearing.pedestal]  # structural damping {100 * pd.get('zeta', 0):.0f} % of the pedestal's own critical" if "zeta" in pd else "[bearing.pedestal]")
        w(f"mx = {_f(pd['mx'])}\nmy = {_f(pd['my'])}\nkx = {_f(pd['kx'])}\nky = {_f(pd['ky'])}\ncx = {_f(cx)}\ncy = {_f(cy)}")
    for nm in ("SR1", "SR2"):
        w("")
        w("[[hotspot]]  # brush track of the slip ring; deflection from the NDE-END line")
        w(f'name = "{nm}"\nz0 = {_f(g[nm] - ring_half)}\nz1 = {_f(g[nm] + ring_half)}\ndiameter = {_f(p["sr_ring_od"])}')
    probes = []
    for nm in ("DE", "NDE", "END"):
        zb = g["bearings"][nm]
        probes.append((f"{nm} X", zb, 45, nm, None))
        probes.append((f"{nm} Y", zb, 135, nm, None))
    probes.append(("NDE H", g["bearings"]["NDE"], 0, "NDE", None))
    probes.append(("DE pedestal H", None, 0, "DE", "pedestal"))
    for nm, z, ang, brg, target in probes:
        w("")
        w("[[probe]]")
        w(f'name = "{nm}"')
        if z is not None:
            w(f"z = {_f(z)}")
        w(f"angle_deg = {ang}")
        w(f'bearing = "{brg}"')
        if target:
            w(f'target = "{target}"')
    return "\n".join(L) + "\n"


def load(p):
    """Assemble the machine of ``p`` (via a temporary TOML file)."""
    from model.machinefile import load_machine_file
    from model.rotor import assemble

    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / f"{p['name']}.toml"
        f.write_text(build(p))
        return assemble(load_machine_file(f))


def variant(p, **changes):
    q = copy.deepcopy(p)
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(q.get(k), dict):
            q[k].update(v)
        else:
            q[k] = v
    return q


# ------------------------------------------------------------------ mode classification

def energy_fractions(system, m, z_split):
    """Kinetic-energy shares (GEN shaft, SR shaft, pedestals) of each mode of ``m``."""
    z = system.nodes_z
    nr = system.rotor_dofs
    Mx = system.M @ m.shapes.T  # (n, k)
    e = np.real(np.conj(m.shapes.T) * Mx)  # (n, k) per-DOF share (rotations included)
    node = np.repeat(np.arange(len(z)), 4)
    gen = e[:nr][z[node] <= z_split].sum(0)
    sr = e[:nr][z[node] > z_split].sum(0)
    ped = e[nr:].sum(0)
    tot = gen + sr + ped
    return np.stack([gen / tot, sr / tot, ped / tot], axis=1)


def paper_order(system, m, idx):
    """Mode numbers k (1 = lowest, by frequency in ``m``) of the Table 2 modes ``idx``.

    ``idx``: {label: index into m} as ``calibrate_tg450.pick`` gives it. The paper numbers
    the six modes of Table 2 k = 1, 2, 3, 4, 5, 8 (two unreported modes lie between the
    horizontal and the vertical SR mode).
    """
    rank = np.argsort(np.argsort(m.wd_hz, kind="stable"), kind="stable")
    return {key: (int(rank[i]) + 1 if i is not None else None) for key, i in idx.items()}


def classify(system, m, body, z_split):
    """Label each mode of ``m`` (a model.Modes): "GEN1h", "GEN2v", "SRh", "PEDv", ...

    By kinetic energy: "SR" when the slip-ring shaft (z > ``z_split``) carries the largest
    share, "PED" when the pedestals do, else "GEN" with order 1 (U shape: the body's
    quarter points move in phase) or 2 (S shape: in opposition); "h" when
    horizontal_fraction > 0.5, else "v". ``body`` = (z0, z1) of the rotor body.
    """
    z = system.nodes_z
    X = m.shapes[:, 0 : 4 * len(z) : 4]
    Y = m.shapes[:, 1 : 4 * len(z) : 4]
    fr = energy_fractions(system, m, z_split)
    qa = int(np.argmin(np.abs(z - (0.75 * body[0] + 0.25 * body[1]))))
    qb = int(np.argmin(np.abs(z - (0.25 * body[0] + 0.75 * body[1]))))
    out = []
    for i in range(len(m.wd_rad_s)):
        d = "h" if m.horizontal_fraction[i] > 0.5 else "v"
        u = X[i] if d == "h" else Y[i]
        u = (u * np.exp(-1j * np.angle(u[np.argmax(np.abs(u))]))).real
        top = int(np.argmax(fr[i]))
        if top == 1:
            out.append("SR" + d)
        elif top == 2:
            out.append("PED" + d)
        else:
            out.append(("GEN1" if u[qa] * u[qb] > 0 else "GEN2") + d)
    return out


# Parameters of the 1180 MVA, 3000 rpm machine (output of make_tg1180.py --fit --params-out).
TG1180 = {
    "name": "tg1180",
    "description": "1180 MVA 3000 rpm 2-pole H2-cooled generator rotor with slip-ring shaft (Eckert et al., second case), three plain journal bearings in free-standing pedestals",
    "rated_rpm": 3000,
    # --- generator rotor
    "E": 2.06e+11, "rho": 7850, "alpha_th": 1.2e-05,
    "body_od": 1.25, "body_length": 7.4, "body_E_factor": 0.9, "body_rho": 7700,  # equivalent body section
    "journal_od": 0.6, "journal_len": 0.7,
    "shaft_end_od": 0.6, "shaft_end_len": 0.45,  # DE shaft end (coupling side)
    "seal_od": 0.6, "seal_len": 1.3,  # H2 seal and fan hub
    "ew_od": 0.66, "ew_len": 1.2,  # shaft under the retaining ring
    "nde_ew_od": 0.66, "nde_seal_od": 0.62,  # the NDE shaft end may differ from the DE end
    "ring_mass": 6000, "ring_od": 1.25, "ring_id": 0.85,  # retaining ring + end winding, per end
    "fan_mass": 800, "fan_od": 1.15,
    "coupling_mass": 1200, "coupling_od": 1.1,
    "flange_od": 0.75, "flange_len": 0.25,  # coupling flange to the slip-ring shaft
    # --- slip-ring shaft (positions from the NDE bearing)
    "sr_od": 0.3, "sr_span": 3.928,  # span = NDE bearing to END bearing
    "sr1_pos": 2.75, "sr2_pos": 1.65,  # ring centres
    "ring_width": 0.22, "sr_ring_od": 0.52, "sr_ring_mass": 432.3,  # seat = ring width; D = ring OD
    "srfan_pos": 1.7, "srfan_mass": 450, "srfan_od": 0.95,
    "end_journal_od": 0.28, "end_journal_len": 0.45, "stub_len": 0.25,
    # --- bearings at rated speed (N/m, N s/m); speed exponents ek_*, ec (k ~ n^ek, c ~ n^ec)
    "DE": {"kxx": 2e+09, "kyy": 7e+09, "kxy": 7e+07, "kyx": -1.4e+08, "cxx": 3e+06, "cyy": 2e+07, "cxy": 0, "cyx": 0, "ek_xx": 0.1, "ek_yy": -0.2, "ek_x": 0.5, "ec": -1},
    "NDE": {"kxx": 6.377e+08, "kyy": 3.548e+09, "kxy": 7e+07, "kyx": -1.4e+08, "cxx": 2.4e+06, "cyy": 1e+07, "cxy": 0, "cyx": 0, "ek_xx": 0.1, "ek_yy": -0.2, "ek_x": 0.5, "ec": -1},
    "END": {"kxx": 3.674e+08, "kyy": 2.48e+09, "kxy": 1e+07, "kyx": -3e+07, "cxx": 4.052e+05, "cyy": 3.074e+05, "cxy": 0, "cyx": 0, "ek_xx": 0, "ek_yy": 0.2, "ek_x": 0.5, "ec": -1},
    # --- pedestals (kg, N/m); zeta = damping as a fraction of the pedestal's own critical
    "ped_DE": {"mx": 9000, "my": 9000, "kx": 2.5e+09, "ky": 2.5e+09, "zeta": 0.03},
    "ped_NDE": {"mx": 9000, "my": 9000, "kx": 4.324e+09, "ky": 3.118e+09, "zeta": 0.03},
    "ped_END": {"mx": 2000, "my": 2000, "kx": 1.377e+09, "ky": 4.024e+09, "zeta": 0.03},
    "mesh": 0.2,
}

SPAN_EXTENSION_1180 = 1.2  # m: the fix of the 1180 MVA machine (paper: "by more than one meter")


def tg1180_modified(p):
    """The 1180 MVA fix: slip-ring bearing span longer by 1.2 m (END bearing moved outboard)."""
    q = copy.deepcopy(p)
    q["name"] = p["name"] + "-modified"
    q["description"] = p["description"] + "; slip-ring bearing span +1.2 m"
    q["sr_span"] = p["sr_span"] + SPAN_EXTENSION_1180
    return q


HEADER_1180 = """1180 MVA, 3000 rpm two-pole hydrogen-cooled turbogenerator rotor with slip-ring shaft: the
second machine of Eckert et al. (section 4.4, Table 1): backward spiral at 3000 rpm, forward
at 2350 rpm, none at 3200 rpm; slip-ring-shaft critical speed 2830 rpm. The paper gives no
model data for it: this is a plausible machine of that class built like tg450 and tuned
to those observations (docs/calibration/make_tg1180.py; docs/tg450.md).
GENERATED by docs/calibration/make_tg1180.py --write; edit tgbuild.TG1180, not this file."""

HEADER_1180M = """tg1180 with the paper's fix for it: the slip-ring bearing span (NDE to END bearing)
lengthened by 1.2 m ("by more than one meter"), so that both slip-ring-shaft critical
speeds lie well below the 3000 rpm rated speed. Everything else as tg1180.
GENERATED by docs/calibration/make_tg1180.py --write; see docs/tg450.md."""
