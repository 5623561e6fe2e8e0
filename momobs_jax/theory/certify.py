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

**How it is computed** (:mod:`momobs_jax.theory.lmi`). Gains and bounds are made
dimensionless with the two scalings under which the inclusion keeps its form (time by ``c``,
``p~`` by ``a``: the verdict of the unit-consistent Theorem 1 is invariant under both), the
coordinates are balanced by a positive diagonal chosen from the gains (so that any gain ratio
is well conditioned), and ``eps`` is maximised with ``trace P = 1``: by a batched log-barrier
method in JAX (``solver="barrier"``, the default: every joint and gain set at once, no extra
dependency) or by cvxpy (``solver="cvxpy"``, Clarabel or SCS: ``pip install
momobs-jax[certify]``). The answer is then *checked* in float64 with numpy (eigenvalues of
every vertex matrix, against a bound on the rounding of that very computation): ``ok`` is true
only if that check passes, so no solver's tolerance ever certifies. The returned ``P``,
``tau`` (the S-procedure multipliers) and ``rate`` are in the caller's units, and
:func:`verify_certificate` re-checks them against gains and bounds (a stored certificate).

It is a continuous-time statement: gains it certifies can still chatter widely or go unstable
under explicit Euler at a coarse sample period (see notebook 5 and
:func:`momobs_jax.discrete_stability`).
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import numpy as np

from momobs_jax._types import Validated
from momobs_jax.observers.gains import SOSMGains, SOSMLGains
from momobs_jax.observers.registry import appendix_names
from momobs_jax.theory import lmi
from momobs_jax.theory.theorem1 import as_delta

SOLVERS = ("barrier", "cvxpy")


class Certificate(NamedTuple):
    """Per joint: ``ok`` (bool), ``P`` ``(..., 3, 3)`` (``V = zeta^T P zeta`` in the caller's
    units, ``zeta = (|p~|^1/2 sgn p~, p~, sigma - tau_e)``; NaN where not certified), ``rate``
    (``kappa`` in ``V' <= -kappa V^1/2``, in V^1/2/s; 0 where not certified) and ``tau``
    ``(..., 16)`` (the S-procedure multipliers of the 16 vertices, in the caller's units:
    with ``P`` they are the whole certificate, which :func:`verify_certificate` re-checks;
    None for a certificate built by hand)."""

    ok: np.ndarray
    P: np.ndarray
    rate: np.ndarray
    tau: np.ndarray | None = None

    def settling_time(self, x1, x2) -> np.ndarray:
        """Upper bound ``2 V(x)^1/2 / rate`` on the time to reach the origin from ``(x1 = p~,
        x2 = sigma - tau_e)`` (inf where not certified); broadcasts like ``ok``."""
        x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
        z = np.stack([np.sqrt(np.abs(x1)) * np.sign(x1), x1, x2], axis=-1)
        V = np.einsum("...i,...ij,...j->...", z, self.P, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.ok, 2 * np.sqrt(np.maximum(V, 0.0)) / self.rate, np.inf)


def _scalings(s, a):
    """``Dn`` with ``zeta = Dn zeta^`` (caller -> normalised coordinates), ``(N, 3)``."""
    return np.stack([np.sqrt(a), a, a / s], -1)


