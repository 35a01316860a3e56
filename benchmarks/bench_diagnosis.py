"""Diagnosis benchmark: identify hot spot and mechanism from synthetic tracked spirals.

Cases are generated with the model itself (thermal_modes, the exact thermal eigenvalue
and its probe pattern), on machines with at least three candidate locations:

* ``sr_bench``: demo_sr (generator with slip-ring shaft) plus DE journal, NDE journal
  (relative to its pedestal) and an H2-seal hot spot: families SR1+SR2, DE journal,
  NDE journal, H2 seal;
* ``compressor_bench``: compressor_seal (ROSS rotor) with the balance-drum hot spot
  plus journal hot spots at both bearings (reference = "seat") and an impeller-eye seal;
* ``tg450`` when it is shipped (its own hot spots), else skipped.

A case: random machine, true location (a single hot spot or a whole family), random
mechanism, q log-uniform in [2e-4, 1e-2] 1/s, a heat ratio 0.3 to 2.5 times the
threshold at the first speed (or |h G| 0.3 to 3 where there is none), one to three
speeds in 50-115 % of rated, one to eight probes (at most the machine's), a segment of
0.5 to 10 h sampled every 60 s, noise 0.2 to 1.5 um per sample on a rotating part of
5 to 30 um at the largest probe. Measurement errors of (alpha, omega, b) are drawn from
the Cramer-Rao covariance (centre unknown) inflated by a factor 1 to 2 (a practical
estimator does worse than the bound), plus 3 % model error on the pattern. One case
in ten hides the true family from the candidates ("none of these" is then right, or
"not identifiable").

Metrics (targets of issue 6):

* top-1 (family and mechanism) on cases with >= 1 full turn at >= 2 speeds: >= 90 %;
* calibration: answers given with probability >= 0.9 are right in >= 90 % of cases;
* thin data (< 1/4 turn, or one probe at one speed): "not identifiable" rather than a
  wrong confident (>= 0.9) answer.

    python benchmarks/bench_diagnosis.py [--cases 300] [--seed 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

# one BLAS thread before numpy is imported (as the command line does): the in-process stages
# below otherwise time a multi-threaded OpenBLAS fighting the other processes on a shared machine
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import model  # noqa: E402
from model.thermal import shared_heat_ratio, thermal_modes, loop_gains  # noqa: E402
from monitor.tracking.crb import crb  # noqa: E402
from monitor.diagnosis.diagnosis import NONE, SegmentObservation, diagnose, hotspot_families  # noqa: E402

RPM = math.pi / 30
MECHS = ("displacement", "velocity", "acceleration")

_SR_EXTRA = """  { name = "DE journal", z0 = 0.2, z1 = 0.4, diameter = 0.30 },
  { name = "NDE journal", z0 = 4.35, z1 = 4.55, diameter = 0.30, motion = "relative", housing = "NDE" },
  { name = "H2 seal", z0 = 3.95, z1 = 4.15, diameter = 0.45 },
"""

_COMP_EXTRA = """
[[hotspot]]
name = "DE journal"
z0 = 0.199
z1 = 0.2865
diameter = 0.1143
reference = "seat"

[[hotspot]]
name = "NDE journal"
z0 = 1.3745
z1 = 1.476
diameter = 0.1143
reference = "seat"

