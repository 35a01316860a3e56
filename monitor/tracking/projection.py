"""Variable projection core of the window fit: the kinematic spiral model's basis, the
per-probe linear solve, Gauss-Newton on lambda and the Fisher matrix.

    z_j(t) = p_j + v_j phi(lambda, tau) [+ sum_q d_jq x_q(t)],   tau = max(t - t_on, 0)

For a given lambda the linear parameters are weighted least squares, probe by probe, from
per-probe sums (:class:`_Problem`). The optional columns x_q (a speed basis, real, one
value per row; :mod:`monitor.tracking.speedterm`) are nuisance terms profiled out exactly
by the Frisch-Waugh-Lovell theorem: every weighted inner product <a, b> of the model's
columns and data becomes <a, b> - (X^T W a)^H (X^T W X)^-1 (X^T W b), so the p_j, v_j,
lambda, their Fisher matrix and the Gauss-Newton step are those of the full model with
the d_jq eliminated (Golub & Pereyra 2003; Kaufman 1975).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["phi", "dphi"]

_sum = np.add.reduce  # ndarray.sum without its Python wrapper (the same reduction)


def phi(lam, tau):
    """phi(lambda, tau) = (exp(lambda tau) - 1) / lambda, = tau at lambda = 0 (s)."""
    x = lam * tau
    small = np.abs(x) < 1e-8
    xs = np.where(small, 1.0, x)
    e1 = np.where(small, 1.0 + 0.5 * x, np.expm1(xs) / xs)
    return tau * e1


def dphi(lam, tau):
    """d phi / d lambda = tau^2 E2(lambda tau), E2(x) = (x e^x - e^x + 1) / x^2 (s^2)."""
    x = lam * tau
    small = np.abs(x) < 0.02
    xs = np.where(small, 1.0, x)
    series = 0.5 + x * (1 / 3 + x * (1 / 8 + x * (1 / 30 + x * (1 / 144 + x / 840))))
    e2 = np.where(small, series, (np.exp(xs) * (xs - 1.0) + 1.0) / (xs * xs))
    return tau * tau * e2


class _Problem:
    """The weighted cells of one window, onset fixed, with the lambda-free sums precomputed.

    Cells are centred per probe (weighted mean) for conditioning; ``solve`` returns the
    linear parameters for a lambda and, with ``grad``, the Gauss-Newton quantities, all
    from per-probe sums (no residual array is formed in the iterations).
    """

    def __init__(self, T, Z, W, onset, shift=0.0, X=None):
        self.W = W
        self.Wc = W.astype(complex)  # complex copies: a real-by-complex ufunc casts on every call
        self.T = T
        self._set_onset(onset, shift)
        a = W.sum(0)
        self.zc = np.where(a > 0, (W * Z).sum(0) / np.where(a > 0, a, 1.0), 0.0)
        self.Z = np.where(W > 0, Z - self.zc, 0.0)
        self.Zc = self.Z.conj()
        self.WZ = W * self.Z
        self.r1 = self.WZ.sum(0)
        self.zz = float((self.WZ * self.Z.conj()).real.sum())
        self.X = None if X is None or X.shape[1] == 0 else np.asarray(X, float)
        if self.X is not None:
            # nuisance columns (K, q): G_j = X^T W_j X per probe, and the lambda-free projections
            Xw = self.X[:, :, None] * W[:, None, :]  # (K, q, n)
            G = np.einsum("kqn,kr->nqr", Xw, self.X)
            self.Gi = np.linalg.pinv(G, hermitian=True)  # (n, q, q); 0 for a probe without cells
            self.XW = Xw
            self.g1 = Xw.sum(0)  # X^T W 1, (q, n)
            self.gz = np.einsum("kqn,kn->qn", Xw, self.Z)  # X^T W z
            c1 = self._cross(self.g1, self.g1).real
            # a probe whose constant the columns explain up to rounding (no more cells than
            # columns, e.g. one cell) has no identified position: a = 0, not the rounding
            # residue (1e-13 for a = 1e4), which gave it a variance of 1e13 um^2 and an
            # "identified" velocity, and spoiled the restart of the filter from the fit
            a = np.where(a - c1 > 1e-9 * a, a - c1, 0.0)
            self.r1 = self.r1 - self._cross(self.g1, self.gz)
            self.zz = self.zz - float(self._cross(self.gz, self.gz).real.sum())
        self.a = a
        self.p0 = self.r1 / np.where(a > 0, a, 1.0)  # p of a probe without motion (v = 0)

    def _set_onset(self, onset, shift=0.0):
        # tau = max(t - onset, 0) - shift: the parameters refer to onset + shift
        self.tau = np.where(self.W > 0, np.maximum(self.T - onset, 0.0) - shift, 0.0)
        self.tauc = self.tau.astype(complex)
        self.tlo, self.thi = (float(self.tau.min()), float(self.tau.max())) if self.tau.size else (0.0, 0.0)
        self.tmax = max(-self.tlo, self.thi)

    def at_onset(self, onset, shift=0.0) -> "_Problem":
        """The same cells with another onset: everything but tau is shared (it does not
        depend on the onset), so an onset search sets up its cells once."""
        pr = object.__new__(_Problem)
        pr.__dict__.update(self.__dict__)
        pr._set_onset(onset, shift)
        return pr

    def _cross(self, ga, gb):
        """(X^T W a)^H G^-1 (X^T W b) per probe, (n,): the part of <a, b> the nuisance columns explain."""
        return np.einsum("qn,nqr,rn->n", ga.conj(), self.Gi, gb)

    def nuisance(self, s):
        """Coefficients d (q, n) of the nuisance columns at a solve ``s`` (None without them):
        d = G^-1 X^T W (z - p - v phi)."""
        if self.X is None:
            return None
        r = self.gz - self.g1 * s["p"] - np.einsum("kqn,kn->qn", self.XW, s["f"]) * s["v"]
        return np.einsum("nqr,rn->qn", self.Gi, r)

    def residual(self, s):
        """Cell residuals z - p - v phi (- X d) of a solve, 0 on empty cells."""
        res = self.Z - s["p"] - s["v"] * s["f"]
        if self.X is not None:
            res = res - self.X @ self.nuisance(s)
        return np.where(self.W > 0, res, 0.0)

    def basis(self, lam, grad=False):
        """phi(lambda, tau) and, with grad, d phi / d lambda on the cells."""
        f, E = self._phi(lam)
        return f, (self._dphi(lam, f, E) if grad else None)

    def _phi(self, lam):
        """(phi on the cells, exp(lambda tau) or None on the series branch)."""
        tau = self.tauc
        if abs(lam) * self.tmax < 1e-3:
            x = lam * tau
            return tau * (1 + x * (0.5 + x * (1 / 6 + x / 24))), None
        lt = lam * tau
        if max(lam.real * self.tlo, lam.real * self.thi) <= 600.0:
            E = np.exp(lt)
        else:
            E = np.exp(np.minimum(lt.real, 600.0) + 1j * lt.imag)  # no overflow far back
        return (E - 1.0) / lam, E

    def _dphi(self, lam, f, E):
        """d phi / d lambda on the cells, from :meth:`_phi`'s values."""
        tau = self.tauc
        if E is None:
            x = lam * tau
            return tau * tau * (0.5 + x * (1 / 3 + x * (1 / 8 + x / 30)))
        return (tau * E - f) / lam

    def rss_many(self, lams):
        """The RSS of :meth:`solve` for each lambda of ``lams`` (no gradient), in one pass."""
        lams = np.asarray(lams, complex)
        tau = self.tauc[None]
        lt = lams[:, None, None] * tau
        small = (np.abs(lams) * self.tmax < 1e-3)[:, None, None]
        lr = lams.real
        if lams.size == 0 or np.max(np.maximum(lr * self.tlo, lr * self.thi)) <= 600.0:
            E = np.exp(lt)
        else:
            E = np.exp(np.minimum(lt.real, 600.0) + 1j * lt.imag)  # no overflow far back
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(small, tau * (1 + lt * (0.5 + lt * (1 / 6 + lt / 24))),
                         (E - 1.0) / np.where(lams == 0, 1.0, lams)[:, None, None])
        Wf = self.Wc[None] * f
        a, r1 = self.a[None], self.r1[None]
        bq = _sum(Wf, 1)
        d = _sum((Wf * f.conj()).real, 1)
        r2 = _sum(Wf * self.Zc[None], 1).conj()
        if self.X is not None:
            gf = np.einsum("kqn,gkn->gqn", self.XW, f)
            Gi = self.Gi
            cr = lambda ga, gb: np.einsum("gqn,nqr,grn->gn", ga.conj(), Gi, gb)  # noqa: E731
            g1 = np.broadcast_to(self.g1, gf.shape)
            gz = np.broadcast_to(self.gz, gf.shape)
            bq, d, r2 = bq - cr(g1, gf), d - cr(gf, gf).real, r2 - cr(gf, gz)
        det = a * d - (bq * bq.conj()).real
        active = (det > 1e-9 * np.maximum(a * d, 1e-300)) & (d > 0)
        sdet = np.where(active, det, 1.0)
        p = np.where(active, (d * r1 - bq * r2) / sdet, self.p0[None])
        v = np.where(active, (a * r2 - bq.conj() * r1) / sdet, 0.0)
        return np.maximum(self.zz - _sum((p.conj() * r1 + v.conj() * r2).real, 1), 0.0)

    def solve(self, lam, grad=False):
        """The linear parameters and RSS at lambda; with grad, the Gauss-Newton sums too
        (:meth:`add_grad` adds them to a solve made without).

        Per probe, with the sums a = sum w, b = sum w phi, d = sum w |phi|^2, r1 = sum w z
        and r2 = sum w conj(phi) z (less their nuisance parts with X),

            p = (d r1 - b r2) / det,   v = (a r2 - conj(b) r1) / det,   det = a d - |b|^2,

        and p = r1 / a, v = 0 for a probe whose phi is not identified (det ~ 0).
        """
        f, E = self._phi(lam)
        Wf = self.Wc * f
        fc = f.conj()
        a, r1 = self.a, self.r1
        bq = _sum(Wf, 0)
        d = _sum((Wf * fc).real, 0)
        r2 = _sum(Wf * self.Zc, 0).conj()  # sum w conj(phi) z = conj(sum w phi conj(z))
        gf = None
        if self.X is not None:
            gf = np.einsum("kqn,kn->qn", self.XW, f)
            bq = bq - self._cross(self.g1, gf)
            d = d - self._cross(gf, gf).real
            r2 = r2 - self._cross(gf, self.gz)
        bqc = bq.conj()
        ad = a * d
        det = ad - (bq * bqc).real
        active = (det > 1e-9 * np.maximum(ad, 1e-300)) & (d > 0)
        sdet = np.where(active, det, 1.0)
        p = np.where(active, (d * r1 - bq * r2) / sdet, self.p0)
        v = np.where(active, (a * r2 - bqc * r1) / sdet, 0.0)
        vc = v.conj()
        # at the LS solution rss = z^H W z - theta^H B^H W z
        rss = max(self.zz - float(_sum((p.conj() * r1 + vc * r2).real, None)), 0.0)
        out = {"lam": lam, "p": p, "v": v, "f": f, "rss": rss, "a": a, "bq": bq, "d": d, "det": sdet, "active": active,
               "_E": E, "_gf": gf, "_fc": fc, "_vc": vc}
        return self.add_grad(out) if grad else out

    def add_grad(self, s):
        """The solve ``s`` with the Gauss-Newton sums (s1, s2, num, mll, den, df) added.

        With D = v dphi / d lambda the model's derivative by lambda and B = [1, phi] per
        probe: s1, s2 = B^H W D, num = D^H W r (r the residual, the gradient's part),
        mll = D^H W D and den = mll - (B^H W D)^H (B^H W B)^-1 (B^H W D), the projected
        Gauss-Newton curvature; the step is num / den (Kaufman 1975).
        """
        lam, f, p, v, a, bq, d, sdet, active = s["lam"], s["f"], s["p"], s["v"], s["a"], s["bq"], s["d"], s["det"], s["active"]
        gf = s["_gf"]
        df = self._dphi(lam, f, s["_E"])
        Wdf = self.Wc * df
        u1 = _sum(Wdf, 0)  # sum w dphi
        u2 = _sum(Wdf * s["_fc"], 0)  # sum w conj(phi) dphi
        u3 = _sum(Wdf * self.Zc, 0).conj()  # sum w conj(dphi) z
        u4 = u2.conj()  # sum w conj(dphi) phi
        u5 = _sum((Wdf * df.conj()).real, 0)  # sum w |dphi|^2
        if self.X is not None:
            gd = np.einsum("kqn,kn->qn", self.XW, df)
            u1 = u1 - self._cross(self.g1, gd)
            u2 = u2 - self._cross(gf, gd)
            u3 = u3 - self._cross(gd, self.gz)
            u4 = u4 - self._cross(gd, gf)
            u5 = u5 - self._cross(gd, gd).real
        s1, s2 = v * u1, v * u2  # B^H W D with D = v dphi
        num = complex(_sum(np.where(active, s["_vc"] * (u3 - p * u1.conj() - v * u4), 0.0), None))
        mdd = np.where(active, np.abs(v) ** 2 * u5, 0.0)
        q = np.where(active, (d * np.abs(s1) ** 2 + a * np.abs(s2) ** 2 - 2 * (s1.conj() * bq * s2).real) / sdet, 0.0)
        s.update(s1=s1, s2=s2, num=num, mll=float(_sum(mdd, None)), den=float(_sum(mdd - q, None)), df=df)
        return s