def _checked(kn, dn, s, a, P_hat, tau_hat, sosm):
    """``(ok, P, rate, tau)`` in the caller's units from a normalised candidate, after
    :func:`momobs_jax.theory.lmi.verify`."""
    eps, lam_P, lam_max = lmi.verify(kn, dn, P_hat, tau_hat, sosm)
    ok = (eps > 0) & (lam_P > 0)
    b1 = lmi.balance(kn, sosm)[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(ok, eps / (b1 * np.sqrt(lam_max)) / s, 0.0)
    D = _scalings(s, a)
    P = P_hat / (D[:, :, None] * D[:, None, :])
    P = np.where(ok[:, None, None], (P + np.swapaxes(P, -1, -2)) / 2, np.nan)
    tau = np.where(ok[:, None], tau_hat / (s * a)[:, None], np.nan)
    return ok, P, rate, tau


@functools.lru_cache(maxsize=2)
def _problem(sosm: bool):
    """The parametrised SDP of ``solver="cvxpy"`` in normalised, balanced coordinates (DPP:
    compiled once, re-solved with new parameter values). With ``zeta^ = B zeta~``, every
    ``Ai^T P^ + P^ Ai`` in balanced coordinates is ``Ai~^T P~ + P~ Ai~`` with ``Ai~ = B^-1 Ai
    B``, and the moved terms scale by ``b2 / b1``: the parameters are those matrices."""
    import cvxpy as cp

    A1 = [cp.Parameter((3, 3)) for _ in range(16)]
    A2 = [cp.Parameter((3, 3)) for _ in range(16)]
    A2r = [cp.Parameter((3, 3)) for _ in range(16)]  # (b2 / b1) A2~, for the moved part
    P = cp.Variable((3, 3), symmetric=True)
    eps = cp.Variable()
    E = np.diag([1.0, 0.0, 1.0]) if sosm else np.eye(3)
    cons = [cp.trace(P) == 1, P >> eps * E]
    taus = cp.Variable(16, nonneg=True)
    if sosm:  # basis (zeta1, x2): the zeta2 row of P is zero, no S-procedure term
        cons += [P[0, 1] == 0, P[1, 1] == 0, P[1, 2] == 0, taus == 0]
    for j in range(16):
        Q1 = A1[j].T @ P + P @ A1[j]
        R = A2r[j].T @ P + P @ A2r[j]
        moved = cp.bmat([[0, R[0, 0] / 2, 0], [R[0, 0] / 2, 2 * R[0, 1], R[0, 2]],
                         [0, R[0, 2], 0]])  # fmt: skip
        Q1m = Q1 + moved + taus[j] * lmi._M
        cons.append((Q1m + Q1m.T) / 2 << -eps * E)
        if j in lmi.Q2_VERTICES and not sosm:
            Q2 = A2[j].T @ P + P @ A2[j]
            Q2r = Q2[1:, 1:]
            cons.append((Q2r + Q2r.T) / 2 << -eps / 100 * np.eye(2))
    prob = cp.Problem(cp.Maximize(eps), cons)
    return prob, A1, A2, A2r, P, taus


def _search_cvxpy(kn, dn, sosm):
    """``(P, tau)`` in the normalised basis from cvxpy, one SDP per row (NaN where the solver
    fails)."""
    import cvxpy as cp

    prob, A1p, A2p, A2rp, P, taus = _problem(sosm)
    solver = "CLARABEL" if "CLARABEL" in cp.installed_solvers() else "SCS"
    b = lmi.balance(kn, sosm)
    A1, A2 = lmi.vertex_matrices(kn, dn)  # (N, 16, 3, 3) each
    sim = lambda A, i: A / b[i][:, None] * b[i][None, :]  # noqa: E731  (B^-1 A B)
    out_P, out_t = np.full((len(kn), 3, 3), np.nan), np.full((len(kn), 16), np.nan)
    for i in range(len(kn)):
        for j in range(16):
            A1p[j].value, A2p[j].value = sim(A1[i, j], i), sim(A2[i, j], i)
            A2rp[j].value = b[i, 1] / b[i, 0] * A2p[j].value
        try:
            with warnings.catch_warnings():  # "inaccurate" answers are checked anyway
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=solver)
        except cp.error.SolverError:
            continue
        if P.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
            continue
        out_P[i] = np.asarray(P.value) / np.outer(b[i], b[i])
        out_t[i] = np.maximum(np.asarray(taus.value), 0.0) / (b[i, 0] * b[i, 1])
    return out_P, out_t


def _appendix_leaves(gains, caller: str):
    """``(k1, k2, k3, k4)`` leaves of ``gains`` as float arrays (the SOSM's ``k2 = k4 = 0``)
    and whether they are the SOSM's; ``ValueError`` naming a gain that is not finite and
    > 0."""
    names = appendix_names(gains, caller)  # (k1, k2, k3, k4); None: the SOSM's 0
    leaves = []
    for name in names:
        if name is None:
            leaves.append(np.asarray(0.0))
            continue
        x = np.asarray(getattr(gains, name), dtype=float)
        if not np.all(np.isfinite(x)) or np.any(x <= 0):
            raise ValueError(f"gains.{name} must be finite and > 0 everywhere, got {x!r}")
        leaves.append(x)
    return leaves, names[1] is None


