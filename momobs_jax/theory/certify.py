r"""A Lyapunov certificate of robust finite-time convergence, searched by a semidefinite program.

Theorem 1 (:mod:`momobs_jax.theory.theorem1`) is the sufficient condition of *one* Lyapunov function
whose matrix is fixed by the gains. :func:`certify` proves the same statement -- every
solution of the inclusion (13)-(14) reaches the origin in finite time, for every perturbation
within the bounds -- by *searching* that matrix.

**The theorem it rests on** (Moreno & Osorio, "Strict Lyapunov functions for the
super-twisting algorithm", IEEE TAC 57(4), 2012, Theorems 1-2 and their proof; "A Lyapunov
approach to second-order sliding mode controllers and observers", IEEE CDC 2008, for the
linear terms). With ``zeta = (|x1|^1/2 sgn x1, x1, x2)`` the inclusion reads, for ``x1 != 0``,

    zeta' = (1 / |zeta1|) A1 zeta + A2 zeta,
    A1 = [[-k1/2, 0, 1/2], [0, -k1, 0], [-k3, 0, 0]],
    A2 = [[-k2/2, 0, 0], [0, -k2, 1], [0, -k4, 0]],

and any perturbation within the bounds is a time-varying change of the gains: ``rho1 = a1
|x1|^1/2 sgn x1 + a3 x1`` and ``rho2 = b2 sgn x1 + b4 x1`` with ``|a1| <= d1``, ``|a3| <= d3``,
``|b2| <= d2``, ``|b4| <= d4`` (``k1 -> k1 - a1``, ``k2 -> k2 - a3``, ``k3 -> k3 - b2``, ``k4 ->
k4 - b4``). For ``V = zeta^T P zeta``, ``|zeta1| V' = zeta^T Q1 zeta + |zeta1| zeta^T Q2 zeta``
with ``Qi = Ai^T P + P Ai``. On the trajectory ``zeta2 = |zeta1| zeta1``, so the terms of
``|zeta1| zeta^T Q2 zeta`` that contain ``zeta1`` are quadratic forms (``|zeta1| zeta1^2 =
zeta1 zeta2``, ``|zeta1| zeta1 zeta2 = zeta2^2``, ``|zeta1| zeta1 zeta3 = zeta2 zeta3``) and move
into ``Q1``: call the results ``Q1'`` and ``Q2'`` (``Q2`` without its first row and column). If

    P > 0,   Q1'(v) + t_v (e1 e2^T + e2 e1^T) <= -eps I  (t_v >= 0),   Q2'(v) <= 0

at every vertex ``v`` of the box of ``(a1, a3, b2, b4)`` (the S-procedure term uses ``zeta1
zeta2 = |zeta1|^3 >= 0``), then ``V' <= -eps |zeta|^2 / |zeta1| <= -eps |zeta| <= -kappa
V^1/2`` with ``kappa = eps / sqrt(lambda_max P)`` wherever ``x1 != 0``, for every admissible
perturbation (affine in ``(a1, a3, b2, b4)``, so the vertices suffice); ``V`` is continuous and
the trajectories cross ``x1 = 0`` (Moreno & Osorio's argument, via Zubov's theorem), so the
origin is reached within ``2 V(0)^1/2 / kappa``. For the SOSM (``k2 = k4 = 0``) the basis is
``(zeta1, x2)`` and ``d3 = d4 = 0`` is required, as in Theorem 1.

**How it is computed.** Gains and bounds are first made dimensionless with the two scalings
under which the inclusion keeps its form (time by ``c``, ``p~`` by ``a``: the verdict of the
unit-consistent Theorem 1 is invariant under both), so that ``k1 = k2 = 1`` (``k1 = 1`` for the
SOSM) and the SDP is well conditioned; it maximises ``eps`` with ``trace P = 1``. The solver's
answer is then *checked* in float64 with numpy (eigenvalues of every vertex matrix): ``ok`` is
true only if that check passes with a margin, so a solver's tolerance never certifies. The
returned ``P`` and ``rate`` are in the caller's units.

It is a continuous-time statement: gains it certifies can still chatter widely or go unstable
under explicit Euler at a coarse sample period (see notebook 5).

Needs ``cvxpy`` and an SDP solver (Clarabel, else SCS): ``pip install momobs-jax[certify]``.
"""

