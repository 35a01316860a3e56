"""Limit cycles (issue 19): model.limit against long runs of the slow-time simulator.

For each case (machine, speed, saturation law, h0, s_sat) the simulator
(monitor.apps.simulate) runs until the spiral has settled on its limit circle (a 1 %
residual unbalance starts it); the circle's radius at every probe (mean distance of the
noiseless 1x phasor from its mean over the last turn), the hot-spot orbits and the turning
rate are compared with model.limit.limit_cycle. Requirement: radius within 5 %.
Speed is a ratio measured in the same run: simulation time / model time per case.

    python benchmarks/bench_limit.py [--full] [--hours 30] [--json]
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

args = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
args.add_argument("--full", action="store_true", help="all speeds x laws x (h0, s_sat) x machines (slower)")
args.add_argument("--hours", type=float, default=30.0, help="simulated duration per case, h (default 30)")
args.add_argument("--json", action="store_true", help="print one JSON object")
opts = args.parse_args()
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import model  # noqa: E402
from model.limit import SaturationLaw, limit_cycle  # noqa: E402
from monitor.apps.scenario import parse_scenario  # noqa: E402
from monitor.apps.simulate import simulate  # noqa: E402

RPM = np.pi / 30
Q = 1e-3


def scenario(machine, rpm, law, h0, s_sat, hours):
    return {
        "scenario": {"name": "bench_limit", "machine": machine, "start": "2021-06-15T00:00:00+00:00",
                     "duration": f"{hours} h"},
        "sampling": {"interval_s": 600, "truth_interval_s": 60},
        "unbalance": [{"z": 13.0, "me_kg_m": 0.01}],
        "unbalance_target": {"hotspot": "SR1", "orbit_um_pp": 0.01 * s_sat},
        "hotspot": [{"name": n, "mechanism": "velocity", "q": Q, "h": h0, "h_speed_rpm": rpm,
                     "saturation_um_pp": s_sat, "saturation": law} for n in ("SR1", "SR2")],
        "schedule": [{"t": 0, "speed_rpm": rpm}],
    }


cases = [("tg450", rpm, law, 6.64, 20.0) for rpm in (3200, 3500, 3600) for law in ("rational", "tanh")]
cases += [("tg450", rpm, "rational", 1.75, 60.0) for rpm in (3200, 3500, 3600)]
if opts.full:
    cases += [("tg450", rpm, "tanh", 1.75, 60.0) for rpm in (3200, 3500, 3600)]
    cases += [("tg450-modified", rpm, law, 6.64, 20.0) for rpm in (3600, 4000) for law in ("rational", "tanh")]
systems = {}
rows = []
for machine, rpm, law, h0, s_sat in cases:
    system = systems.setdefault(machine, model.load_machine(machine))
    t0 = time.perf_counter()
    lc = limit_cycle(system, rpm * RPM, "velocity", h0, SaturationLaw(law, s_sat), q=Q)
    t_model = time.perf_counter() - t0
    row = {"machine": machine, "speed_rpm": rpm, "law": law, "h0": h0, "s_sat_um_pp": s_sat, "status": lc.status}
    if not lc.exists:
        rows.append(row)
        continue
    hours = max(opts.hours, 3 * lc.period_s / 3600)
    t0 = time.perf_counter()
    truth = simulate(parse_scenario(scenario(machine, rpm, law, h0, s_sat, hours))).recording.truth
    t_sim = time.perf_counter() - t0
    t = truth["t_s"].to_numpy() - truth["t_s"].iloc[0]
    last = t >= t[-1] - lc.period_s
    err = []
    for j, p in enumerate(lc.probes):
        z = (truth[f"z_re_um[{p}]"] + 1j * truth[f"z_im_um[{p}]"]).to_numpy()[last]
        err.append(2 * np.mean(np.abs(z - z.mean())) / lc.probe_radius_um_pp[j] - 1)
    orb = [np.mean(truth[f"orbit_um_pp[{h}]"].to_numpy()[last]) / lc.orbit_um_pp[j] - 1
           for j, h in enumerate(lc.hotspots)]
    big = lc.probes[int(np.argmax(lc.probe_radius_um_pp))]
    z = (truth[f"z_re_um[{big}]"] + 1j * truth[f"z_im_um[{big}]"]).to_numpy()[last]
    rate = np.polyfit(t[last], np.unwrap(np.angle(z - z.mean())), 1)[0]
    row.update({"orbit_um_pp": float(np.max(lc.orbit_um_pp)), "period_min": lc.period_s / 60, "stable": lc.stable,
                "max_radius_error": float(np.max(np.abs(err))), "max_orbit_error": float(np.max(np.abs(orb))),
                "rate_error": float(rate / lc.omega_rad_s - 1), "simulated_h": hours,
                "model_s": t_model, "simulation_s": t_sim, "speed_ratio": t_sim / t_model})
    rows.append(row)

done = [r for r in rows if "max_radius_error" in r]
summary = {"cases": len(rows), "compared": len(done),
           "worst_radius_error": max((r["max_radius_error"] for r in done), default=None),
           "within_5_percent": all(r["max_radius_error"] < 0.05 for r in done),
           "median_speed_ratio": float(np.median([r["speed_ratio"] for r in done])) if done else None}
if opts.json:
    print(json.dumps({"rows": rows, "summary": summary}))
else:
    print("model.limit vs the slow-time simulator (velocity model, q = 1e-3 1/s, 1 % residual unbalance)")
    print(f"{'machine':15s} {'rpm':>5s} {'law':8s} {'h0':>5s} {'s_sat':>5s} {'orbit':>7s} {'period':>7s} "
          f"{'radius err':>10s} {'orbit err':>9s} {'rate err':>9s} {'sim/model':>9s}")
    for r in rows:
        head = f"{r['machine']:15s} {r['speed_rpm']:5g} {r['law']:8s} {r['h0']:5g} {r['s_sat_um_pp']:5g}"
        if "max_radius_error" not in r:
            print(f"{head}  {r['status']}")
            continue
        print(f"{head} {r['orbit_um_pp']:7.2f} {r['period_min']:7.1f} {r['max_radius_error']:10.1e} "
              f"{r['max_orbit_error']:9.1e} {abs(r['rate_error']):9.1e} {r['speed_ratio']:8.0f}x")
    print(f"worst radius error {summary['worst_radius_error']:.2e} (requirement 5 %: "
          f"{'met' if summary['within_5_percent'] else 'NOT met'}); the model is {summary['median_speed_ratio']:.0f}x "
          "faster than the simulation (median)")