[[hotspot]]
name = "eye seal"
z0 = 0.887
z1 = 0.9565
diameter = 0.15
"""

_cache: dict = {}


def build_machine(name: str):
    """The benchmark machines (assembled; cached)."""
    if name in _cache:
        return _cache[name]
    mdir = ROOT / "model" / "machines"
    if name == "sr_bench":
        text = (mdir / "demo_sr.toml").read_text()
        i = text.index("hotspot = [")
        j = text.index("]\n", i)
        text = text[:j] + _SR_EXTRA + text[j:]
        text = text.replace('name = "demo_sr"', 'name = "sr_bench"')
    elif name == "compressor_bench":
        text = (mdir / "compressor_seal.toml").read_text()
        text = text.replace('ross = "compressor.ross.toml"', f'ross = "{(mdir / "compressor.ross.toml").as_posix()}"')
        text = text.replace('name = "compressor_seal"', 'name = "compressor_bench"') + _COMP_EXTRA
    else:
        sys_ = model.load_machine(name)
        _cache[name] = sys_
        return sys_
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"{name}.toml"
        p.write_text(text)
        sys_ = model.load_machine(p)
    _cache[name] = sys_
    return sys_


def available_machines():
    out = ["sr_bench", "compressor_bench"]
    if (ROOT / "model" / "machines" / "tg450.toml").exists():
        out.append("tg450")
    return out


def _threshold_scale(system, W, mech, names):
    """A heat ratio scale at W: 1 / Re G of the group's dominant quasi-static mode, or 1/|G|."""
    g = loop_gains(system, W, mech, names)
    if len(names) == 1:
        G = g[names[0]]
    else:  # group: the quasi-static mode with the largest Re G
        from model.thermal import ReducedProblem
        from monitor.diagnosis.likelihood import _quasi_static_gains

        E0 = ReducedProblem(system, W, names).E(1j * W, derivative=False)[0]
        Gs, _ = _quasi_static_gains(E0, W, model.MECHANISMS[mech])
        G = Gs[np.argmax(Gs.real)]
    return (1.0 / G.real, True) if G.real > 0 else (1.0 / abs(G), False)