from __future__ import annotations

import functools
import itertools
import warnings
from typing import NamedTuple

import numpy as np

from momobs_jax._types import Validated
from momobs_jax.observers.gains import SOSMGains, SOSMLGains
from momobs_jax.observers.registry import appendix_names
from momobs_jax.theory.theorem1 import as_delta

_M = np.zeros((3, 3))
_M[0, 1] = _M[1, 0] = 1.0  # zeta^T M zeta = 2 zeta1 zeta2 >= 0 on the trajectories
_TOL = 1e-7  # verified eps (in units of trace P = 1) must exceed this


class Certificate(NamedTuple):
    """Per joint: ``ok`` (bool), ``P`` ``(..., 3, 3)`` (``V = zeta^T P zeta`` in the caller's
    units, ``zeta = (|p~|^1/2 sgn p~, p~, sigma - tau_e)``; NaN where not certified), ``rate``
    (``kappa`` in ``V' <= -kappa V^1/2``, in V^1/2/s; 0 where not certified)."""

    ok: np.ndarray
    P: np.ndarray
    rate: np.ndarray

    def settling_time(self, x1, x2) -> np.ndarray:
        """Upper bound ``2 V(x)^1/2 / rate`` on the time to reach the origin from ``(x1 = p~,
        x2 = sigma - tau_e)`` (inf where not certified); broadcasts like ``ok``."""
        x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
        z = np.stack([np.sqrt(np.abs(x1)) * np.sign(x1), x1, x2], axis=-1)
        V = np.einsum("...i,...ij,...j->...", z, self.P, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.ok, 2 * np.sqrt(np.maximum(V, 0.0)) / self.rate, np.inf)


def _rows(k1, k2, k3, k4):
    """``A1``, ``A2`` (module docstring) as nested lists, for ``np.array`` or ``cp.bmat``."""
    A1 = [[-k1 / 2, 0, 0.5], [0, -k1, 0], [-k3, 0, 0]]
    A2 = [[-k2 / 2, 0, 0], [0, -k2, 1], [0, -k4, 0]]
    return A1, A2


def _matrices(k, v):
    """``A1``, ``A2`` at gains ``k = (k1, k2, k3, k4)`` perturbed by the vertex ``v = (a1, a3,
    b2, b4)``."""
    return tuple(np.array(m) for m in _rows(*(ki - vi for ki, vi in zip(k, v, strict=True))))


def _moved(Q2):
    """The part of ``|zeta1| zeta^T Q2 zeta`` that is a quadratic form on the trajectories."""
    return [
        [0, Q2[0, 0] / 2, 0],
        [Q2[0, 0] / 2, 2 * Q2[0, 1], Q2[0, 2]],
        [0, Q2[0, 2], 0],
    ]


