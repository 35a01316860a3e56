"""Diagnosis likelihood: per-segment inversion of the reduced problem, cross-speed fit, evidence.

The numerics behind the ranking (the model is stated in monitor/diagnosis/diagnosis.py and
docs/diagnosis.md): one banded LU per segment at the measured eigenvalue, Newton for
(u, v) = (q, h q), the cross-speed fit of (q0, p0), the probe-pattern test, and the
log-likelihood of a candidate and of "none of these".
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla
from scipy.special import chdtrc

from model.thermal import ReducedProblem, _Q, _small_eig, mechanism_order

from .candidates import Candidate, DiagnosisSettings, SegmentObservation
from .results import Evidence, SegmentFit


def _rows(idx):
    return np.array([r for i in idx for r in (2 * i, 2 * i + 1)], int)


def _quasi_static_gains(E0, W, k, q_ref=1e-3):
    """Quasi-static loop gains G_j and hot-spot shapes of the m modes (lam = iW)."""
    m2 = E0.shape[0]
    hs, vs = sla.eig(1j * W * np.eye(m2) + _Q(W, np.full(m2, q_ref)), q_ref * (1j**k) * E0)
    fin = np.isfinite(hs) & (np.abs(hs) > 0)
    idx = np.flatnonzero(fin)[np.argsort(np.abs(hs[fin]))][: m2 // 2]
    return 1.0 / hs[idx], vs[:, idx]


def _chi2_sf(x, dof):
    """Survival function of the chi^2 distribution, P(X > x) on dof degrees of freedom.

    scipy.special.chdtrc (the same numbers as scipy.stats.chi2.sf without importing
    scipy.stats, which costs the command line about 0.6 s).
    """
    return chdtrc(dof, x)


def _quadrant_chi2(m, C):
    """min (x - m)^T C^-1 (x - m) over x >= 0 (2-vector), and the minimiser."""
    if m[0] > 0 and m[1] > 0:
        return 0.0, m.copy()
    Ci = np.linalg.inv(C)
    best = (float(m @ Ci @ m), np.zeros(2))
    for i in (0, 1):
        j = 1 - i
        x = np.zeros(2)
        x[j] = m[j] - C[j, i] / C[i, i] * m[i]  # conditional mean given x_i = 0
        if x[j] >= 0:
            d = x - m
            c = float(d @ Ci @ d)
            if c < best[0]:
                best = (c, x)
    return best


def _edge_penalty(x, lo, hi, w):
    """Soft range: 0 inside [lo, hi], quadratic (ln units / w) outside; returns chi^2."""
    if x < lo:
        return ((lo - x) / w) ** 2
    if x > hi:
        return ((x - hi) / w) ** 2
    return 0.0


class _SegmentModel:
    """Everything a segment needs from the model: one banded LU at the measured lambda."""

    def __init__(self, system, obs: SegmentObservation, names, probe_rows):
        self.obs = obs
        W = obs.speed_rad_s
        self.W = W
        self.lam = complex(obs.alpha_per_s, W + obs.omega_rad_s)
        prob = ReducedProblem(system, W, names)
        self.E, self.dE, self.Y = prob.E(self.lam)
        self.E0 = prob.E(1j * W, derivative=False)[0]
        self.C = probe_rows  # (n_probes_model, n)
        self.qs: dict = {}

    def gains(self, idx, k):
        key = (tuple(idx), k)
        if key not in self.qs:
            r = _rows(idx)
            self.qs[key] = _quasi_static_gains(self.E0[np.ix_(r, r)], self.W, k)
        return self.qs[key]


def _solve_uv(E, dE, lam, W, k, u0, v0, x0, maxit=40):
    """Newton for (u, v) real with F(lam) = (lam + u) I + Q0 - v (lam/W)^k E singular."""
    m2 = E.shape[0]
    Q0 = _Q(W, np.zeros(m2))
    I = np.eye(m2)
    a = (lam / W) ** k
    aE = a * E
    u, v, x = float(u0), float(v0), x0
    scale = max(abs(u), abs(v) * float(np.abs(aE).max()), 1e-12)
    for _ in range(maxit):
        F = (lam + u) * I + Q0 - v * aE
        mu, y, x = _small_eig(F, x)
        yx = y.conj() @ x
        mu_v = -(y.conj() @ aE @ x) / yx
        J = np.array([[1.0, mu_v.real], [0.0, mu_v.imag]])
        try:
            step = np.linalg.solve(J, -np.array([mu.real, mu.imag]))
        except np.linalg.LinAlgError:
            return None
        u += step[0]
        v += step[1]
        if abs(step[0]) < 1e-10 * scale and abs(step[1]) * float(np.abs(aE).max()) < 1e-10 * scale:
            break
    else:
        if not (abs(step[0]) < 1e-6 * scale):
            return None
    F = (lam + u) * I + Q0 - v * aE
    mu, y, x = _small_eig(F, x)
    yx = y.conj() @ x
    mu_v = -(y.conj() @ aE @ x) / yx
    da = k * lam ** (k - 1) / W**k if k > 0 else 0.0
    dF = I - v * (da * E + a * dE)
    mu_l = (y.conj() @ dF @ x) / yx
    Juv = np.array([[1.0, mu_v.real], [0.0, mu_v.imag]])
    Jl = np.array([[mu_l.real, -mu_l.imag], [mu_l.imag, mu_l.real]])
    try:
        K = -np.linalg.solve(Juv, Jl)  # d(u, v) / d(alpha, omega)
    except np.linalg.LinAlgError:
        return None
    return u, v, x, K


def _pattern(obs: SegmentObservation, phi_by_probe: dict, st: DiagnosisSettings):
    """chi^2 of b_j = A phi_j over the probes the model knows; (chi2, dof, probes, A phi)."""
    common = [i for i, p in enumerate(obs.probes) if p in phi_by_probe]
    if len(common) < 2:
        return None, 0, tuple(obs.probes[i] for i in common), ()
    b = np.array([obs.b[i] for i in common])
    bs = np.array([obs.b_std[i] for i in common])
    phi = np.array([phi_by_probe[obs.probes[i]] for i in common])
    big = float(np.abs(b).max())
    sig2 = bs**2 + (st.pattern_model_error * np.abs(b)) ** 2 + (st.pattern_floor * big) ** 2
    sig2 = np.maximum(sig2, 1e-300)
    w = 1.0 / sig2
    den = float(np.sum(w * np.abs(phi) ** 2))
    if den <= 0:
        return float(np.sum(w * np.abs(b) ** 2)), 2 * (len(common) - 1), tuple(obs.probes[i] for i in common), tuple(0 * b)
    A = np.sum(w * np.conj(phi) * b) / den
    r = b - A * phi
    chi = float(np.sum(w * np.abs(r) ** 2))
    return chi, 2 * (len(common) - 1), tuple(obs.probes[i] for i in common), tuple(A * phi)


def _fit_segment(sm: _SegmentModel, idx, k, st: DiagnosisSettings, probe_names):
    """Best solution (over the group's modes) of the candidate at one segment."""
    obs = sm.obs
    W, lam = sm.W, sm.lam
    r = _rows(idx)
    E, dE, Y = sm.E[np.ix_(r, r)], sm.dE[np.ix_(r, r)], sm.Y[:, r]
    G, V = sm.gains(idx, k)
    d = lam - 1j * W
    sa, so = obs.alpha_std, obs.omega_std
    cov = obs.alpha_omega_corr * sa * so
    R = np.array([[sa**2, cov], [cov, so**2]]) + (st.eig_model_error * abs(d)) ** 2 * np.eye(2)
    if not obs.heat_input:
        # the bow decays fixed in the rotor: lambda = -q + iW, u = q = -alpha, v = 0 (known)
        j = int(np.argmax(G.real))
        x = V[:, j] / np.linalg.norm(V[:, j])
        u = -obs.alpha_per_s
        Cuv = np.array([[sa**2 + (st.eig_model_error * abs(obs.alpha_per_s)) ** 2, 0.0], [0.0, 0.0]])
        xr = Y @ x
        phi = sm.C @ xr if len(sm.C) else np.zeros(0, complex)
        pchi, pdof, pprobes, pmodel = _pattern(obs, dict(zip(probe_names, phi)), st)
        chi_inf = 0.0 if u > 0 else u**2 / Cuv[0, 0]
        fit = SegmentFit(
            speed_rpm=obs.speed_rpm, q=float(u), h=0.0, v=0.0, feasible=bool(u > 0), infeasible_chi2=float(chi_inf),
            loop_gain=complex(G[j]), dominant=True, pattern_chi2=pchi, pattern_dof=pdof, pattern_probes=pprobes,
            model_pattern=pmodel, uv_cov=tuple(map(tuple, Cuv)), shape=tuple(complex(z) for z in x))
        return (-0.5 * chi_inf - (pchi or 0.0), fit, xr)
    best = None
    for j in range(len(G)):
        g = G[j]
        if abs(g.imag) < 1e-14 * max(abs(g), 1e-300):
            v0 = 0.0
            u0 = -d.real
        else:
            v0 = d.imag / g.imag
            u0 = v0 * g.real - d.real
        sol = _solve_uv(E, dE, lam, W, k, u0, v0, V[:, j])
        if sol is None:
            continue
        u, v, x, K = sol
        Cuv = K @ R @ K.T
        feasible = u > 0 and v > 0
        dominant = bool(len(G) == 1 or g.real >= np.max(G.real) - 1e-12 * np.max(np.abs(G)))
        chi_inf = 0.0 if feasible else _quadrant_chi2(np.array([u, v]), Cuv)[0]
        xr = Y @ x
        phi = sm.C @ xr if len(sm.C) else np.zeros(0, complex)
        phi_by = dict(zip(probe_names, phi))
        pchi, pdof, pprobes, pmodel = _pattern(obs, phi_by, st)
        score = -0.5 * chi_inf - (pchi or 0.0) - (0.0 if dominant else st.dominance_penalty)
        fit = SegmentFit(
            speed_rpm=obs.speed_rpm, q=float(u), h=(float(v / u) if u > 0 else None), v=float(v),
            feasible=bool(feasible), infeasible_chi2=float(chi_inf), loop_gain=complex(g), dominant=dominant,
            pattern_chi2=pchi, pattern_dof=pdof, pattern_probes=pprobes, model_pattern=pmodel,
            uv_cov=tuple(map(tuple, Cuv)),
            shape=tuple(complex(z) for z in x / np.linalg.norm(x)),
        )
        if best is None or score > best[0]:
            best = (score, fit, xr)
    return best


def _global_fit(fits, obs_list, k, st: DiagnosisSettings):
    """One physical (q0, p0) for every segment of a candidate (profile likelihood).

    Data per segment: (u_s, v_s) = (q, h q) with covariance C_s (from alpha_std,
    omega_std and the eigenvalue model error). Model: u_s = q0 e^eta_q,s and
    v_s = p0 W_s^(k+1) e^eta_p,s with log-normal random effects eta ~ N(0, random_effect^2)
    profiled out. A limit circle keeps u_s and bounds v_s from below only (the linear heat
    input must reach the saturated one). Soft ranges of q0 and of h_s = v_s / u_s.
    Returns chi^2 (data and random effects), dof, q0, p0, their 1-sigma factors,
    the soft-range cost and per-segment predictions.
    """
    from scipy.optimize import least_squares

    segs = [(f, o) for f, o in zip(fits, obs_list) if f is not None]
    if not segs:
        return None
    sq, sp = st.random_effect
    W_ref = segs[0][1].speed_rad_s
    lqlo, lqhi = (math.log(x) for x in st.q_range)
    lhlo, lhhi = (math.log(x) for x in st.h_range)
    w = st.edge_width
    data = []
    for f, o in segs:
        C = np.array(f.uv_cov)
        lc = o.growth_label in ("limit_circle", "saturating", "heat_off")
        scale = ((o.speed_rad_s / W_ref) ** (k + 1))
        if not o.heat_input:
            data.append(("off", np.array([f.q, 0.0]), None, math.sqrt(C[0, 0]), None, scale))
        elif lc:
            data.append((lc, np.array([f.q, f.v]), None, math.sqrt(C[0, 0]), math.sqrt(C[1, 1]), scale))
        else:
            try:
                Li = np.linalg.inv(np.linalg.cholesky(C))
            except np.linalg.LinAlgError:
                Li = np.diag(1.0 / np.sqrt(np.maximum(np.diag(C), 1e-300)))
            data.append((lc, np.array([f.q, f.v]), Li, None, None, scale))
    n = len(data)

    def split(x):
        return x[0], x[1], x[2:2 + n], x[2 + n:2 + 2 * n]

    def resid(x, with_penalty=True):
        return _resid_jac(x, with_penalty, False)

    def jac(x):
        return _resid_jac(x, True, True)

    def _resid_jac(x, with_penalty, want_jac):
        # residual rows and, for want_jac, their exact Jacobian (the max(0, .) rows are
        # one-sided: zero slope where inactive); parameters (ln q0, ln v0, eta_q, eta_p)
        lq, lv, eq, ep = split(x)
        out = []
        jr = []  # per row: list of (column, derivative)
        pen = [max(0.0, lqlo - lq) / w, max(0.0, lq - lqhi) / w]
        jpen = [[(0, -1.0 / w)] if lq < lqlo else [], [(0, 1.0 / w)] if lq > lqhi else []]
        for i, (lc, uv, Li, su, sv, scale) in enumerate(data):
            u = math.exp(lq + eq[i])
            v = math.exp(lv + ep[i]) * scale
            cq, cp = 2 + i, 2 + n + i
            if lc == "off":
                out += [(uv[0] - u) / su, 0.0]
                jr += [[(0, -u / su), (cq, -u / su)], []]
            elif lc:
                out.append((uv[0] - u) / su)
                jr.append([(0, -u / su), (cq, -u / su)])
                out.append(max(0.0, uv[1] - v) / sv)
                jr.append([(1, -v / sv), (cp, -v / sv)] if uv[1] > v else [])
            else:
                out.extend(Li @ (uv - np.array([u, v])))
                for row in Li:
                    jr.append([(0, -row[0] * u), (cq, -row[0] * u), (1, -row[1] * v), (cp, -row[1] * v)])
            out += [eq[i] / sq, ep[i] / sp]
            jr += [[(cq, 1.0 / sq)], [(cp, 1.0 / sp)]]
            if lc != "off":
                lh = lv + ep[i] + math.log(scale) - lq - eq[i]
                dlh = [(1, 1.0), (cp, 1.0), (0, -1.0), (cq, -1.0)]
                pen += [max(0.0, lhlo - lh) / w, max(0.0, lh - lhhi) / w]
                jpen += [[(c, -d / w) for c, d in dlh] if lh < lhlo else [],
                         [(c, d / w) for c, d in dlh] if lh > lhhi else []]
        if not want_jac:
            return np.array(out + (pen if with_penalty else []))
        rows_j = jr + (jpen if with_penalty else [])
        J = np.zeros((len(rows_j), 2 + 2 * n))
        for r, entries in enumerate(rows_j):
            for c, d in entries:
                J[r, c] += d
        return J

    starts = []
    for lc, uv, _, _, _, sc in data:
        if lc != "off" and uv[0] > 0 and uv[1] > 0:
            starts.append((math.log(uv[0]), math.log(uv[1] / sc)))
    if not starts:
        ups = [max(uv[0], st.q_range[0]) for _, uv, *_r in data]
        vps = [max(uv[1] / sc, 1e-3 * max(uv[0], st.q_range[0])) for lc, uv, _, _, _, sc in data if lc != "off"]
        vps = vps or [1e-3 * ups[0]]
        starts.append((math.log(float(np.median(ups))), math.log(float(np.median(vps)))))
    if len(starts) > 3:
        starts = [starts[0], starts[len(starts) // 2], starts[-1]]
    best = None
    lo = np.concatenate([[lqlo - 8, -60.0], np.full(2 * n, -20.0)])
    hi = np.concatenate([[lqhi + 8, 10.0], np.full(2 * n, 20.0)])
    for lq0, lv0 in starts:
        x0 = np.concatenate([[np.clip(lq0, lo[0] + 1e-6, hi[0] - 1e-6), np.clip(lv0, lo[1] + 1e-6, hi[1] - 1e-6)],
                             np.zeros(2 * n)])
        try:
            sol = least_squares(resid, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0, xtol=1e-10, ftol=1e-10,
                                max_nfev=200)
        except (ValueError, FloatingPointError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    x = best.x
    r_data = resid(x, with_penalty=False)
    chi = float(r_data @ r_data)
    pen = float(2 * best.cost - chi)
    rows = sum(1 if d[0] else 2 for d in data)
    if all(d[0] == "off" for d in data):
        return None
    dof = max(rows - 2, 0)
    lq, lv, eq, ep = split(x)
    q0 = math.exp(lq)
    p0 = math.exp(lv) / W_ref ** (k + 1)
    # 1-sigma factors from the Jacobian of the first two parameters
    qf = pf = None
    try:
        J = best.jac
        covx = np.linalg.pinv(J.T @ J)
        qf = math.exp(min(math.sqrt(max(covx[0, 0], 0.0)), 50.0))
        pf = math.exp(min(math.sqrt(max(covx[1, 1], 0.0)), 50.0))
    except (np.linalg.LinAlgError, ValueError, OverflowError):
        pass
    preds = []
    for i, ((lc, uv, *_r), (f, o)) in enumerate(zip(data, segs)):
        u_lin = q0
        v_lin = p0 * o.speed_rad_s ** (k + 1)
        preds.append({"speed_rpm": o.speed_rpm, "limit_circle": lc is True, "heat_off": lc == "off",
                      "growth": o.growth_label,
                      "q": float(uv[0]), "v": float(uv[1]),
                      "q_model": u_lin, "h_model": v_lin / u_lin,
                      "h_seen": (uv[1] / uv[0]) if uv[0] > 0 else None})
    return {"chi2": chi, "dof": dof, "q": q0, "p": p0, "q_factor": qf, "p_factor": pf, "penalty": pen,
            "segments": preds, "rows": rows}


def _fmt_dir(x):
    return "forward" if x > 0 else "backward" if x < 0 else "none"


def _evaluate(cand: Candidate, seg_models, obs_list, hot_index, probe_names, st: DiagnosisSettings):
    k = mechanism_order(cand.mechanism)
    idx = [hot_index[n] for n in cand.hotspots]
    fits, ev = [], []
    loglik = 0.0
    for sm, o in zip(seg_models, obs_list):
        best = _fit_segment(sm, idx, k, st, probe_names)
        at = f"@{o.speed_rpm:g} rpm"
        if best is None:
            loglik -= 50.0
            ev.append(Evidence(f"solve {at}", False, None, "no real (q, h) solution of the reduced problem"))
            fits.append(None)
            continue
        _, f, _ = best
        fits.append(f)
        g = f.loop_gain
        if not o.heat_input:
            ev.append(Evidence(f"straight return {at}", f.q > 0, f.q,
                               f"heat input off: the bow decays at q = {-o.alpha_per_s:.3g} 1/s "
                               f"(+- {o.alpha_std:.2g}); compared with the candidate's q below"))
        else:
            # the paper's direction / growth tests (quasi-static loop gain of the matched mode)
            pred_dir = _fmt_dir(g.imag)
            ev.append(Evidence(
                f"direction {at}", o.direction == pred_dir or abs(o.omega_rad_s) < 2 * o.omega_std, o.omega_rad_s,
                f"observed {o.direction}; the model turns {pred_dir} for h > 0 (Im G = {g.imag:.3g})"))
            gl = o.growth_label
            if gl == "growing":
                ok = g.real > 0
                ev.append(Evidence(
                    f"growth {at}", ok, (1.0 / g.real) if g.real > 0 else None,
                    "observed growing; " + (f"the model can grow above h* ~ {1 / g.real:.3g}" if ok
                                            else "the model cannot grow at this speed (Re G <= 0: no threshold)")))
            elif gl == "decaying":
                ev.append(Evidence(f"growth {at}", True, (1.0 / g.real) if g.real > 0 else None,
                                   "observed decaying; possible for h below the threshold"
                                   + (f" h* ~ {1 / g.real:.3g}" if g.real > 0 else " (none at this speed)")))
            else:  # saturating or a limit circle: the linear heat input reaches the threshold
                ok = g.real > 0
                ev.append(Evidence(f"growth {at}", ok, (1.0 / g.real) if ok else None,
                                   f"observed {gl.replace('_', ' ')}; " + (
                                       f"the linear h must reach h* ~ {1 / g.real:.3g}, the saturated h falls to "
                                       "it" if ok else "the model cannot grow at this speed (Re G <= 0)")))
            ev.append(Evidence(f"h > 0 {at}", f.v > 0, f.h, f"h q = {f.v:.3g} 1/s implied"))
            ev.append(Evidence(f"q > 0 {at}", f.q > 0, f.q, f"q = {f.q:.3g} 1/s implied"))
            if not f.feasible:
                ev.append(Evidence(f"feasibility {at}", f.infeasible_chi2 < 4.0, f.infeasible_chi2,
                                   f"(q, h q) lies chi^2 = {f.infeasible_chi2:.3g} outside q > 0, h > 0"))
        if not f.dominant:
            loglik -= st.dominance_penalty
            ev.append(Evidence(f"dominant mode {at}", False, None,
                               "the matched thermal mode of the group is not its fastest-growing one"))
        if f.pattern_chi2 is None:
            ev.append(Evidence(f"probe pattern {at}", None, None,
                               f"void: {len(f.pattern_probes)} probe(s) known to the model "
                               f"({', '.join(f.pattern_probes) or 'none'}); needs two or more"))
        else:
            loglik -= f.pattern_chi2
            pv = float(_chi2_sf(2 * f.pattern_chi2, f.pattern_dof))
            worst = ""
            if f.pattern_probes:
                bi = {p: o.b[o.probes.index(p)] for p in f.pattern_probes}
                errs = [(abs(bi[p] - mz), p, mz) for p, mz in zip(f.pattern_probes, f.model_pattern)]
                _, wp, wz = max(errs, key=lambda t: t[0])
                bo = bi[wp]
                ratio = abs(bo) / abs(wz) if abs(wz) > 0 else float("inf")
                dph = math.degrees(np.angle(bo / wz)) if abs(wz) > 0 else float("nan")
                worst = f"; worst {wp}: measured/model {ratio:.2f}, phase {dph:+.0f} deg"
            ev.append(Evidence(f"probe pattern {at}", pv > 0.01, pv,
                               f"chi^2 = {2 * f.pattern_chi2:.3g} on {f.pattern_dof} dof over "
                               f"{len(f.pattern_probes)} probes{worst}"))
    q = p = qf = pf = None
    h_seg = [None] * len(obs_list)
    gf = _global_fit(fits, obs_list, k, st)
    if gf is None:
        loglik -= 50.0
    else:
        q, p, qf, pf = gf["q"], gf["p"], gf["q_factor"], gf["p_factor"]
        for i, o in enumerate(obs_list):
            h_seg[i] = p * o.speed_rad_s ** (k + 1) / q
        loglik -= 0.5 * (gf["chi2"] + gf["penalty"])
        n_used = len(gf["segments"])
        if gf["dof"] > 0:
            pv = float(_chi2_sf(gf["chi2"], gf["dof"]))
            ev.append(Evidence("cross-speed p, q", pv > 0.01, pv,
                               f"one (p, q) for {n_used} segments: chi^2 = {gf['chi2']:.3g} on {gf['dof']} dof "
                               f"(h ~ W^{k + 1}, q constant)"))
        else:
            pv = float(_chi2_sf(gf["chi2"], 1)) if gf["chi2"] > 0 else 1.0
            ev.append(Evidence("fit q > 0, h > 0", gf["chi2"] < 4.0, gf["chi2"],
                               f"chi^2 = {gf['chi2']:.3g} to reach the measured (alpha, omega) with q > 0, h > 0"
                               "; cross-speed test void (needs two or more speeds)"))
        lq = math.log(q)
        lo, hi = (math.log(x) for x in st.q_range)
        cq = _edge_penalty(lq, lo, hi, st.edge_width)
        ev.append(Evidence("q in range", cq < 4.0, q,
                           f"q = {q:.3g} 1/s (x/{qf:.2g}); plausible {st.q_range[0]:g}-{st.q_range[1]:g} 1/s"
                           if qf else f"q = {q:.3g} 1/s; plausible {st.q_range[0]:g}-{st.q_range[1]:g} 1/s"))
        hs = [x for x in h_seg if x is not None]
        lo, hi = (math.log(x) for x in st.h_range)
        ch = max(_edge_penalty(math.log(x), lo, hi, st.edge_width) for x in hs) if hs else 0.0
        ev.append(Evidence("h in range", ch < 4.0, max(hs) if hs else None,
                           "h = " + ", ".join(f"{x:.3g}" for x in hs)
                           + f"; plausible {st.h_range[0]:g}-{st.h_range[1]:g}"))
        ev.extend(_growth_vs_threshold(fits, obs_list, h_seg, qf, pf, st))
        for sg in gf["segments"]:
            if sg["limit_circle"] and sg["h_seen"] is not None:
                okl = sg["h_model"] >= 0.8 * sg["h_seen"]
                what = "limit circle" if sg["growth"] == "limit_circle" else "saturating"
                ev.append(Evidence(f"{what} @{sg['speed_rpm']:g} rpm", bool(okl), sg["h_seen"],
                                   f"saturated heat ratio h ~ {sg['h_seen']:.3g}"
                                   + (" (at the threshold)" if what == "limit circle" else "")
                                   + f"; the linear heat ratio there is {sg['h_model']:.3g}"
                                   + (" (reaches it: consistent)" if okl else " (falls short)")))
    return loglik, fits, ev, q, qf, p, pf, tuple(h_seg)


def _growth_vs_threshold(fits, obs_list, h_seg, q_factor, p_factor, st: DiagnosisSettings):
    """Evidence: the observed growth label agrees with the candidate's own h vs h* per segment.

    h is the cross-speed estimate p W^(k+1) / q, h* = 1 / Re G the quasi-static threshold
    of the matched mode. The label disagrees when ln(h / h*) lies beyond 2 sigma on the
    wrong side, sigma from the 1-sigma factors of q and p and the eigenvalue model error:
    growing, saturating or a limit circle need h >= h* (the linear heat input reaches the
    threshold), decaying needs h <= h*.
    """
    out = []
    lq = math.log(q_factor) if q_factor else 0.0
    lp = math.log(p_factor) if p_factor else 0.0
    sig = math.sqrt(lq**2 + lp**2 + st.eig_model_error**2)
    for f, o, h in zip(fits, obs_list, h_seg):
        if f is None or not o.heat_input or h is None or not h > 0:
            continue
        g = f.loop_gain
        gl = o.growth_label
        at = f"@{o.speed_rpm:g} rpm"
        if g.real <= 0:
            ok = gl == "decaying"
            out.append(Evidence(f"growth vs h* {at}", ok, None,
                                f"observed {gl.replace('_', ' ')}; no threshold at this speed: the candidate decays "
                                "for every h" + ("" if ok else " (disagrees)")))
            continue
        h_star = 1.0 / g.real
        x = math.log(h / h_star)
        grows = gl != "decaying"
        ok = x > -2 * sig if grows else x < 2 * sig
        model_says = "grows" if x > 0 else "decays"
        out.append(Evidence(f"growth vs h* {at}", bool(ok), h / h_star,
                            f"observed {gl.replace('_', ' ')}; the candidate's h = {h:.3g} "
                            f"{'>' if x > 0 else '<'} h* ~ {h_star:.3g}: it {model_says} here"
                            + ("" if ok else " (disagrees)")))
    return out


def _probe_shortage(n_probes: int, unknown) -> str:
    """Why the probe-pattern test is void: one probe, or none of the recording's in the model."""
    if n_probes == 0:
        named = f" ({', '.join(unknown)})" if unknown else ""
        return f"no probe of the recording{named} is in the machine model"
    return "one probe only"


def _none_loglik(obs_list, pattern_counts, st: DiagnosisSettings):
    extra = 0
    for o in obs_list:
        extra += 1 if o.growth_label in ("limit_circle", "saturating", "heat_off") else 2
    extra = max(extra - 2, 0)
    extra += sum(2 * max(n - 1, 0) for n in pattern_counts)
    return -st.none_penalty * extra, extra