def generate_case(rng, machine=None, *, hide_prob=0.1, n_speeds=None, n_probes=None, thin=None, rich=False):
    """One random case: (system, observations, truth dict, candidate hot spots)."""
    machine = machine or rng.choice(available_machines())
    system = build_machine(machine)
    names = [h.name for h in system.hotspots]
    fams = hotspot_families(names)
    rated = system.rated_speed / RPM
    # draw location, mechanism, speeds, q and h until every speed shows a plausible spiral:
    # period 10 min to 12 h, growth or decay slower than e per 10 minutes
    for attempt in range(200):
        fam = fams[rng.integers(len(fams))]
        active = (fam[rng.integers(len(fam))],) if len(fam) > 1 and rng.random() < 0.5 else fam
        mech = MECHS[rng.integers(3)]
        k = model.MECHANISMS[mech]
        S = int(n_speeds or (rng.integers(2, 4) if rich else rng.integers(1, 4)))
        for _ in range(50):
            rpm = np.sort(rng.uniform(0.5, 1.15, S) * rated)
            if S == 1 or np.min(np.diff(rpm)) > 0.04 * rated:
                break
        rpm = np.round(rpm, -1)
        q = float(np.exp(rng.uniform(np.log(2e-4), np.log(1e-2))))
        W1 = rpm[0] * RPM
        scale, has_thr = _threshold_scale(system, W1, mech, list(active))
        h1 = scale * float(np.exp(rng.uniform(np.log(0.3), np.log(2.5) if has_thr else np.log(3.0))))
        p = h1 * q / W1 ** (k + 1)
        eigs = []
        for r in rpm:
            W = r * RPM
            h = p * W ** (k + 1) / q
            tm = thermal_modes(system, W, shared_heat_ratio(system, W, mech, h, q, list(active)))
            eigs.append((r, h, tm))
        if all(2 * np.pi / 43200 <= abs(tm.omega_rad_s[0]) <= 2 * np.pi / 600
               and abs(tm.alpha_per_s[0]) <= 1 / 600 for _, _, tm in eigs):
            break
    nprobe_all = len(system.probes)
    npr = int(n_probes or rng.integers(1, 9))
    npr = min(npr, nprobe_all)
    probes = [system.probes[i].name for i in rng.choice(nprobe_all, npr, replace=False)]
    obs = []
    truth_eigs = []
    for r, h, tm in eigs:
        i = 0  # dominant mode (modes are sorted by growth rate)
        a, om = float(tm.alpha_per_s[i]), float(tm.omega_rad_s[i])
        truth_eigs.append((r, a, om, h))
        phi = dict(zip(tm.probes, tm.probe_phasors[i]))
        amp = float(np.exp(rng.uniform(np.log(5), np.log(30))))
        sig = float(np.exp(rng.uniform(np.log(0.2), np.log(1.5))))
        turns = 0.1 if thin else float(np.exp(rng.uniform(np.log(1.1 if rich else 0.15), np.log(6.0))))
        dur = float(np.clip(turns * 2 * np.pi / abs(om), 1200.0, 24 * 3600.0))
        if a > 0:
            dur = min(dur, max(4.0 / a, 1200.0))  # growth of at most e^4 in the segment
        t = np.arange(0.0, dur, 60.0)
        b_true = np.array([phi[pn] for pn in probes]) * amp
        b_true = np.where(np.abs(b_true) < 1e-6 * amp, 1e-6 * amp, b_true)
        try:
            cr = crb(t, b_true, a, om, sig)
            cov = cr.cov
        except Exception:  # noqa: BLE001 - singular: treat as unmeasurable
            cov = None
        infl = float(rng.uniform(1.0, 2.0))
        n = len(probes)
        if cov is None or not np.all(np.isfinite(cov)):
            sa = so = abs(om) + 1e-3
            bs = np.full(n, amp)
            da, do, db = 0.0, 0.0, np.zeros(n, complex)
            rho = 0.0
        else:
            # b indices in the CRB order: (re c, im c, re b, im b) per probe, then alpha, omega
            idx = []
            for j in range(n):
                idx += [4 * j + 2, 4 * j + 3]
            idx += [4 * n, 4 * n + 1]
            Cs = cov[np.ix_(idx, idx)] * infl**2
            Cs = 0.5 * (Cs + Cs.T)
            try:
                L = np.linalg.cholesky(Cs + 1e-30 * np.eye(len(idx)))
                e = L @ rng.normal(size=len(idx))
            except np.linalg.LinAlgError:
                w_, V = np.linalg.eigh(Cs)
                e = V @ (np.sqrt(np.maximum(w_, 0)) * rng.normal(size=len(idx)))
            db = e[0:2 * n:2] + 1j * e[1:2 * n:2]
            da, do = e[-2], e[-1]
            sa, so = math.sqrt(Cs[-2, -2]), math.sqrt(Cs[-1, -1])
            rho = float(np.clip(Cs[-2, -1] / (sa * so), -0.99, 0.99))
            bs = np.sqrt(np.diag(Cs)[0:2 * n:2] + np.diag(Cs)[1:2 * n:2])
        # model error of the pattern (3 %) on top of the estimation error
        me = 0.03 * np.abs(b_true) * (rng.normal(size=n) + 1j * rng.normal(size=n)) / math.sqrt(2)
        b_obs = b_true + db + me
        a_obs, om_obs = a + da, om + do
        turns = abs(om_obs) * dur / (2 * np.pi)
        obs.append(SegmentObservation(
            speed_rpm=float(r), t_start=0.0, t_end=dur, alpha_per_s=a_obs, alpha_std=sa, omega_rad_s=om_obs,
            omega_std=so, turns_observed=turns, probes=tuple(probes), b=tuple(b_obs), b_std=tuple(bs),
            alpha_omega_corr=rho))
    hidden = rng.random() < hide_prob
    cand_hot = None
    if hidden:
        cand_hot = [n for n in names if n not in fam]
        if not cand_hot:  # one family only (tg450: SR1+SR2): nothing left to hide it among
            hidden, cand_hot = False, None
    truth = {"machine": machine, "family": "+".join(fam), "active": active, "mechanism": mech, "q": q, "p": p,
             "speeds_rpm": rpm.tolist(), "eigs": truth_eigs, "hidden": hidden, "n_probes": npr}
    return system, obs, truth, cand_hot


