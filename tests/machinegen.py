"""Random *valid* machine files for the band-layout and property tests, and the fuzzer.

:func:`machine_toml` turns a plain parameter dict into machine-file text
(docs/machine-file.md); :func:`draw_params` draws such a dict from a :class:`Picker`,
fed by a ``numpy.random.Generator`` (:func:`random_params`) or by hypothesis
(``tests/test_properties.py``). Every machine drawn is physically valid: positive masses and direct
coefficients, strictly increasing speed tables, hot-spot seats on the shaft with a
reference the file format accepts.
"""

from __future__ import annotations

import math


def _num(x) -> str:
    return repr(float(x))


def _list(xs) -> str:
    return "[" + ", ".join(_num(x) for x in xs) + "]"


def _coeff(key, base, table, rng_vals):
    """``key = value`` or a list over the table (``rng_vals`` are per-speed factors)."""
    if table is None or rng_vals is None:
        return f"{key} = {_num(base)}"
    return f"{key} = {_list(base * f for f in rng_vals)}"


def machine_toml(p: dict) -> str:
    """Machine-file text for parameters ``p`` (see :func:`random_params` for the keys)."""
    out = ['[machine]', f'name = "{p.get("name", "random")}"', "rated_speed_rpm = 3000", ""]
    out += ["[materials.steel]", "E = 2.07e11", "poisson = 0.3", "rho = 7850", ""]
    if p.get("max_element_length") is not None:
        out += ["[mesh]", f"max_element_length = {_num(p['max_element_length'])}", ""]
    for i, (length, od, bore, n_el) in enumerate(p["sections"]):
        out += ["[[shaft]]", f'name = "s{i}"', f"length = {_num(length)}", f"od = {_num(od)}",
                'material = "steel"']
        if bore:
            out.append(f"id = {_num(bore)}")
        if n_el:
            out.append(f"elements = {int(n_el)}")
        out.append("")
    for i, (z, mass, Id, Ip) in enumerate(p.get("disks", ())):
        out += ["[[disk]]", f'name = "d{i}"', f"z = {_num(z)}", f"mass = {_num(mass)}",
                f"Id = {_num(Id)}", f"Ip = {_num(Ip)}", ""]
    for kind in ("bearing", "seal"):
        for b in p.get(kind + "s", ()):
            speeds = b.get("speeds_rpm")
            out += [f"[[{kind}]]", f'name = "{b["name"]}"', f"z = {_num(b['z'])}"]
            if speeds is not None:
                out.append(f"speeds_rpm = {_list(speeds)}")
            for key, base in b["coeffs"].items():
                out.append(_coeff(key, base, speeds, b.get("factors", {}).get(key)))
            if b.get("pedestal"):
                m, kx, ky, cx, cy = b["pedestal"]
                out += ["", f"[{kind}.pedestal]", f"mass = {_num(m)}", f"kx = {_num(kx)}",
                        f"ky = {_num(ky)}", f"cx = {_num(cx)}", f"cy = {_num(cy)}"]
            out.append("")
    for i, h in enumerate(p.get("hotspots", ())):
        out += ["[[hotspot]]", f'name = "H{i}"', f"z0 = {_num(h['z0'])}", f"z1 = {_num(h['z1'])}",
                f"diameter = {_num(h['diameter'])}", f'reference = "{h["reference"]}"']
        if h.get("housing"):
            out += ['motion = "relative"', f'housing = "{h["housing"]}"']
        out.append("")
    return "\n".join(out)


def shaft_length(p: dict) -> float:
    return sum(s[0] for s in p["sections"])


class Picker:
    """Numbers for :func:`draw_params`: ``u(lo, hi)`` uniform, ``i(lo, hi)`` integer in
    [lo, hi], ``b(prob)`` a coin. From a numpy Generator, or from hypothesis's ``draw``."""

    def __init__(self, rng=None, draw=None):
        self.rng, self.draw = rng, draw

    def mm(self, lo, hi) -> float:
        """A length or position in [lo, hi] m, rounded to the millimetre as on a drawing
        (hypothesis would otherwise place a bearing 1e-7 m from a section end, and an
        element that short makes every eigenvalue ill-conditioned: kappa ~ 1e12)."""
        return min(max(round(self.u(lo, hi), 3), lo), hi)

    def u(self, lo=0.0, hi=1.0) -> float:
        if self.draw is not None:
            from hypothesis import strategies as st

            return self.draw(st.floats(lo, hi))
        return float(self.rng.uniform(lo, hi))

    def i(self, lo, hi) -> int:
        if self.draw is not None:
            from hypothesis import strategies as st

            return self.draw(st.integers(lo, hi))
        return int(self.rng.integers(lo, hi + 1))

    def b(self, prob=0.5) -> bool:
        return self.u() < prob


