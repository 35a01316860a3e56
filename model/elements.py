"""Finite-element matrices of the lateral rotor model.

Degrees of freedom per node, in this order (THEORY.md section 2, same as ROSS)::

    x (horizontal), y (vertical), alpha = -dy/dz, beta = +dx/dz

Spin is positive from +x toward +y. Element matrices enter

    M x'' + (D + W G) x' + K x = f

with W the spin speed in rad/s. All quantities are SI (m, kg, N, s, rad).
"""

from __future__ import annotations

import numpy as np

# 5-point Gauss-Legendre on [0, 1]: exact for polynomials of degree 9, enough for the
# products of Timoshenko shape functions with the section properties of a linearly
# tapered element (area quadratic, second moment quartic in z).
_GX, _GW = np.polynomial.legendre.leggauss(5)
GAUSS_XI = 0.5 * (_GX + 1.0)
GAUSS_W = 0.5 * _GW


def cowper_shear_coefficient(inner_d, outer_d, poisson):
    """Cowper's shear coefficient of a hollow circular section.

    kappa = 6 (1 + nu) (1 + m^2)^2 / ((7 + 6 nu) (1 + m^2)^2 + (20 + 12 nu) m^2),
    m = d_i / d_o (Cowper 1966, Table 1; the form ROSS uses).
    """
    m2 = (np.asarray(inner_d, float) / np.asarray(outer_d, float)) ** 2
    r12 = (1.0 + m2) ** 2
    nu = np.asarray(poisson, float)
    return 6.0 * r12 * (1.0 + nu) / (r12 * (7.0 + 6.0 * nu) + m2 * (20.0 + 12.0 * nu))


def _section(inner_d, outer_d):
    area = np.pi / 4.0 * (outer_d**2 - inner_d**2)
    second_moment = np.pi / 64.0 * (outer_d**4 - inner_d**4)
    return area, second_moment


def _shape_functions(xi, length, phi):
    """Timoshenko interdependent-interpolation shape functions of one bending plane.

    Plane DOFs (u1, t1, u2, t2) with t = du/dz. Returns, at the points ``xi`` in [0, 1],
    translation N, rotation P, and their z-derivatives, each of shape (npt, ne, 4).
    Friswell et al., *Dynamics of Rotating Machines*, 2010, section 5.4.
    """
    x = xi[:, None]
    L = length[None, :]
    c = 1.0 / (1.0 + phi[None, :])
    f = phi[None, :]
    N = np.stack(
        [
            c * (1 - 3 * x**2 + 2 * x**3 + f * (1 - x)),
            c * L * (x - 2 * x**2 + x**3 + f / 2 * (x - x**2)),
            c * (3 * x**2 - 2 * x**3 + f * x),
            c * L * (-(x**2) + x**3 + f / 2 * (-x + x**2)),
        ],
        axis=-1,
    )
    dN = np.stack(
        [
            c * (-6 * x + 6 * x**2 - f) / L,
            c * (1 - 4 * x + 3 * x**2 + f / 2 * (1 - 2 * x)),
            c * (6 * x - 6 * x**2 + f) / L,
            c * (-2 * x + 3 * x**2 + f / 2 * (-1 + 2 * x)),
        ],
        axis=-1,
    )
    P = np.stack(
        [
            6 * c / L * (-x + x**2),
            c * (1 - 4 * x + 3 * x**2 + f * (1 - x)),
            6 * c / L * (x - x**2),
            c * (-2 * x + 3 * x**2 + f * x),
        ],
        axis=-1,
    )
    dP = np.stack(
        [
            6 * c / L**2 * (-1 + 2 * x),
            c * (-4 + 6 * x - f) / L,
            6 * c / L**2 * (1 - 2 * x),
            c * (-2 + 6 * x + f) / L,
        ],
        axis=-1,
    )
    return N, dN, P, dP


# Placement of plane DOFs into the 8 element DOFs (x1, y1, a1, b1, x2, y2, a2, b2).
# x-z plane: (x1, b1, x2, b2) with beta = dx/dz.
# y-z plane: (y1, -a1, y2, -a2) since alpha = -dy/dz.
_XPLANE = (np.array([0, 3, 4, 7]), np.array([1.0, 1.0, 1.0, 1.0]))
_YPLANE = (np.array([1, 2, 5, 6]), np.array([1.0, -1.0, 1.0, -1.0]))


def _to_element(plane_vectors, plane):
    """Scatter plane shape rows (..., 4) into 8-DOF element rows (..., 8)."""
    idx, sign = plane
    out = np.zeros(plane_vectors.shape[:-1] + (8,))
    out[..., idx] = plane_vectors * sign
    return out