def run(n_cases=200, seed=1, verbose=False, machines=None):
    rng = np.random.default_rng(seed)
    rows = []
    t0 = time.time()
    for c in range(n_cases):
        mach = None if machines is None else machines[c % len(machines)]
        rich = c % 2 == 0  # every other case: two or three speeds with more than a turn each
        thin = (not rich) and rng.random() < 0.15
        system, obs, truth, cand_hot = generate_case(rng, mach, thin=thin, rich=rich)
        d = diagnose(system, obs, hotspots=cand_hot, summarize=False)
        top = d.families[0] if d.families else (NONE, None, 0.0)
        full_turn_speeds = len({o.speed_rpm for o in obs if o.turns_observed >= 1.0})
        if truth["hidden"]:
            correct_top = top[0] == NONE
        else:
            correct_top = top[0] == truth["family"] and top[1] == truth["mechanism"]
        ans = d.answer
        if ans is None:
            ans_correct = None
        else:
            ans_correct = (not truth["hidden"]) and ans[0] == truth["family"] and ans[1] == truth["mechanism"]
        rows.append({
            "case": c, "stratum": "rich" if rich else ("thin" if thin else "random"), "machine": truth["machine"], "family": truth["family"], "active": "+".join(truth["active"]),
            "mechanism": truth["mechanism"], "hidden": truth["hidden"], "speeds": len(obs),
            "probes": truth["n_probes"], "max_turns": max(o.turns_observed for o in obs),
            "full_turn_speeds": full_turn_speeds, "top": f"{top[0]} / {top[1]}", "top_p": float(top[2]),
            "top_correct": bool(correct_top), "identifiable": d.identifiable,
            "answer_p": None if ans is None else float(ans[2]), "answer_correct": ans_correct,
            "thin": bool(max(o.turns_observed for o in obs) < 0.25 or (len(obs) == 1 and truth["n_probes"] == 1)),
        })
        if verbose:
            r = rows[-1]
            print(f"{c:4d} {r['machine']:17s} {r['active']:22s} {r['mechanism']:12s} S={r['speeds']} "
                  f"P={r['probes']} turns={r['max_turns']:.2f} hidden={int(r['hidden'])} -> {r['top']} "
                  f"{r['top_p']:.2f} {'ok' if r['top_correct'] else 'WRONG'} id={int(r['identifiable'])}",
                  flush=True)
    elapsed = time.time() - t0
    return rows, elapsed


def metrics(rows):
    def frac(sel, key):
        sel = list(sel)
        return (sum(1 for r in sel if r[key]) / len(sel)) if sel else None, len(sel)

    rich = [r for r in rows if r["full_turn_speeds"] >= 2 and not r["hidden"]]
    top1, n_rich = frac(rich, "top_correct")
    conf = [r for r in rows if r["answer_p"] is not None and r["answer_p"] >= 0.9]
    cal, n_conf = frac(conf, "answer_correct")
    thin = [r for r in rows if r["thin"]]
    thin_wrong = sum(1 for r in thin if r["answer_correct"] is False and r["answer_p"] >= 0.9)
    thin_ni = sum(1 for r in thin if not r["identifiable"])
    hidden = [r for r in rows if r["hidden"]]
    hidden_wrong = sum(1 for r in hidden if r["answer_p"] is not None and r["answer_p"] >= 0.9)
    answered = [r for r in rows if r["answer_p"] is not None]
    bins = []
    for lo, hi in ((0.5, 0.7), (0.7, 0.9), (0.9, 0.99), (0.99, 1.01)):
        sel = [r for r in answered if lo <= r["answer_p"] < hi]
        if sel:
            bins.append({"p_range": [lo, min(hi, 1.0)], "n": len(sel),
                         "mean_p": float(np.mean([r["answer_p"] for r in sel])),
                         "correct": sum(1 for r in sel if r["answer_correct"]) / len(sel)})
    top_all, n_all = frac([r for r in rows if not r["hidden"]], "top_correct")
    return {
        "cases": len(rows),
        "top1_rich": top1, "n_rich": n_rich, "target_top1_rich": 0.9,
        "calibration_p90": cal, "n_answers_p90": n_conf, "target_calibration": 0.9,
        "thin_cases": len(thin), "thin_not_identifiable": thin_ni, "thin_wrong_confident": thin_wrong,
        "hidden_cases": len(hidden), "hidden_wrong_confident": hidden_wrong,
        "top1_all": top_all, "n_all": n_all,
        "answered": len(answered), "answered_correct": sum(1 for r in answered if r["answer_correct"]),
        "reliability": bins,
    }


# --------------------------------------------------------------------------- speed (issue 16)