def draw_params(pk: Picker, *, n_bearings=None, pedestals=None, max_elements=40) -> dict:
    """A random valid machine: 1-5 sections (bores, fixed element counts), 2-4 bearings
    anywhere (overhangs), cross-coupled and tabulated over speed or constant, in pedestals
    or grounded, 0-2 seals (negative direct stiffness allowed), 0-3 disks, 1-3 hot spots
    anywhere on the shaft, meshes of 2 to ``max_elements`` elements over the length."""
    sections = []
    for _ in range(pk.i(1, 5)):
        od = pk.mm(0.08, 0.9)
        bore = pk.mm(0.01, 0.6 * od) if pk.b(0.3) else 0.0
        n_el = pk.i(1, 5) if pk.b(0.3) else 0
        sections.append((pk.mm(0.2, 3.0), od, bore, n_el))
    p = {"sections": sections}
    L = shaft_length(p)
    p["max_element_length"] = L / pk.i(2, max_elements)
    nb = n_bearings or pk.i(2, 4)
    gap = 0.02 * L  # bearings anywhere on the shaft, at least 2 % of its length apart
    zs = [round(z + i * gap, 3) for i, z in enumerate(sorted(pk.mm(0.0, L - (nb - 1) * gap) for _ in range(nb)))]
    p["bearings"] = [_support(pk, f"B{i}", z, "bearing", pedestals) for i, z in enumerate(zs)]
    p["seals"] = [_support(pk, f"S{i}", pk.mm(0.0, L), "seal", False) for i in range(pk.i(0, 2))]
    p["disks"] = [(pk.mm(0.0, L), pk.u(10, 2000), pk.u(0, 50), pk.u(0, 100)) for _ in range(pk.i(0, 3))]
    p["hotspots"] = _hotspots(pk, p, pk.i(1, 3))
    return p


def random_params(rng, **kw) -> dict:
    """:func:`draw_params` from a numpy Generator."""
    return draw_params(Picker(rng=rng), **kw)


def _hotspots(pk, p, count):
    """Seats anywhere on the shaft; reference = "bearings" when at least two bearings lie
    outside the seat, else "seat"; relative motion only where a pedestal exists."""
    L = shaft_length(p)
    bz = [b["z"] for b in p["bearings"]]
    peds = [b["name"] for b in p["bearings"] if b.get("pedestal")]
    hot = []
    for _ in range(count):
        w = round(min(0.02 + 0.2 * pk.u() * L, 0.5 * L), 3)
        z0 = pk.mm(0.0, L - w)
        z1 = round(z0 + w, 3)
        outside = [z for z in bz if z < z0 - 1e-6 or z > z1 + 1e-6]
        ref = "bearings" if len(outside) >= 2 and pk.b(0.8) else "seat"
        h = {"z0": z0, "z1": z1, "diameter": pk.u(0.05, 0.55), "reference": ref}
        if peds and pk.b(0.3):
            h["housing"] = peds[pk.i(0, len(peds) - 1)]
        hot.append(h)
    return hot


def _support(pk, name, z, kind, pedestal):
    k = 10 ** pk.u(7, 9.5)
    c = k * 10 ** pk.u(-5, -3)
    zero = pk.b(0.3)  # exactly zero cross-coupling (stored zeros in the blocks)
    coeffs = {
        "kxx": k * (-0.5 if kind == "seal" and pk.b(0.3) else 1.0),
        "kyy": k * pk.u(0.5, 3),
        "kxy": 0.0 if zero else k * pk.u(-0.3, 0.3),
        "kyx": 0.0 if zero else k * pk.u(-0.3, 0.3),
        "cxx": c, "cyy": c * pk.u(0.5, 3),
        "cxy": 0.0 if zero else c * pk.u(-0.1, 0.1),
        "cyx": 0.0,
    }
    b = {"name": name, "z": float(z), "coeffs": coeffs}
    if pk.b(0.6):
        ns = pk.i(2, 6)
        speeds = [round(pk.u(0, 3000), 1)]
        for _ in range(ns - 1):
            speeds.append(round(speeds[-1] + pk.u(100, 1500), 1))
        b["speeds_rpm"] = speeds
        b["factors"] = {key: [pk.u(0.6, 1.4) for _ in range(ns)] for key in coeffs if pk.b(0.6)}
    want_ped = pk.b(0.6) if pedestal is None else pedestal
    if kind == "bearing" and want_ped:
        m = 10 ** pk.u(2, 4)
        kp = k * 10 ** pk.u(-0.5, 0.5)
        b["pedestal"] = (m, kp, kp * pk.u(0.5, 2), 0.03 * 2 * math.sqrt(kp * m), 0.0)
    return b
