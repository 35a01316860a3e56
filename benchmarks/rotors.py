"""Benchmark rotors, built in code so the benchmarks need no files."""

import numpy as np

from model.rotor import Bearing, Disk, HotSpotSeat, Material, Pedestal, Rotor, ShaftSegment, assemble

STEEL = Material("steel", 2.07e11, 7.96e10, 7850.0)


def generator_like(n_nodes=100):
    """A 10 m three-bearing generator-like rotor with an overhung slip-ring shaft.

    ``n_nodes`` shaft nodes (4 DOFs each) plus 6 pedestal DOFs: 100 nodes -> 406 DOFs.
    Two slip-ring hot spots on the overhung part; anisotropic, cross-coupled, speed
    dependent bearings in pedestals.
    """
    z = np.linspace(0.0, 10.0, n_nodes)
    segs = []
    for i in range(n_nodes - 1):
        zm = 0.5 * (z[i] + z[i + 1])
        od = 1.0 if 1.5 < zm < 6.5 else 0.45 if zm < 8.0 else 0.3
        segs.append(ShaftSegment(i, z[i + 1] - z[i], 0.0, od, 0.0, od, STEEL))

    def node(x):
        return int(np.argmin(np.abs(z - x)))

    speeds = tuple(np.linspace(0, 600, 7))
    s = np.linspace(0, 1, 7)

    def brg(tag, x, k):
        co = {"kxx": k * (1 + 0.3 * s), "kyy": 2.5 * k * (1 + 0.2 * s), "kxy": 0.2 * k * s, "kyx": -0.4 * k * s,
              "cxx": np.full(7, k * 2e-4), "cyy": np.full(7, k * 3e-4)}
        return Bearing(tag, node(x), speeds, co, Pedestal(3000, 3000, 1.5 * k, 3 * k, 2e5, 2e5))

    # seats of two elements at least, so that coarse meshes keep both hot spots
    i1 = node(8.3)
    i2 = max(node(8.5), i1 + 2)
    i3 = max(node(8.6), i2)
    i4 = max(node(8.8), i3 + 2)
    rotor = Rotor(
        "generator_like",
        tuple(z),
        tuple(segs),
        (Disk(node(8.9), 300.0, 8.0, 15.0),),
        (brg("DE", 0.8, 1.5e9), brg("NDE", 7.2, 1.2e9), brg("END", 9.8, 4e8)),
        (HotSpotSeat("SR1", float(z[i1]), float(z[i2]), 0.35, 12e-6),
         HotSpotSeat("SR2", float(z[i3]), float(z[i4]), 0.35, 12e-6)),
        rated_speed=377.0,
    )
    return assemble(rotor)