def tg450_scenario(schedule, events, *, duration="12 h", seed=16, hotspots=("SR1",), h=1.75, saturation_um_pp=None,
                   unbalance_orbit_um_pp=20.0):
    """Scenario TOML text on tg450: velocity heat input at ``hotspots`` (h at 3600 rpm, q for a
    1 h period there, optionally rational saturation), six bearing probes, residual unbalance
    scaled to ``unbalance_orbit_um_pp`` at SR1; ``schedule`` [(t_min, rpm)], ``events``
    [(t_min, kind)]. Shared by this benchmark and the tests (tests/test_diagnosis_consistency.py)."""
    out = [f"""[scenario]
name = "bench"
machine = "tg450"
start = "2021-06-14T08:00:00+00:00"
duration = "{duration}"
seed = {seed}
[sampling]
interval_s = 20
jitter_s = 2
truth_interval_s = 60
[storage]
deadband_um_pp = 1.0
deadband_deg = 1.0
heartbeat_s = 180
[[unbalance]]
z = 6.0
me_kg_m = 0.05
angle_deg = 0
[unbalance_target]
hotspot = "SR1"
orbit_um_pp = {unbalance_orbit_um_pp}
speed_rpm = 3600
[probes]
names = ["DE X", "DE Y", "NDE X", "NDE Y", "END X", "END Y"]
noise_um_pp = 0.5
noise_deg = 0.5
"""]
    for n in hotspots:
        out.append(f'[[hotspot]]\nname = "{n}"\nmechanism = "velocity"\nq_period_s = 3600\nh = {h}\n'
                   'h_speed_rpm = 3600\nactive = false\n'
                   + (f'saturation_um_pp = {saturation_um_pp}\nsaturation = "rational"\n' if saturation_um_pp else ""))
    for k, (t, rpm) in enumerate(schedule):
        out.append(f'[[schedule]]\nt = "{t} min"\nspeed_rpm = {rpm}\n' + ("ramp_s = 300\n" if k else ""))
    for t, kind in events:
        out.append(f'[[event]]\nt = "{t} min"\nkind = "{kind}"\n')
    return "".join(out)


# one slip ring, three speeds: brush runs with straight returns after them
SURVEY_SCHEDULE = [(0, 3200), (290, 3500), (520, 3600)]
SURVEY_EVENTS = [(30, "brushes_in"), (150, "brushes_out"), (315, "brushes_in"), (350, "brushes_out"),
                 (545, "brushes_in"), (580, "brushes_out")]