@functools.lru_cache(maxsize=2)
def _problem(sosm: bool):
    """The parametrised SDP (DPP: compiled once, re-solved with new parameter values)."""
    import cvxpy as cp

    k = cp.Parameter(4)
    d = cp.Parameter(4, nonneg=True)
    P = cp.Variable((3, 3), symmetric=True)
    eps = cp.Variable()
    E = np.diag([1.0, 0.0, 1.0]) if sosm else np.eye(3)
    cons = [cp.trace(P) == 1, P >> eps * E]
    signs = list(itertools.product((-1.0, 1.0), repeat=4))
    taus = cp.Variable(len(signs), nonneg=True)
    if sosm:  # basis (zeta1, x2): the zeta2 row of P is zero, no S-procedure term
        cons += [P[0, 1] == 0, P[1, 1] == 0, P[1, 2] == 0, taus == 0]

    def mats(s):
        return tuple(cp.bmat(m) for m in _rows(*(k[i] - s[i] * d[i] for i in range(4))))

    for j, s in enumerate(signs):
        A1, A2 = mats(s)
        Q1 = A1.T @ P + P @ A1
        Q2 = A2.T @ P + P @ A2
        Q1m = Q1 + cp.bmat(_moved(Q2)) + taus[j] * _M
        cons.append((Q1m + Q1m.T) / 2 << -eps * E)
        if s[0] < 0 and s[2] < 0:  # Q2' depends on (a3, b4) only: 4 of the 16 vertices
            # strictly negative (SOSML), so that the float64 check below needs no tolerance;
            # for the SOSM, Q2' vanishes identically
            Q2r = Q2[1:, 1:]
            cons.append((Q2r + Q2r.T) / 2 << (0 if sosm else -eps / 100 * np.eye(2)))
    prob = cp.Problem(cp.Maximize(eps), cons)
    return prob, k, d, P, taus


def _normalise(k, d, sosm):
    """Dimensionless gains and bounds (module docstring), and the scalings ``(s, a)``: time
    ``t = s tau``, ``p~ = a y1``, ``sigma - tau_e = (a / s) y2``."""
    k1, k2, k3, k4 = k
    s = 1.0 / k1 if sosm else 1.0 / k2
    a = (s * k1) ** 2
    kn = (s * k1 / np.sqrt(a), s * k2, s * s * k3 / a, s * s * k4)
    dn = (s * d[0] / np.sqrt(a), s * s * d[1] / a, s * d[2], s * s * d[3])
    return kn, dn, s, a


def _verify(kn, dn, P, taus, sosm):
    """``(eps, P)``: the ``eps`` that the solution provably achieves, from eigenvalues in
    float64 (<= 0: none), and the symmetrised ``P`` it holds for. ``eps`` is the smallest of
    ``P``'s eigenvalues and of the vertex matrices' margins (the smaller of the two gives a
    smaller, still valid rate)."""
    P = (P + P.T) / 2
    if sosm:
        P[0, 1] = P[1, 0] = P[1, 1] = P[1, 2] = P[2, 1] = 0.0
    idx = [0, 2] if sosm else [0, 1, 2]
    eps = np.linalg.eigvalsh(P[np.ix_(idx, idx)]).min()
    taus = np.zeros_like(taus) if sosm else np.maximum(taus, 0.0)
    # vertex order as in _problem: (a1, a3, b2, b4) signs
    signs = list(itertools.product((-1.0, 1.0), repeat=4))
    for j, sg in enumerate(signs):
        v = [si * di for si, di in zip(sg, (dn[0], dn[2], dn[1], dn[3]), strict=True)]
        # the SDP's parameter order is (k1, k2, k3, k4) with bounds (d1, d3, d2, d4)
        A1, A2 = _matrices(kn, v)
        Q1 = A1.T @ P + P @ A1
        Q2 = A2.T @ P + P @ A2
        Q1m = Q1 + np.array(_moved(Q2)) + taus[j] * _M
        worst = np.linalg.eigvalsh(Q1m[np.ix_(idx, idx)]).max()
        if sosm and np.any(np.abs(Q1m[1]) > 1e-12 * np.abs(Q1m).max()):
            return -np.inf, P  # the zeta2 row must vanish identically
        eps = min(eps, -worst)
        if np.linalg.eigvalsh(Q2[1:, 1:]).max() > 0.0:
            return -np.inf, P
    return eps, P


