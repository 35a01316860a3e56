"""Diagnosis: which hot spot and which heat-input mechanism explain a measured spiral.

Pure numerics over the model (THEORY.md section 9; Eckert et al., section 4.4). The input
is one :class:`SegmentObservation` per steady-speed segment with a tracked spiral
z_j(t) = c_j + b_j exp((alpha + i omega) t) (probe j); the output a :class:`Diagnosis`:
a ranking of candidates (hot spot or hot-spot group x mechanism, plus "none of these")
with probabilities and the evidence behind each, an identifiability verdict with its
reason, and for the winner the stability margin, the speed ranges where spirals grow and
the governing rotor mode.

Likelihood model (docs/diagnosis.md gives the derivation)
---------------------------------------------------------
For candidate c = (hot spots H, mechanism k) and a segment at speed W, the measured
thermal eigenvalue lam = alpha + i (W + omega) must be a root of the exact reduced
problem (THEORY.md section 6)

    F(lam) x = [(lam + u) I + Q0 - v (lam / W)^k E_H(lam)] x = 0,   u = q, v = h q,

with Q0 = [[0, W], [-W, 0]] per hot spot and E_H = S H(lam) K_R T restricted to H. At
the measured lam this is one complex equation in two real unknowns (u, v): solved by
Newton from the quasi-static closed form lam - iW = -u + v G_k (one banded LU per
segment serves every candidate). Then

* feasibility: u = q > 0 and v = h q > 0 (direction and growth, the paper's Table 3);
  an infeasible segment costs the Mahalanobis distance chi^2 of (u, v) to the
  quadrant, with the (u, v) covariance propagated from alpha_std, omega_std and a
  relative model error of the eigenvalue (``eig_model_error``);
* cross-speed consistency: theta_s = (ln q_s, ln h_s) must equal
  (ln q0, ln p0 + (k + 1) ln W_s - ln q0) for one physical (p0, q0), up to a random
  effect of ``random_effect`` (ln units) per segment; the weighted least-squares fit of
  (ln q0, ln p0) gives chi^2_cross. A limit circle (saturated heat input) constrains q
  only, and the linear h predicted there must not lie below the threshold it sits at;
* q and h within the plausible ranges (soft edges, ``edge_width`` in ln units);
* probe pattern: b_j = A phi_j (phi the hot-spot mode at the probes, A complex free),
  complex Gaussian errors b_std_j with a relative model error ``pattern_model_error``
  and a floor ``pattern_floor`` x max|b|: chi^2 = sum |b_j - A phi_j|^2 / sigma_j^2;
* groups of hot spots: the matched thermal mode must be the dominant one.

log L_c = -chi^2_cross / 2 - sum (infeasible chi^2) / 2 - sum chi^2_pattern - penalties.
Every candidate has the same free parameters (q0, p0 and one complex A per segment),
so these profile likelihoods compare fairly. "None of these" fits everything exactly but
has 2 free eigenvalue parameters per segment and a free complex ratio per extra probe:
it pays ``none_penalty`` per additional real parameter (AIC for 1.0). Probabilities:
P_c ~ prior_c exp(temperature log L_c), calibrated on benchmarks/bench_diagnosis.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from spiralwatch_errors import ModelError, SolverError, SpiralwatchError

from .candidates import (
    GROWTH_LABELS, NONE, RPM, Candidate, DiagnosisError, DiagnosisSettings, SegmentObservation, candidates,
    describe_location, family_label, hotspot_families,
)
from .likelihood import _SegmentModel, _evaluate, _none_loglik, _probe_shortage
from .results import CandidateResult, Diagnosis, Evidence, SegmentFit, WinnerSummary
from .summary import chart_for, default_chart_speeds, governing_mode, summarize_winner, unstable_ranges

# the diagnosis API in one place: candidates.py (inputs, candidates), likelihood.py (the
# numerics), results.py (result types), summary.py (winner summary), this module (diagnose)
__all__ = [
    "Candidate", "CandidateResult", "Diagnosis", "DiagnosisError", "DiagnosisSettings", "Evidence",
    "GROWTH_LABELS", "NONE", "RPM", "SegmentObservation", "SegmentFit", "WinnerSummary", "candidates",
    "chart_for", "default_chart_speeds", "describe_location", "diagnose", "family_label", "governing_mode",
    "hotspot_families",
    "summarize_winner", "unstable_ranges",
]


# =========================================================================== main entry


def diagnose(
    system,
    observations,
    *,
    q_range=(1e-5, 5e-2),
    mechanisms=None,
    hotspots=None,
    prior=None,
    settings: DiagnosisSettings | None = None,
    summarize: bool = True,
    operating_speed_rpm: float | None = None,
    chart_speeds_rpm=None,
) -> Diagnosis:
    """Rank hot-spot x mechanism candidates against tracked spirals.

    Parameters
    ----------
    system : RotorSystem
    observations : sequence of SegmentObservation
    q_range : (float, float)
        Plausible dissipation rate q, 1/s (soft edges).
    mechanisms, hotspots : sequence of str, optional
        Restrict the candidates (default: all three mechanisms, every declared hot spot).
    prior : dict, optional
        Prior weights: keys a mechanism, a family label ("SR1+SR2"), a candidate key
        ("SR1 / velocity") or "none"; unlisted weights are 1 (none: ``none_prior``).
    settings : DiagnosisSettings, optional
    summarize : bool
        Compute the winner's stability chart, margins and governing mode.
    operating_speed_rpm : float, optional
        Default: the speed of the longest used segment.

    Returns
    -------
    Diagnosis
    """
    st = settings or DiagnosisSettings()
    st = replace(st, q_range=tuple(float(x) for x in q_range))
    if not (0 < st.q_range[0] < st.q_range[1]):
        raise DiagnosisError(f"q_range={q_range} must be 0 < low < high (1/s)")
    obs_all = tuple(observations)
    if not obs_all:
        raise DiagnosisError("no segment observations: nothing to diagnose")
    for o in obs_all:
        if not isinstance(o, SegmentObservation):
            raise DiagnosisError(f"observations must be SegmentObservation, not {type(o).__name__}")
    notes = []
    used = tuple(i for i, o in enumerate(obs_all)
                 if (o.turns_observed >= st.min_turns if o.heat_input else o.alpha_per_s < -2 * o.alpha_std))
    for i, o in enumerate(obs_all):
        if i not in used and not o.heat_input:
            notes.append(f"segment {i} at {o.speed_rpm:g} rpm (heat input off): no significant decay; not used")
        elif i not in used:
            notes.append(f"segment {i} at {o.speed_rpm:g} rpm: {o.turns_observed:.2f} turns observed "
                         f"(< {st.min_turns:g}): period and growth not determined; not used")
    cands = candidates(system, mechanisms, hotspots, st.groups)
    names_all = [h.name for h in system.hotspots]
    hot_index = {n: i for i, n in enumerate(names_all)}
    probe_names = [p.name for p in system.probes]
    obs = [obs_all[i] for i in used]
    if not any(o.heat_input for o in obs):
        obs, used = [], ()

    if not obs:
        turns = [o.turns_observed for o in obs_all if o.heat_input]
        reason = (f"not identifiable from these data: less than a quarter turn observed "
                  f"(at most {max(turns, default=0.0):.2f} turns); the centre and the "
                  "rotating part cannot be separated, so neither period nor growth is known")
        ranking = tuple(CandidateResult(c, 1.0 / (len(cands) + 1), 0.0, None, None, None, None, (), (), ())
                        for c in cands) + (CandidateResult(None, 1.0 / (len(cands) + 1), 0.0, None, None, None,
                                                           None, (), (), ()),)
        return Diagnosis(system.name, obs_all, used, ranking, (), False, reason, None, None, None, None,
                         tuple(notes), st)

    # model pieces per segment: one banded LU at the measured eigenvalue
    C = np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))
    seg_models = []
    for o in obs:
        seg_models.append(_SegmentModel(system, o, names_all, C))
    unknown = sorted({p for o in obs for p in o.probes if p not in probe_names})
    if unknown:
        notes.append(f"probes not in the machine model (ignored for the pattern test): {', '.join(unknown)}")
    pattern_counts = [sum(1 for p in o.probes if p in probe_names) for o in obs]

    results = []
    for c in cands:
        ll, fits, ev, q, qf, p, pf, hseg = _evaluate(c, seg_models, obs, hot_index, probe_names, st)
        results.append([c, ll, fits, ev, q, qf, p, pf, hseg])
    ll_none, extra = _none_loglik(obs, pattern_counts, st)

    # priors: families x mechanisms equal; inside a family its members share the weight
    prior = dict(prior or {})
    members = {}
    for c in cands:
        members.setdefault((c.family, c.mechanism), []).append(c)
    w = []
    for c in cands:
        wt = 1.0 / len(members[(c.family, c.mechanism)])
        for key in (c.mechanism, c.family, c.location, c.key):
            if key in prior:
                wt *= float(prior[key])
        w.append(wt)
    w = np.array(w)
    w = (1.0 - st.none_prior) * w / w.sum() if w.sum() > 0 else w
    w_none = float(prior.get("none", st.none_prior))
    logs = np.array([r[1] for r in results] + [ll_none])
    lw = np.log(np.maximum(np.append(w, w_none), 1e-300))
    z = lw + st.temperature * logs
    z -= z.max()
    post = np.exp(z)
    post /= post.sum()

    ranked = []
    for (c, ll, fits, ev, q, qf, p, pf, hseg), pr in zip(results, post[:-1]):
        ranked.append(CandidateResult(c, float(pr), float(ll), q, qf, p, pf, hseg,
                                      tuple(f for f in fits if f is not None), tuple(ev)))
    none_ev = (Evidence("free fit", True, float(extra),
                        f"fits every segment and probe exactly with {extra} more free parameters than a "
                        f"candidate (cost {st.none_penalty:g} each)"),)
    ranked.append(CandidateResult(None, float(post[-1]), float(ll_none), None, None, None, None, (), (), none_ev))
    ranked.sort(key=lambda r: -r.probability)

    fam_prob: dict = {}
    for r in ranked:
        key = (NONE, None) if r.candidate is None else (r.candidate.family, r.candidate.mechanism)
        fam_prob[key] = fam_prob.get(key, 0.0) + r.probability
    families = tuple(sorted(((f, m, pr) for (f, m), pr in fam_prob.items()), key=lambda t: -t[2]))
    # "none of these" is the catch-all for data no candidate explains: it cannot win over a
    # candidate that passes every one of its tests (it then ranks after those candidates)
    clean = [r for r in ranked if r.candidate is not None and r.failed == 0 and r.passed > 0]
    if families[0][0] == NONE and clean:
        ok = {(r.candidate.family, r.candidate.mechanism) for r in clean}
        first = tuple(f for f in families if (f[0], f[1]) in ok)
        families = first + tuple(f for f in families if f not in first)
        best = clean[0]
        notes.append(f"'none of these' (p {fam_prob[(NONE, None)]:.2f}) is not the verdict: {best.label} passes "
                     f"all its {best.passed} tests")

    # verdict
    top_f, top_m, top_p = families[0]
    second_p = families[1][2] if len(families) > 1 else 0.0
    reasons = []
    n_probes = max(pattern_counts) if pattern_counts else 0
    speeds = sorted({round(o.speed_rpm, 3) for o in obs if o.heat_input})
    rivals = [family_label(f, m) for f, m, pr in families[1:] if pr * st.ambiguity_ratio >= top_p]
    identifiable = top_f != NONE and top_p >= st.min_probability and top_p >= st.ambiguity_ratio * second_p
    if top_f == NONE and top_p >= st.min_probability:
        reasons.append("none of the declared hot spots and mechanisms explains the spiral (direction, growth, "
                       "cross-speed consistency or probe pattern fail for every candidate)")
    elif not identifiable:
        reasons.append(f"{len(rivals) + 1} explanations fit about equally well "
                       f"({family_label(top_f, top_m)} {top_p:.2f}"
                       + "".join(f"; {x}" for x in rivals[:5]) + ")")
        if n_probes <= 1:
            reasons.append(f"{_probe_shortage(n_probes, unknown)}: the probe-pattern test is void, so locations "
                           "with the same direction and growth cannot be told apart")
        if len(speeds) == 1:
            reasons.append("one speed only: every candidate with the right direction and growth fits its "
                           "(alpha, omega) exactly (two numbers, two unknowns q and h)")
        if len(used) < len(obs_all):
            reasons.append(f"{len(obs_all) - len(used)} segment(s) with less than a quarter turn unused")
    winner = None
    if top_f != NONE:
        winner = max((r for r in ranked if r.candidate is not None and r.candidate.family == top_f
                      and r.candidate.mechanism == top_m), key=lambda r: r.probability)
    if not identifiable:
        reason = "not identifiable from these data: " + "; ".join(reasons)
    else:
        # the verdict is about the family (its members' probabilities added); the member that
        # explains the data best is named apart from it
        member = "" if winner.label == family_label(top_f, top_m) else \
            f"; identified member: {winner.label} (p {winner.probability:.2f})"
        reason = (f"{family_label(top_f, top_m)} with probability {top_p:.2f}{member} "
                  f"(runner-up {family_label(families[1][0], families[1][1])} "
                  f"{second_p:.2f})" if len(families) > 1 else f"{family_label(top_f, top_m)}{member}")
        if n_probes <= 1:
            notes.append(f"{_probe_shortage(n_probes, unknown)}: the probe-pattern test is void; the verdict rests "
                         "on direction, growth and cross-speed consistency")
    summary = None
    if summarize and identifiable and winner is not None and winner.q is not None:
        try:
            summary = summarize_winner(system, winner, obs, top_f, operating_speed_rpm=operating_speed_rpm,
                                       chart_speeds_rpm=chart_speeds_rpm)
        except (SolverError, ModelError) as err:
            notes.append(f"winner summary failed: {err}")
    saturation = None
    if summarize and identifiable and winner is not None and any(o.growth_label == "limit_circle" for o in obs):
        # a limit circle: h0 (small-amplitude heat ratio) and s_sat with the winner's model
        from .limitfit import saturation_from_observations

        try:
            saturation = saturation_from_observations(system, obs, winner.mechanism, winner.hotspots)
        except SpiralwatchError as err:
            notes.append(f"limit circle: h0 and s_sat not estimated: {err}")
    return Diagnosis(
        saturation=saturation,
        machine=system.name, observations=obs_all, used=used, ranking=tuple(ranked), families=families,
        identifiable=bool(identifiable), reason=reason, winner=winner if identifiable else None,
        winner_family=top_f if identifiable else None, winner_probability=top_p if identifiable else None,
        summary=summary, notes=tuple(notes), settings=st,
    )