def _run_child(cmd, env, cwd=None):
    """Wall and CPU (user + system) of one child process, s."""
    import resource
    import subprocess

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=cwd)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _timed(cmds, repeat, pycache=None):
    """Best-of-``repeat`` (wall, CPU of that run) of each child process of ``cmds``, s.

    ``cmds``: (argv, cwd) pairs, run in turn ``repeat`` times (interleaved: a load that
    changes during the runs affects them alike). ``pycache``: a directory for Python's
    bytecode cache (PYTHONPYCACHEPREFIX, written; one subdirectory per command): the
    project's modules are then compiled once, in a first run not counted, as an installed
    package runs; None keeps the caller's setting (with PYTHONDONTWRITEBYTECODE=1 and no
    __pycache__ in the source tree every run compiles them from source).
    """
    envs = []
    for i, _ in enumerate(cmds):
        env = dict(os.environ, CI="true", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        if pycache is not None:
            env.pop("PYTHONDONTWRITEBYTECODE", None)
            env["PYTHONPYCACHEPREFIX"] = str(Path(pycache) / str(i))
        envs.append(env)
    if pycache is not None:
        for (cmd, cwd), env in zip(cmds, envs):
            _run_child(cmd, env, cwd)
    best = [None] * len(cmds)
    for _ in range(repeat):
        for i, ((cmd, cwd), env) in enumerate(zip(cmds, envs)):
            r = _run_child(cmd, env, cwd)
            if best[i] is None or r[0] < best[i][0]:
                best[i] = r
    return best


# what `spiralwatch diagnose` imports before it computes anything: the command line with the
# diagnose plugin, then the MCAP reader, the diagnosis, the summary's and the limit-circle fit's modules
_IMPORTS = ("import monitor.cli as c; c._load_plugins('diagnose'); import monitor.io.mcapfile, "
            "monitor.diagnosis.diagnosis, monitor.diagnosis.observe, monitor.diagnosis.limitfit, "
            "monitor.tracking.batch, model.stability, model.campbell, scipy.optimize")


def speed(repeat=3, baseline=None):
    """Wall and CPU of ``spiralwatch diagnose`` on recordings of three speed segments.

    Recordings: the shipped speed survey (if present) and one simulated here (one slip ring,
    velocity heat input, 3200/3500/3600 rpm). Baselines in the same run: the command line's
    start-up alone (``spiralwatch --help``: Python, numpy, scipy, the model imports), so the
    ratio shows how much the diagnosis adds to it, and with ``baseline`` (the Python of
    another checkout's environment, e.g. main's ``.venv/bin/python``) the same command of
    that checkout, interleaved with this one's runs. Also the in-process stages (read,
    observations, diagnose without and with the winner summary) of one run.
    """
    if "tg450" not in model.available_machines():
        return None
    exe = [sys.executable, "-m", "monitor.cli"]
    recs = []
    shipped = ROOT / "recordings" / "speed_survey.mcap"
    if shipped.exists():
        recs.append(("recordings/speed_survey.mcap", shipped))
    tmp = Path(tempfile.mkdtemp(prefix="bench_diag_"))
    (tmp / "survey.toml").write_text(tg450_scenario(SURVEY_SCHEDULE, SURVEY_EVENTS))
    _timed([(exe + ["simulate", str(tmp / "survey.toml"), "-o", str(tmp / "survey.mcap")], ROOT)], 1)
    recs.append(("simulated 3-speed, one slip ring", tmp / "survey.mcap"))
    base, imports = _timed([(exe + ["--help"], ROOT), ([sys.executable, "-c", _IMPORTS], ROOT)], repeat)
    rows = []
    from monitor.diagnosis.observe import observations_from_recording
    from monitor.io.csvfile import read_any

    system = model.load_machine("tg450")
    for name, path in recs:
        args = ["-m", "monitor.cli", "diagnose", str(path), "--machine", "tg450", "--json"]
        # the baseline runs in an empty directory: ``python -m`` puts the working directory first on
        # sys.path, which would import this checkout's modules instead of its own
        cmds = [([sys.executable] + args, ROOT)] + ([([str(baseline)] + args, tmp)] if baseline else [])
        timed = _timed(cmds, repeat)
        cached = _timed(cmds, repeat, pycache=tmp / f"pycache{len(rows)}")
        (wall, cpu), (wall_c, cpu_c) = timed[0], cached[0]
        t0 = time.perf_counter()
        rec = read_any(path, frame=False)
        t1 = time.perf_counter()
        obs, _rows, _ = observations_from_recording(rec)
        t2 = time.perf_counter()
        diagnose(system, obs, summarize=False)
        t3 = time.perf_counter()
        d = diagnose(system, obs)
        t4 = time.perf_counter()
        row = {"recording": name, "wall_s": wall, "cpu_s": cpu, "ratio_to_startup": wall / base[0],
               "wall_bytecode_cached_s": wall_c, "cpu_bytecode_cached_s": cpu_c,
               "read_s": t1 - t0, "observe_s": t2 - t1, "diagnose_s": t3 - t2, "diagnose_summary_s": t4 - t3,
               "answer": None if d.answer is None else f"{d.answer[0]} / {d.answer[1]}"}
        if baseline:
            row.update(baseline_wall_s=timed[1][0], baseline_cpu_s=timed[1][1], baseline_wall_bytecode_cached_s=
                       cached[1][0], baseline_cpu_bytecode_cached_s=cached[1][1])
        rows.append(row)
    return {"startup_wall_s": base[0], "startup_cpu_s": base[1], "imports_wall_s": imports[0], "imports_cpu_s": imports[1],
            "repeat": repeat, "rows": rows, "target_wall_s": 2.0, "baseline": str(baseline) if baseline else None}


def _print_speed(sp):
    print(f"diagnose speed (best of {sp['repeat']} runs; baseline: CLI start-up 'spiralwatch --help' "
          f"{sp['startup_wall_s']:.2f} s wall, {sp['startup_cpu_s']:.2f} s CPU; target <= {sp['target_wall_s']:g} s wall)")
    if sp.get("imports_wall_s") is not None:
        print(f"  of which imports (start-up plus the modules diagnose loads, no computing): "
              f"{sp['imports_wall_s']:.2f} s wall, {sp['imports_cpu_s']:.2f} s CPU")
    print("| recording | wall (s) | CPU (s) | wall / start-up | read | observe | diagnose | + summary | answer |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in sp["rows"]:
        print(f"| {r['recording']} | {r['wall_s']:.2f} | {r['cpu_s']:.2f} | {r['ratio_to_startup']:.2f} | "
              f"{r['read_s']:.2f} | {r['observe_s']:.2f} | {r['diagnose_s']:.2f} | {r['diagnose_summary_s']:.2f} | "
              f"{r['answer']} |")
    env = "PYTHONDONTWRITEBYTECODE=1" if os.environ.get("PYTHONDONTWRITEBYTECODE") else "this environment"
    for r in sp["rows"]:
        print(f"  {r['recording']}: {r['wall_bytecode_cached_s']:.2f} s wall, {r['cpu_bytecode_cached_s']:.2f} s CPU "
              f"with Python's bytecode cache (as an installed package runs; the table: {env})")
    if sp.get("baseline"):
        print(f"against the baseline {sp['baseline']} (the same command of its checkout, runs interleaved):")
        print("| recording | cache | wall (s) | baseline wall (s) | wall ratio | CPU (s) | baseline CPU (s) | CPU ratio |")
        print("|---|---|---|---|---|---|---|---|")
        for r in sp["rows"]:
            for label, suf in (("none", ""), ("bytecode", "_bytecode_cached")):
                w, bw = r[f"wall{suf}_s"], r[f"baseline_wall{suf}_s"]
                c, bc = r[f"cpu{suf}_s"], r[f"baseline_cpu{suf}_s"]
                print(f"| {r['recording']} | {label} | {w:.2f} | {bw:.2f} | {w / bw:.2f} | {c:.2f} | {bc:.2f} | "
                      f"{c / bc:.2f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-speed", action="store_true", help="skip the diagnose timing on 3-speed recordings")
    ap.add_argument("--repeat", type=int, default=3, help="timing runs per recording (best is reported)")
    ap.add_argument("--baseline", metavar="PYTHON", type=Path,
                    help="also time diagnose with this interpreter (another checkout's environment, e.g. "
                         "/work/main/.venv/bin/python), interleaved, and print the ratios")
    a = ap.parse_args(argv)
    sp = None if a.no_speed else speed(a.repeat, a.baseline)
    if a.cases <= 0:  # the timing alone
        if sp is not None and not a.json:
            _print_speed(sp)
        elif a.json:
            print(json.dumps({"speed": sp}))
        return 0
    rows, elapsed = run(a.cases, a.seed, verbose=a.verbose and not a.json)
    m = metrics(rows)
    m["seconds"] = elapsed
    m["machines"] = available_machines()
    m["speed"] = sp
    if a.json:
        print(json.dumps(m))
        return 0
    if sp is not None:
        _print_speed(sp)
    print(f"diagnosis benchmark: {m['cases']} cases on {', '.join(m['machines'])} ({elapsed:.0f} s)")
    print(f"  top-1 (>= 1 turn at >= 2 speeds): {m['top1_rich']:.3f} of {m['n_rich']}  (target >= 0.90)")
    if m["calibration_p90"] is not None:
        print(f"  answers with p >= 0.9 correct:   {m['calibration_p90']:.3f} of {m['n_answers_p90']}  (target >= 0.90)")
    print(f"  thin data: {m['thin_cases']} cases, {m['thin_not_identifiable']} not identifiable, "
          f"{m['thin_wrong_confident']} wrong confident")
    print(f"  hidden true family: {m['hidden_cases']} cases, {m['hidden_wrong_confident']} confident (wrong) answers")
    print(f"  top-1 all visible cases: {m['top1_all']:.3f} of {m['n_all']}; answered {m['answered']}, "
          f"{m['answered_correct']} correct")
    for b in m["reliability"]:
        print(f"    p in [{b['p_range'][0]:.2f}, {b['p_range'][1]:.2f}): n={b['n']:3d} mean p={b['mean_p']:.3f} "
              f"correct={b['correct']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