def _certify_one(k, d, sosm):
    import cvxpy as cp

    if sosm and (d[2] > 0 or d[3] > 0):
        return False, np.full((3, 3), np.nan), 0.0  # the STA cannot reject d3, d4 (as Theorem 1)
    kn, dn, s, a = _normalise(k, d, sosm)
    prob, kp, dp, P, taus = _problem(sosm)
    kp.value = np.asarray(kn, float)
    # the SDP perturbs (k1, k2, k3, k4) by (a1, a3, b2, b4): bounds (d1, d3, d2, d4)
    dp.value = np.asarray((dn[0], dn[2], dn[1], dn[3]), float)
    try:
        with warnings.catch_warnings():  # "inaccurate" answers are checked below anyway
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=_solver())
    except cp.error.SolverError:
        return False, np.full((3, 3), np.nan), 0.0
    if P.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        return False, np.full((3, 3), np.nan), 0.0
    eps, Pn = _verify(kn, dn, np.array(P.value), np.array(taus.value), sosm)
    if not eps > _TOL:
        return False, np.full((3, 3), np.nan), 0.0
    Dinv = np.diag([1 / np.sqrt(a), 1 / a, s / a])
    lam = np.linalg.eigvalsh(Pn).max()
    rate = eps / np.sqrt(lam) / s
    return True, Dinv @ Pn @ Dinv, rate


def _solver():
    import cvxpy as cp

    return "CLARABEL" if "CLARABEL" in cp.installed_solvers() else "SCS"


def certify(gains: Validated[SOSMLGains | SOSMGains], delta) -> Certificate:
    """A numerical proof of robust finite-time convergence of the SOSML/SOSM error dynamics
    (13)-(14) for the perturbation bounds ``delta``, per joint (module docstring: the theorem
    it rests on, the SDP, and how its answer is checked).

    Less conservative than :func:`momobs_jax.theorem1` (it searches the Lyapunov matrix that
    Theorem 1 fixes); like it, a continuous-time statement. An offline design tool: one small
    SDP (cvxpy + Clarabel) per distinct gain set, about 10 ms each, not ``jit``-able.

    Args:
      gains: ``SOSMLGains`` or ``SOSMGains``, leaves scalars or arrays of one shape (joints, or
        any batch), finite and > 0.
      delta: ``(d1, d2, d3, d4)`` (units as in :func:`momobs_jax.theorem1`), each a scalar or
        broadcastable to the gains, finite and >= 0.

    Returns:
      :class:`Certificate` with ``.ok`` of the gains' broadcast shape.

    Example:
      >>> import momobs_jax as mo
      >>> g = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)   # the paper's set 1
      >>> bool(mo.theorem1(g, (0, 10.0, 0, 0)).ok), bool(mo.certify(g, (0, 10.0, 0, 0)).ok)
      (False, True)
    """
    try:
        import cvxpy  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "certify needs cvxpy and an SDP solver: pip install 'momobs-jax[certify]'"
        ) from e
    d = as_delta(delta)
    names = appendix_names(gains, "certify")  # (k1, k2, k3, k4); None: the SOSM's 0
    sosm = names[1] is None
    leaves = []
    for name in names:
        if name is None:
            leaves.append(np.asarray(0.0))
            continue
        x = np.asarray(getattr(gains, name), dtype=float)
        if not np.all(np.isfinite(x)) or np.any(x <= 0):
            raise ValueError(f"gains.{name} must be finite and > 0 everywhere, got {x!r}")
        leaves.append(x)
    arrays = np.broadcast_arrays(*leaves, *(np.asarray(x, dtype=float) for x in d))
    shape = arrays[0].shape
    flat = np.stack([a.ravel() for a in arrays], axis=1)
    unique, inverse = np.unique(flat, axis=0, return_inverse=True)
    results = [_certify_one(tuple(row[:4]), tuple(row[4:]), sosm) for row in unique]
    inverse = inverse.ravel()
    ok = np.array([r[0] for r in results], dtype=bool)[inverse].reshape(shape)
    P = np.stack([r[1] for r in results])[inverse].reshape(*shape, 3, 3)
    rate = np.array([r[2] for r in results])[inverse].reshape(shape)
    return Certificate(ok=ok, P=P, rate=rate)