def _clip(lam, bounds):
    """Clip lambda to the box bounds = (alpha_min, alpha_max, omega_max) (or (alpha_max, omega_max))."""
    if len(bounds) == 2:
        amin, amax, wmax = -bounds[0], bounds[0], bounds[1]
    else:
        amin, amax, wmax = bounds
    return complex(min(max(lam.real, amin), amax), min(max(lam.imag, -wmax), wmax))


def _gauss_newton(pr, lam, bounds, max_iter=40, tol=1e-2):
    """Levenberg-damped Gauss-Newton on lambda (Kaufman's variable projection)."""
    lam = _clip(complex(lam), bounds)
    s = pr.solve(lam, grad=True)
    mu = 0.0
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        if not s["den"] > 0:
            break
        step = s["num"] / s["den"]
        accepted = False
        for _ in range(12):
            lam_new = _clip(lam + step / (1.0 + mu), bounds)
            if lam_new == lam:
                break
            s_new = pr.solve(lam_new)  # the Gauss-Newton sums only if the step is taken
            if s_new["rss"] <= s["rss"]:
                moved = abs(lam_new - lam)
                lam, s = lam_new, pr.add_grad(s_new)
                mu = mu * 0.3
                accepted = True
                break
            mu = max(1e-3, mu * 4.0) if mu else 1e-3
        if not accepted:
            converged = True  # no descent left: at a (possibly bounded) minimum
            break
        if moved * math.sqrt(max(s["den"], 0.0)) < tol:  # step small against the spread of lambda
            converged = True
            break
    return s, it, converged


