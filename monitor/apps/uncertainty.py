"""How sure is a diagnosis when the machine model is uncertain? A Monte-Carlo study.

The diagnosis matches measured spirals against a model whose bearing coefficients,
pedestals and hot-spot geometry are known only roughly. :func:`uncertainty_study` draws
N perturbed machines and diagnoses the same observations on each:

* every bearing and seal coefficient (k.., c.., at every table speed) is multiplied by
  exp(sigma_b g), g ~ N(0, 1), one g per coefficient (cross-coupled terms included);
* every pedestal stiffness and damping by exp(sigma_p g), its mass by exp(sigma_p g / 2);
* q is not an input: the diagnosis estimates q and h from the measured eigenvalue of each
  candidate, so its spread across draws is part of the result;
* the hot-spot diameter is not varied: the thermal state is the bow *deflection* (THEORY.md
  section 3), so D only scales the um/K figure and is absorbed in p; it cannot change a
  verdict. The seat length does change the thermal shape, but varying it needs a new mesh
  per draw (not done).

Draw i uses the seed ``seed + i``, so a study is reproducible and a Dask run (one task per
draw, :func:`run_draws`) equals a serial one. The result gives the share of draws that
agree with the nominal answer and the 5/50/95 % quantiles of the margin h*/h and of the
threshold at rated speed.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

import model
from monitor.apps.cluster import map_tasks
from spiralwatch_errors import ModelError

SCHEMA = "spiralwatch.diagnose.uncertainty/1"


@dataclass(frozen=True)
class UncertaintyRanges:
    """Log-normal standard deviations of the perturbation factors (dimensionless)."""

    bearing_sd: float = 0.1
    pedestal_sd: float = 0.1

    def __post_init__(self):
        for k in ("bearing_sd", "pedestal_sd"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 2):
                raise ModelError(f"uncertainty: {k}={v!r} must be a number in [0, 2]")

    def to_dict(self) -> dict:
        return {"bearing_sd": self.bearing_sd, "pedestal_sd": self.pedestal_sd}


def perturbed_system(spec, ranges: UncertaintyRanges, seed: int):
    """The machine ``spec`` with every uncertain parameter drawn once (seeded)."""
    rotor = model.load_rotor(spec)
    rng = np.random.default_rng(seed)
    bearings = []
    for b in rotor.bearings:
        coeffs = {k: np.asarray(v, float) * math.exp(ranges.bearing_sd * rng.standard_normal())
                  for k, v in sorted(b.coeffs.items())}
        ped = b.pedestal
        if ped is not None:
            f = {k: math.exp(ranges.pedestal_sd * rng.standard_normal()) for k in ("kx", "ky", "cx", "cy")}
            fm = math.exp(0.5 * ranges.pedestal_sd * rng.standard_normal())
            ped = replace(ped, kx=ped.kx * f["kx"], ky=ped.ky * f["ky"], cx=ped.cx * f["cx"], cy=ped.cy * f["cy"],
                          mx=ped.mx * fm, my=ped.my * fm)
        bearings.append(replace(b, coeffs=coeffs, pedestal=ped))
    return model.assemble(replace(rotor, bearings=tuple(bearings)))


def _answer(diag) -> str:
    if diag is None or not diag.identifiable or diag.answer is None:
        return "not identifiable"
    fam, mech, _ = diag.answer
    return f"{fam} / {mech}"


def one_draw(spec, observations, seed: int | None, ranges: UncertaintyRanges, hotspots=None, mechanisms=None) -> dict:
    """Diagnose ``observations`` on draw ``seed`` (None: the nominal machine); plain data."""
    from monitor.diagnosis.diagnosis import diagnose

    system = model.load_machine(spec) if seed is None else perturbed_system(spec, ranges, seed)
    diag = diagnose(system, observations, hotspots=hotspots, mechanisms=mechanisms)
    s = diag.summary
    fin = (lambda x: None if x is None or not math.isfinite(x) else float(x))
    return {"seed": seed, "answer": _answer(diag),
            "probability": float(diag.answer[2]) if diag.answer is not None else None,
            "q_per_s": fin(s.q) if s is not None else None, "margin": fin(s.margin) if s is not None else None,
            "h_star_rated": fin(s.h_star_rated) if s is not None else None}


def _quantiles(values) -> dict | None:
    v = np.array([x for x in values if x is not None], float)
    if v.size == 0:
        return None
    q = np.quantile(v, [0.05, 0.5, 0.95])
    return {"p05": float(q[0]), "p50": float(q[1]), "p95": float(q[2]), "n": int(v.size)}


@dataclass(frozen=True)
class UncertaintyResult:
    nominal: dict
    draws: tuple
    ranges: UncertaintyRanges

    @property
    def agreement(self) -> float:
        """Share of draws whose answer equals the nominal one."""
        return sum(d["answer"] == self.nominal["answer"] for d in self.draws) / max(len(self.draws), 1)

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "ranges": self.ranges.to_dict(), "n": len(self.draws), "nominal": self.nominal,
                "agreement": self.agreement, "answers": dict(Counter(d["answer"] for d in self.draws).most_common()),
                "margin": _quantiles(d["margin"] for d in self.draws),
                "h_star_rated": _quantiles(d["h_star_rated"] for d in self.draws),
                "q_per_s": _quantiles(d["q_per_s"] for d in self.draws), "draws": list(self.draws)}


def run_draws(spec, observations, n: int, *, ranges: UncertaintyRanges | None = None, seed: int = 0,
              hotspots=None, mechanisms=None, scheduler: str | None = None, workers: int = 0,
              progress=None) -> UncertaintyResult:
    """The nominal diagnosis plus ``n`` perturbed ones (serially, or on Dask as in fleet)."""
    if not isinstance(n, int) or n < 1 or n > 100_000:
        raise ModelError(f"uncertainty: n={n!r} draws must be a whole number in [1, 100000]")
    ranges = ranges or UncertaintyRanges()
    nominal = one_draw(spec, observations, None, ranges, hotspots, mechanisms)
    seeds = [seed + i for i in range(n)]
    draws, _ = map_tasks(one_draw, [(spec, observations, s, ranges, hotspots, mechanisms) for s in seeds],
                         scheduler=scheduler, workers=workers, progress=progress, name=lambda d: f"draw {d['seed']}")
    return UncertaintyResult(nominal=nominal, draws=tuple(draws), ranges=ranges)