def _rows_of(gains, delta, caller: str):
    """The gains and bounds as ``(N, 4)`` rows ``(k1..k4)``, ``(d1..d4)``, their broadcast
    shape, and whether they are the SOSM's."""
    leaves, sosm = _appendix_leaves(gains, caller)
    d = as_delta(delta)
    arrays = np.broadcast_arrays(*leaves, *(np.asarray(x, dtype=float) for x in d))
    shape = arrays[0].shape
    flat = np.stack([a.ravel() for a in arrays], axis=1)
    return flat[:, :4], flat[:, 4:], shape, sosm


def _uncertifiable(k, d, sosm):
    """Rows no certificate of this form can cover: the STA cannot reject ``d3``, ``d4``
    (as in Theorem 1)."""
    if sosm:
        return (d[:, 2] > 0) | (d[:, 3] > 0)
    return np.zeros(len(k), bool)


def _certificate_rows(P, tau, shape, where: str):
    """``(P, tau)`` of a certificate broadcast to ``shape`` and flattened, ``(N, 3, 3)`` and
    ``(N, 16)``; ``ValueError`` naming ``where`` otherwise."""
    P, tau = np.asarray(P, dtype=float), np.asarray(tau, dtype=float)
    try:
        return (np.broadcast_to(P, (*shape, 3, 3)).reshape(-1, 3, 3),
                np.broadcast_to(tau, (*shape, 16)).reshape(-1, 16))  # fmt: skip
    except ValueError:
        raise ValueError(
            f"{where}: P must be (..., 3, 3) and tau (..., 16) for gains of shape {shape}, "
            f"got {P.shape} and {tau.shape}"
        ) from None


def _to_normalised(P, tau, s, a):
    """A caller-unit ``(P, tau)`` in the normalised basis of gains with scalings ``(s, a)``."""
    D = _scalings(s, a)
    return P * (D[:, :, None] * D[:, None, :]), tau * (s * a)[:, None]


def _result(k, d, sosm, shape, kn, dn, s, a, P_hat, tau_hat, inverse=None) -> Certificate:
    """The checked :class:`Certificate` of normalised candidates, reshaped to ``shape``
    (``inverse``: from unique rows back to all rows)."""
    ok, P, rate, tau = _checked(kn, dn, s, a, P_hat, tau_hat, sosm)
    never = _uncertifiable(k, d, sosm)
    ok, rate = ok & ~never, np.where(never, 0.0, rate)
    P[never], tau[never] = np.nan, np.nan
    if inverse is not None:
        ok, P, rate, tau = ok[inverse], P[inverse], rate[inverse], tau[inverse]
    return Certificate(ok=ok.reshape(shape), P=P.reshape(*shape, 3, 3),
                       rate=rate.reshape(shape), tau=tau.reshape(*shape, 16))  # fmt: skip