def _fisher_cov(s, n):
    """Complex covariance M^-1 of (p_j, v_j [active], lambda) from the sums of a solve.

    M = J^H W J with J the derivatives of the model by p_j (1), v_j (phi) and lambda
    (v_j dphi); probes without cells have no parameters.
    """
    a, bq, d, active = s["a"], s["bq"], s["d"], s["active"]
    idx_p, idx_v = {}, {}
    m = 0
    for j in range(n):
        if not a[j] > 0:
            continue  # a probe without cells in the window has no parameters here
        idx_p[j] = m
        m += 1
        if active[j]:
            idx_v[j] = m
            m += 1
    il = m
    m += 1
    M = np.zeros((m, m), complex)
    s1, s2 = s["s1"], s["s2"]
    for j in idx_p:
        ip = idx_p[j]
        M[ip, ip] = a[j]
        if active[j]:
            iv = idx_v[j]
            M[ip, iv] = bq[j]
            M[iv, ip] = np.conj(bq[j])
            M[iv, iv] = d[j]
            M[ip, il] = s1[j]
            M[il, ip] = np.conj(s1[j])
            M[iv, il] = s2[j]
            M[il, iv] = np.conj(s2[j])
    M[il, il] = s["mll"]
    if not M[il, il].real > 0:
        M[il, il] = 1e-300  # lambda unidentified (no motion): a huge variance, not an error
    dsc = np.sqrt(np.abs(np.diag(M)).clip(1e-300))
    try:
        cov = np.linalg.inv(M / np.outer(dsc, dsc)) / np.outer(dsc, dsc)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(M / np.outer(dsc, dsc)) / np.outer(dsc, dsc)
    return cov, idx_p, idx_v, il, m
