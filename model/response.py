"""Synchronous (1x) quasi-static response to unbalance and to a rotor-fixed thermal bow.

The rotor turns at W (rad/s); a force or a bow fixed in the rotor is seen in stationary
axes at frequency W. With complex amplitudes (THEORY.md section 7: a signal is
Re(z exp(i W t))) the steady 1x response is

    X = H(iW) f,     H(lam) = (lam^2 M + lam (D + W G) + K)^-1          (Eckert et al., Eq. 2)

exactly, anisotropic and cross-coupled bearings included.

*Rotor-fixed vectors.* A vector v = (v1, v2) fixed in the rotor (rotor axes coincide
with the stationary x, y axes at t = 0, the once-per-turn mark) reads in stationary axes
x + i y = exp(i W t) (v1 + i v2); its complex amplitudes (of x and y) are

    c = v1 [1, -i] + v2 [i, 1] = w [1, -i],     w = v1 + i v2.

*Thermal bow.* A bow x~_T,HS = (x~_h, x~_v) fixed in the rotor loads the rotor with
K_R T x_T(t), x_T(t) = Re(c exp(i W t)), so X = H(iW) K_R T c.

*Unbalance.* A mass-eccentricity product m e (kg m) at rotor angle theta (degrees from
the rotor x~ axis, i.e. from the once-per-turn mark, in the direction of rotation)
gives the force m e W^2 (cos(W t + theta), sin(W t + theta)): f = m e W^2 e^(i theta) [1, -i]
on the x, y DOFs of its node.

*Back to rotor axes.* A stationary motion with complex amplitudes (a, b) of x and y
reads in rotor axes s~1 + i s~2 = (a + i b) / 2 + conj(a - i b) / 2 exp(-2 i W t). The
second (backward) term turns at 2W in the rotor and averages out over the thermal time
scale; the forward part sigma = (a + i b) / 2 is what heats the hot spot. For the bow,
sigma is complex-linear in w: sigma_j = sum_l G_jl w_l with

    G_jl = (1/2) [1, i] S_j H(iW) K_R T_l [1, -i]^T

(THEORY.md section 6: G_jj is the receptance ratio g of hot spot j). The mechanisms see
the displacement sigma, the velocity i W sigma or the acceleration -W^2 sigma
(:func:`mechanism_factor`), neglecting O(q) corrections of the thermal time scale.

All functions here are pure numerics: SI units (m, kg m, rad/s); phasors are complex
0-to-peak amplitudes in m (the monitor converts them to um peak-to-peak and phase lag).

Examples
--------
The averaged rotor-fixed bow equation dw/dt = -q w + p W (iW)^k G w has the
quasi-static thermal eigenvalues lambda_T - iW of THEORY.md section 6
(:func:`averaged_thermal_matrix`); G has one row and column per hot spot:

>>> from model import load_machine
>>> system = load_machine("demo_sr")
>>> br = bow_response(system, 376.99)
>>> br.forward.shape                                  # two hot spots
(2, 2)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ModelError
from .system import RotorSystem
from .system import _readonly as _ro
from .thermal import mechanism_order

#: complex amplitudes (x, y) of a unit rotor-fixed vector along rotor x~ (row 0) and y~ (row 1)
ROTOR_AXES = np.array([[1.0, -1.0j], [1.0j, 1.0]])
_FWD = np.array([1.0, -1.0j])  # c = w * _FWD
_LEFT = 0.5 * np.array([1.0, 1.0j])  # sigma = _LEFT @ (a, b)


def rotor_to_stationary(v) -> np.ndarray:
    """Complex amplitudes (x, y) of a rotor-fixed real vector v = (v1, v2): v1 [1, -i] + v2 [i, 1]."""
    v = np.asarray(v, float)
    return v[0] * ROTOR_AXES[0] + v[1] * ROTOR_AXES[1]


def forward_part(ab) -> complex:
    """The forward part (a + i b) / 2 of a stationary 1x motion, as seen in rotor axes.

    Returns the complex number s~1 + i s~2 (the rotor-fixed real 2-vector is its real
    and imaginary part); the backward part, at 2W in rotor axes, is dropped.
    """
    ab = np.asarray(ab)
    return complex(_LEFT @ ab[:2])


def mechanism_factor(speed: float, mechanism: str) -> complex:
    """(iW)^k: the factor turning the 1x displacement phasor into what drives the heat input."""
    return complex((1j * float(speed)) ** mechanism_order(mechanism))


def _complex_to_real_blocks(G: np.ndarray) -> np.ndarray:
    """The real (2m, 2m) matrix of the complex-linear map w -> G w on (Re w_j, Im w_j) pairs."""
    m = G.shape[0]
    R = np.zeros((2 * m, 2 * G.shape[1]))
    R[0::2, 0::2] = G.real
    R[0::2, 1::2] = -G.imag
    R[1::2, 0::2] = G.imag
    R[1::2, 1::2] = G.real
    return R


@dataclass(frozen=True, eq=False)
class BowResponse:
    """1x response at speed W to a thermal bow fixed in the rotor.

    The bow state is (x~_h, x~_v) per hot spot, rotor axes, m (the order of ``hotspots``;
    2m reals). Complex form: w_j = x~_h,j + i x~_v,j.

    Attributes
    ----------
    speed_rad_s : float
    hotspots, probes : tuple of str
    probe : ndarray complex (n_probes, 2m)
        Probe phasors (m, 0-peak; signal = Re(z exp(i W t))) per unit bow component.
        Column 2j+1 is i times column 2j (a v-bow is an h-bow turned by 90 degrees).
    hotspot : ndarray complex (2m, 2m)
        Stationary complex amplitudes (x, y) of each hot spot's heat-driving translation
        (``HotSpotDofs.S``: absolute or relative) per unit bow component.
    hotspot_rotor : ndarray (2m, 2m)
        The forward part of that translation in rotor axes (real, m/m), averaged over a
        revolution: s~ = hotspot_rotor @ x~_T. It equals the real form of ``forward``.
    forward : ndarray complex (m, m)
        G: sigma_j = sum_l G_jl w_l (complex rotor-fixed forms). Diagonal = the
        receptance ratios g of THEORY.md section 6.
    probe_complex : ndarray complex (n_probes, m)
        Probe phasor per unit complex bow w_j (= column 2j of ``probe``).
    """

    speed_rad_s: float
    hotspots: tuple
    probes: tuple
    probe: np.ndarray
    hotspot: np.ndarray
    hotspot_rotor: np.ndarray
    forward: np.ndarray
    probe_complex: np.ndarray


@dataclass(frozen=True, eq=False)
class UnbalanceResponse:
    """1x response at speed W to a set of unbalances (see :func:`unbalance_response`).

    Attributes
    ----------
    speed_rad_s : float
    hotspots, probes : tuple of str
    probe : ndarray complex (n_probes,)
        Probe phasors, m (0-peak), signal = Re(z exp(i W t)).
    hotspot : ndarray complex (2m,)
        Stationary complex amplitudes (x, y) of each hot spot's translation, m.
    hotspot_rotor : ndarray (2m,)
        Forward part in rotor axes (real (s~1, s~2) per hot spot), m.
    forward : ndarray complex (m,)
        The same as complex numbers sigma_j = s~1 + i s~2.
    x : ndarray complex (n,)
        The full response X (all DOFs).
    """

    speed_rad_s: float
    hotspots: tuple
    probes: tuple
    probe: np.ndarray
    hotspot: np.ndarray
    hotspot_rotor: np.ndarray
    forward: np.ndarray
    x: np.ndarray


def _hotspots(system: RotorSystem, hotspots):
    names = [h.name for h in system.hotspots] if hotspots is None else list(hotspots)
    return names, [system.hotspot(nm) for nm in names]


def _probe_matrix(system: RotorSystem) -> np.ndarray:
    return np.array([p.c for p in system.probes]) if system.probes else np.zeros((0, system.n))


def _dynamic(system: RotorSystem, speed: float, dynamic):
    if not np.isfinite(speed) or speed < 0:
        raise ModelError(f"speed={speed} rad/s must be finite and >= 0 for a synchronous response")
    if dynamic is None:
        return system.dynamic_stiffness(speed)
    if abs(dynamic.speed - speed) > 1e-12 * max(1.0, speed):
        raise ModelError(f"dynamic stiffness given for W={dynamic.speed} rad/s, response asked at {speed} rad/s")
    return dynamic


def bow_response(system: RotorSystem, speed: float, hotspots=None, *, dynamic=None) -> BowResponse:
    """Probe and hot-spot 1x phasors per unit rotor-fixed thermal bow, at spin speed W.

    X = H(iW) K_R T c with c = v1 [1, -i] + v2 [i, 1] per bow component (module
    docstring); probes read c_probe^T X, hot spots S X.

    Parameters
    ----------
    system : RotorSystem
    speed : float
        W, rad/s (>= 0; at 0 the static deflection of a bow).
    hotspots : sequence of str, optional
        Hot spots in the state (default: all the machine declares).
    dynamic : BandedDynamicStiffness, optional
        ``system.dynamic_stiffness(speed)`` to reuse (its LU at iW is cached).
    """
    speed = float(speed)
    names, hs = _hotspots(system, hotspots)
    if not hs:
        raise ModelError(f"machine {system.name!r} declares no hot spots")
    A = _dynamic(system, speed, dynamic)
    T = np.hstack([h.T for h in hs])  # (n, 2m): per hot spot columns h, v in stationary axes
    S = np.vstack([h.S for h in hs])  # (2m, n)
    m = len(hs)
    # load of a unit complex bow w_j: K_R T_j [1, -i]^T
    Tc = np.column_stack([T[:, 2 * j : 2 * j + 2] @ _FWD for j in range(m)])  # (n, m)
    Xw = A.solve(1j * speed, np.asarray(system.K_R @ Tc, complex).reshape(system.n, m))  # (n, m)
    C = _probe_matrix(system)
    Pw = C @ Xw  # (n_p, m)
    Hw = S @ Xw  # (2m, m) stationary (x, y) of each hot spot per unit w_l
    G = np.array([[_LEFT @ Hw[2 * j : 2 * j + 2, l] for l in range(m)] for j in range(m)])
    # real-input forms: column h = response to w = 1, column v = response to w = i
    probe = np.zeros((len(C), 2 * m), complex)
    probe[:, 0::2], probe[:, 1::2] = Pw, 1j * Pw
    hot = np.zeros((2 * m, 2 * m), complex)
    hot[:, 0::2], hot[:, 1::2] = Hw, 1j * Hw
    return BowResponse(
        speed_rad_s=speed,
        hotspots=tuple(names),
        probes=tuple(p.name for p in system.probes),
        probe=_ro(probe),
        hotspot=_ro(hot),
        hotspot_rotor=_ro(_complex_to_real_blocks(G)),
        forward=_ro(G),
        probe_complex=_ro(Pw),
    )


def _node_of(system: RotorSystem, where, i: int) -> int:
    if isinstance(where, (bool, np.bool_)):
        raise ModelError(f"unbalance #{i + 1}: position {where!r} must be a node index (int) or z in m (float)")
    if isinstance(where, (int, np.integer)):
        nn = system.rotor_dofs // 4
        if not 0 <= int(where) < nn:
            raise ModelError(f"unbalance #{i + 1}: node {where} outside 0..{nn - 1}")
        return int(where)
    try:
        z = float(where)
    except (TypeError, ValueError):
        raise ModelError(f"unbalance #{i + 1}: position {where!r} must be a node index (int) or z in m (float)") from None
    if system.nodes_z is None:
        raise ModelError(f"unbalance #{i + 1}: machine {system.name!r} has no node positions; give a node index")
    nz = np.asarray(system.nodes_z, float)
    node = int(np.argmin(np.abs(nz - z)))
    tol = max(1e-6, 0.55 * float(np.max(np.diff(nz)))) if len(nz) > 1 else 1e-6
    if abs(nz[node] - z) > tol:
        raise ModelError(f"unbalance #{i + 1}: z={z} m is off the shaft [{nz[0]}, {nz[-1]}] m")
    return node


def unbalance_force(system: RotorSystem, speed: float, unbalance) -> np.ndarray:
    """Complex force amplitudes f (n,) of the unbalances at speed W (N).

    ``unbalance``: sequence of (node or z, m e in kg m, angle in degrees); a Python int is a
    node index, a float an axial position z in m (nearest node). f = m e W^2 e^(i theta)
    [1, -i] on the node's x, y DOFs.
    """
    f = np.zeros(system.n, complex)
    for i, u in enumerate(unbalance):
        try:
            where, me, ang = u
        except (TypeError, ValueError):
            raise ModelError(f"unbalance #{i + 1}: {u!r} must be (node or z, m*e kg m, angle deg)") from None
        me, ang = float(me), float(ang)
        if not (np.isfinite(me) and me >= 0 and np.isfinite(ang)):
            raise ModelError(f"unbalance #{i + 1}: m*e={me} kg m must be >= 0 and angle={ang} deg finite")
        node = _node_of(system, where, i)
        f[4 * node : 4 * node + 2] += me * speed**2 * np.exp(1j * np.deg2rad(ang)) * _FWD
    return f


def unbalance_response(system: RotorSystem, speed: float, unbalance, hotspots=None, *, dynamic=None) -> UnbalanceResponse:
    """1x probe phasors (m) and hot-spot motion for given unbalances at speed W (rad/s).

    X = H(iW) f with f from :func:`unbalance_force`.

    Examples
    --------
    Unbalance response scales with W^2 / |A(iW)|; a mass at 90 degrees lags one at 0 by 90:

    >>> from model import load_machine
    >>> s = load_machine("demo_sr")
    >>> a = unbalance_response(s, 300.0, [(2.5, 0.01, 0.0)]).probe
    >>> b = unbalance_response(s, 300.0, [(2.5, 0.01, 90.0)]).probe
    >>> bool(np.allclose(b, 1j * a))
    True
    """
    speed = float(speed)
    names, hs = _hotspots(system, hotspots)
    A = _dynamic(system, speed, dynamic)
    f = unbalance_force(system, speed, unbalance)
    X = A.solve(1j * speed, f) if np.any(f) else np.zeros(system.n, complex)
    C = _probe_matrix(system)
    S = np.vstack([h.S for h in hs]) if hs else np.zeros((0, system.n))
    sx = S @ X
    fwd = np.array([_LEFT @ sx[2 * j : 2 * j + 2] for j in range(len(hs))], complex)
    rot = np.zeros(2 * len(hs))
    rot[0::2], rot[1::2] = fwd.real, fwd.imag
    return UnbalanceResponse(
        speed_rad_s=speed,
        hotspots=tuple(names),
        probes=tuple(p.name for p in system.probes),
        probe=_ro(C @ X),
        hotspot=_ro(sx),
        hotspot_rotor=_ro(rot),
        forward=_ro(fwd),
        x=_ro(X),
    )


def averaged_thermal_matrix(bow: BowResponse, p, q, mechanisms) -> np.ndarray:
    """A of the averaged rotor-fixed bow equation dw/dt = A w + b (complex, m x m).

    A = -diag(q) + diag(p_j W (iW)^k_j) G: its eigenvalues are the quasi-static thermal
    eigenvalues lambda_T - iW (THEORY.md section 6), exact to O(q/W).
    """
    W = bow.speed_rad_s
    p = np.broadcast_to(np.asarray(p, float), (len(bow.hotspots),))
    q = np.broadcast_to(np.asarray(q, float), (len(bow.hotspots),))
    if isinstance(mechanisms, str):
        mechanisms = [mechanisms] * len(bow.hotspots)
    gain = np.array([pj * W * mechanism_factor(W, mk) for pj, mk in zip(p, mechanisms)])
    return -np.diag(q).astype(complex) + gain[:, None] * bow.forward
