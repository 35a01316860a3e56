"""Random *valid* machine files for the band-layout and property tests, and the fuzzer.

:func:`machine_toml` turns a plain parameter dict into machine-file text
(docs/machine-file.md); :func:`random_params` draws such a dict from a
``numpy.random.Generator``; ``tests/test_properties.py`` draws it with hypothesis
instead. Every machine drawn is physically valid: positive masses and direct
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


def finish(p: dict, pick) -> dict:
    """Add hot spots (``pick(kind, *args)`` draws a number) valid for the bearings of ``p``.

    ``pick("u")`` is uniform in [0, 1), ``pick("i", n)`` an integer in [0, n).
    A seat lies anywhere on the shaft; it uses reference = "bearings" when at least two
    bearings lie outside it, else "seat"; relative motion only where a pedestal exists.
    """
    L = shaft_length(p)
    bz = [b["z"] for b in p["bearings"]]
    peds = [b["name"] for b in p["bearings"] if b.get("pedestal")]
    hot = []
    for _ in range(p.pop("n_hotspots")):
        w = 0.02 + 0.2 * pick("u") * L
        w = min(w, 0.5 * L)
        z0 = pick("u") * (L - w)
        z1 = z0 + w
        outside = [z for z in bz if z < z0 - 1e-6 or z > z1 + 1e-6]
        ref = "bearings" if len(outside) >= 2 and pick("u") < 0.8 else "seat"
        h = {"z0": z0, "z1": z1, "diameter": 0.05 + 0.5 * pick("u"), "reference": ref}
        if peds and pick("u") < 0.3:
            h["housing"] = peds[pick("i", len(peds))]
        hot.append(h)
    p["hotspots"] = hot
    return p


def random_params(rng, *, n_bearings=None, pedestals=None) -> dict:
    """A random valid machine (2-4 bearings, cross-coupling, speed tables, pedestals,
    overhangs, seals, disks, hot spots anywhere, coarse to fine meshes)."""

    def pick(kind, n=None):
        return float(rng.random()) if kind == "u" else int(rng.integers(n))

    n_sec = int(rng.integers(1, 6))
    sections = []
    for _ in range(n_sec):
        od = float(rng.uniform(0.08, 0.9))
        bore = float(rng.uniform(0, 0.6) * od) if rng.random() < 0.3 else 0.0
        n_el = int(rng.integers(1, 6)) if rng.random() < 0.3 else 0
        sections.append((float(rng.uniform(0.2, 3.0)), od, bore, n_el))
    p = {"sections": sections, "max_element_length": float(rng.choice([0.05, 0.1, 0.2, 0.37, 0.6, 1.5]))}
    L = shaft_length(p)
    nb = n_bearings or int(rng.integers(2, 5))
    # bearings anywhere, overhangs allowed; at least 2 % of the length apart
    zs = sorted(rng.uniform(0, L, nb))
    for i in range(1, nb):
        zs[i] = min(max(zs[i], zs[i - 1] + 0.02 * L), L)
    p["bearings"] = [_support(rng, f"B{i}", z, "bearing", pedestals) for i, z in enumerate(zs)]
    p["seals"] = [_support(rng, f"S{i}", float(rng.uniform(0, L)), "seal", False)
                  for i in range(int(rng.integers(0, 3)))]
    p["disks"] = [(float(rng.uniform(0, L)), float(rng.uniform(10, 2000)), float(rng.uniform(0, 50)),
                   float(rng.uniform(0, 100))) for _ in range(int(rng.integers(0, 4)))]
    p["n_hotspots"] = int(rng.integers(1, 4))
    return finish(p, pick)


def _support(rng, name, z, kind, pedestal):
    k = 10 ** rng.uniform(7, 9.5)
    c = k * 10 ** rng.uniform(-5, -3)
    zero = rng.random() < 0.3  # exactly zero cross-coupling (explicit zeros in the blocks)
    coeffs = {
        "kxx": k * (-0.5 if kind == "seal" and rng.random() < 0.3 else 1.0),
        "kyy": k * rng.uniform(0.5, 3),
        "kxy": 0.0 if zero else k * rng.uniform(-0.3, 0.3),
        "kyx": 0.0 if zero else k * rng.uniform(-0.3, 0.3),
        "cxx": c, "cyy": c * rng.uniform(0.5, 3),
        "cxy": 0.0 if zero else c * rng.uniform(-0.1, 0.1),
        "cyx": 0.0,
    }
    b = {"name": name, "z": float(z), "coeffs": coeffs}
    if rng.random() < 0.6:
        ns = int(rng.integers(2, 7))
        b["speeds_rpm"] = [float(x) for x in sorted(rng.choice(range(100, 9000, 100), ns, replace=False))]
        b["factors"] = {key: [float(f) for f in rng.uniform(0.6, 1.4, ns)] for key in coeffs
                        if rng.random() < 0.6}
    want_ped = (rng.random() < 0.6) if pedestal is None else pedestal
    if kind == "bearing" and want_ped:
        m = 10 ** rng.uniform(2, 4)
        kp = k * 10 ** rng.uniform(-0.5, 0.5)
        b["pedestal"] = (m, kp, kp * rng.uniform(0.5, 2), 0.03 * 2 * math.sqrt(kp * m), 0.0)
    return b