def certify(gains: Validated[SOSMLGains | SOSMGains], delta, *, solver: str = "barrier",
            start: Certificate | None = None) -> Certificate:  # fmt: skip
    """A numerical proof of robust finite-time convergence of the SOSML/SOSM error dynamics
    (13)-(14) for the perturbation bounds ``delta``, per joint (module docstring: the theorem
    it rests on, the SDP, and how its answer is checked).

    Less conservative than :func:`momobs_jax.theorem1` (it searches the Lyapunov matrix that
    Theorem 1 fixes, and certifies every set Theorem 1 does); like it, a continuous-time
    statement. Not ``jit``-able (its answer is checked in numpy); a few ms per batch of gain
    sets with the barrier method (one compile per batch size, about a second).

    Args:
      gains: ``SOSMLGains`` or ``SOSMGains``, leaves scalars or arrays of one shape (joints, or
        any batch), finite and > 0.
      delta: ``(d1, d2, d3, d4)`` (units as in :func:`momobs_jax.theorem1`), each a scalar or
        broadcastable to the gains, finite and >= 0.
      solver: ``"barrier"`` (default: the batched interior-point search of
        :mod:`momobs_jax.theory.lmi`) or ``"cvxpy"`` (an SDP per gain set through cvxpy,
        ``pip install momobs-jax[certify]``); either answer is checked the same way.
      start: a certificate of nearby gains (broadcastable to these): with the barrier
        solver, each gain set whose ``start`` holds a matrix is re-centred from it by a few
        Newton steps (what the tuner does after each step) instead of a full search.

    Returns:
      :class:`Certificate` with ``.ok`` of the gains' broadcast shape.

    Example:
      >>> import momobs_jax as mo
      >>> g = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)   # the paper's set 1
      >>> bool(mo.theorem1(g, (0, 10.0, 0, 0)).ok), bool(mo.certify(g, (0, 10.0, 0, 0)).ok)
      (False, True)
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if solver == "cvxpy":
        try:
            import cvxpy  # noqa: F401
        except ImportError as e:
            raise ImportError(
                "certify(solver='cvxpy') needs cvxpy and an SDP solver: pip install "
                "'momobs-jax[certify]' (or use the default solver='barrier')"
            ) from e
    k, d, shape, sosm = _rows_of(gains, delta, "certify")
    if start is not None:
        if solver != "barrier":
            raise ValueError("certify(start=...) re-centres with the barrier solver only")
        P0, tau0 = _certificate_rows(start.P, start.tau, shape, "certify(start=...)")
        kn, dn, s, a = lmi.normalise(k, d, sosm)
        P_hat, tau_hat = lmi.search(kn, dn, sosm, start=_to_normalised(P0, tau0, s, a))
        fresh = ~(np.all(np.isfinite(P0), axis=(1, 2)) & np.all(np.isfinite(tau0), axis=1))
        if np.any(fresh):  # no matrix to start from: the full search
            P_hat[fresh], tau_hat[fresh] = lmi.search(kn[fresh], dn[fresh], sosm)
        return _result(k, d, sosm, shape, kn, dn, s, a, P_hat, tau_hat)
    unique, inverse = np.unique(np.concatenate([k, d], 1), axis=0, return_inverse=True)
    ku, du = unique[:, :4], unique[:, 4:]
    kn, dn, s, a = lmi.normalise(ku, du, sosm)
    if solver == "cvxpy":
        P_hat, tau_hat = _search_cvxpy(kn, dn, sosm)
    else:
        P_hat, tau_hat = lmi.search(kn, dn, sosm)
    return _result(ku, du, sosm, shape, kn, dn, s, a, P_hat, tau_hat, inverse.ravel())


def verify_certificate(gains: Validated[SOSMLGains | SOSMGains], delta, P, tau) -> Certificate:
    """Re-check a certificate ``(P, tau)`` (e.g. one stored in a ``gains.json``) for ``gains``
    and ``delta``, with the float64 check that :func:`certify` applies to its own answers.

    Args:
      gains, delta: as in :func:`certify`.
      P: ``(..., 3, 3)`` Lyapunov matrices in the caller's units (:attr:`Certificate.P`).
      tau: ``(..., 16)`` S-procedure multipliers (:attr:`Certificate.tau`).

    Returns:
      :class:`Certificate`: ``ok`` where ``(P, tau)`` proves convergence for these gains and
      bounds, with its rate (the given ``P`` and ``tau`` where ok).

    Raises:
      ValueError: ``P`` or ``tau`` of the wrong shape for the gains.

    Example:
      >>> import momobs_jax as mo
      >>> g = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)
      >>> c = mo.certify(g, (0, 50.0, 0, 0))
      >>> [bool(mo.verify_certificate(g, (0, d2, 0, 0), c.P, c.tau).ok) for d2 in (50, 80)]
      [True, False]
    """
    k, d, shape, sosm = _rows_of(gains, delta, "verify_certificate")
    P, tau = _certificate_rows(P, tau, shape, "verify_certificate")
    kn, dn, s, a = lmi.normalise(k, d, sosm)
    P_hat, tau_hat = _to_normalised(P, tau, s, a)
    return _result(k, d, sosm, shape, kn, dn, s, a, P_hat, tau_hat)