def shaft_elements(
    length,
    idl,
    odl,
    idr,
    odr,
    E,
    G_s,
    rho,
    *,
    shear=True,
    rotary_inertia=True,
    gyroscopic=True,
):
    """Stiffness, mass and gyroscopic matrices of Timoshenko shaft elements.

    Hollow, linearly tapered circular sections. For each element of length L with
    section properties varying along xi = z / L,

        K = int EI (dP/dz)^T (dP/dz) + kappa G A (dN/dz - P)^T (dN/dz - P) dz
        M = int rho A N^T N + rho I P^T P dz
        G = int rho I_p (P_a^T P_b - P_b^T P_a) dz,   I_p = 2 I

    summed over both bending planes, with Timoshenko's interdependent shape functions
    (shear parameter Phi = 12 E I / (kappa G A L^2) of the mean section, Cowper's
    kappa). For a uniform element these are the closed-form matrices of Friswell et al.
    (2010), Eqs. 5.49-5.57; the Gauss rule is exact for linear tapers.

    Parameters
    ----------
    length, idl, odl, idr, odr : array_like, m
        Element length and inner/outer diameters at the left and right ends.
    E, G_s : array_like, Pa
        Young's and shear modulus.
    rho : array_like, kg/m^3
        Density.
    shear, rotary_inertia, gyroscopic : bool
        Switch off shear deformation, rotary inertia or gyroscopics (Euler-Bernoulli).

    Returns
    -------
    K, M, G : ndarray, shape (ne, 8, 8)
        In N/m, kg and kg m^2 (G multiplies W x').
    """
    L, idl, odl, idr, odr, E, G_s, rho = (
        np.atleast_1d(np.asarray(a, float)) for a in (length, idl, odl, idr, odr, E, G_s, rho)
    )
    ne = np.broadcast(L, idl, odl, idr, odr, E, G_s, rho).shape[0]
    L, idl, odl, idr, odr, E, G_s, rho = (
        np.broadcast_to(a, (ne,)) for a in (L, idl, odl, idr, odr, E, G_s, rho)
    )
    nu = E / (2.0 * G_s) - 1.0
    di_m, do_m = (idl + idr) / 2, (odl + odr) / 2
    A_m, I_m = _section(di_m, do_m)
    kappa = cowper_shear_coefficient(di_m, do_m, nu)
    phi = 12.0 * E * I_m / (G_s * kappa * A_m * L**2) if shear else np.zeros(ne)

    N, dN, P, dP = _shape_functions(GAUSS_XI, L, phi)
    di = idl[None, :] + (idr - idl)[None, :] * GAUSS_XI[:, None]
    do = odl[None, :] + (odr - odl)[None, :] * GAUSS_XI[:, None]
    A, Ie = _section(di, do)  # (npt, ne)
    wq = (GAUSS_W[:, None] * L[None, :])[..., None, None]  # dz weights

    def quad(coef, a, b):
        return np.sum(wq * coef[..., None, None] * a[..., :, None] * b[..., None, :], axis=0)

    K = np.zeros((ne, 8, 8))
    M = np.zeros((ne, 8, 8))
    G = np.zeros((ne, 8, 8))
    rot = {}
    for name, plane in (("x", _XPLANE), ("y", _YPLANE)):
        Ne, dNe = _to_element(N, plane), _to_element(dN, plane)
        Pe, dPe = _to_element(P, plane), _to_element(dP, plane)
        if name == "y":  # alpha = -psi_y
            Pe, dPe = -Pe, -dPe
        # curvature d(rotation)/dz; the y-plane sign cancels in the quadratic form
        K += quad(E[None, :] * Ie, dPe, dPe)
        if shear:
            gam = dNe - Pe if name == "x" else dNe + Pe  # du/dz - psi, psi_y = -alpha
            K += quad(kappa[None, :] * G_s[None, :] * A, gam, gam)
        M += quad(rho[None, :] * A, Ne, Ne)
        if rotary_inertia:
            M += quad(rho[None, :] * Ie, Pe, Pe)
        rot[name] = Pe  # x-plane rotation is beta, y-plane rotation is alpha
    if gyroscopic:
        Pb, Pa = rot["x"], rot["y"]
        G = quad(2.0 * rho[None, :] * Ie, Pa, Pb)
        G = G - np.transpose(G, (0, 2, 1))
    return K, M, G


def disk_matrices(mass, Id, Ip):
    """Rigid disk at a node: M = diag(m, m, Id, Id); G couples the rotations.

        G = Ip [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, -1, 0]]

    (units kg, kg m^2), so that Id alpha'' + W Ip beta' = ... (Friswell et al. Eq. 5.23).
    """
    M = np.diag([mass, mass, Id, Id]).astype(float)
    G = np.zeros((4, 4))
    G[2, 3], G[3, 2] = Ip, -Ip
    return M, G


def curvature_load(length, idl, odl, idr, odr, E, G_s):
    """Equivalent nodal load of a unit thermal curvature (1/m) on shaft elements.

        f = int (d psi / dz)^T E I(z) dz        (N m per 1/m of curvature)

    with psi the section rotation of the bending plane. Column 0: curvature in the
    x-z plane (bends toward +x); column 1: in the y-z plane (bends toward +y).

    Returns
    -------
    ndarray, shape (ne, 8, 2)
    """
    L, idl, odl, idr, odr, E, G_s = (
        np.atleast_1d(np.asarray(a, float)) for a in (length, idl, odl, idr, odr, E, G_s)
    )
    ne = np.broadcast(L, idl, odl, idr, odr, E, G_s).shape[0]
    L, idl, odl, idr, odr, E, G_s = (np.broadcast_to(a, (ne,)) for a in (L, idl, odl, idr, odr, E, G_s))
    nu = E / (2.0 * G_s) - 1.0
    di_m, do_m = (idl + idr) / 2, (odl + odr) / 2
    A_m, I_m = _section(di_m, do_m)
    phi = 12.0 * E * I_m / (G_s * cowper_shear_coefficient(di_m, do_m, nu) * A_m * L**2)
    _, _, _, dP = _shape_functions(GAUSS_XI, L, phi)
    di = idl[None, :] + (idr - idl)[None, :] * GAUSS_XI[:, None]
    do = odl[None, :] + (odr - odl)[None, :] * GAUSS_XI[:, None]
    EI = E[None, :] * _section(di, do)[1]
    w = (GAUSS_W[:, None] * L[None, :] * EI)[..., None]
    fx = np.sum(w * _to_element(dP, _XPLANE), axis=0)
    fy = np.sum(w * _to_element(dP, _YPLANE), axis=0)  # psi_y = dy/dz in the y-plane DOFs
    return np.stack([fx, fy], axis=-1)
