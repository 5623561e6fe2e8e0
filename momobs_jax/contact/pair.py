"""Two simultaneous contacts on different links, greedily (issue 32's stretch).

From one sample ``tau = J_1^T f_1 + J_2^T f_2`` has ``n`` equations for 10 unknowns (two
surface points, two forces): on a 7-joint arm the pair is not determined by one sample, and
the search can only pick, among the pairs that explain ``tau``, a plausible one. Greedy:

1. the best single contact (:func:`~.localize.localize`'s solve): candidate ``a``;
2. with ``a`` fixed, every candidate ``b`` on another link: the damped least squares of
   ``[J_a^T J_b^T] [f_a; f_b] = tau`` (6 unknowns), each force projected onto its push cone,
   the residual; the best ``b``;
3. with ``b`` fixed, ``a`` searched again over the links other than ``b``'s (one pass of
   coordinate descent).

The pair is kept only if the single contact's residual exceeds ``floor`` (the noise) and
the pair lowers it by more than ``gain`` (relative); otherwise the second contact is
reported absent (body ``-1``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.contact._common import (
    Setup,
    _cone,
    body_names,
    cached,
    candidate_forces,
    check_samples,
)
from momobs_jax.contact._kinematics import kinematics, point_jacobians
from momobs_jax.contact.candidates import Candidates, contact_candidates
from momobs_jax.robots.robot import Robot


class PairLocalization(NamedTuple):
    """Per sample: ``link``/``body`` ``(..., 2)`` the two links (the second ``""``/``-1``
    when one contact explains ``tau`` as well), ``point``/``force`` ``(..., 2, 3)`` world (m,
    N; the second 0 when absent), ``residual`` the pair's ``|J^T f - tau|``,
    ``single_residual`` the best single contact's."""

    link: np.ndarray
    body: np.ndarray
    point: np.ndarray
    force: np.ndarray
    residual: np.ndarray
    single_residual: np.ndarray


def _pair_forces(Ja, Jb, nua, nub, tau, mu, damping):
    """Forces of ``a`` (fixed, ``(n, 3)``) with each ``b`` (``(C, n, 3)``): ``(C, 3)`` each
    and the residual ``(C,)``."""
    C = Jb.shape[0]
    K = jnp.concatenate([jnp.broadcast_to(Ja, Jb.shape), Jb], axis=2)  # (C, n, 6)
    A = jnp.einsum("cni,cnj->cij", K, K)
    scale = jnp.trace(A, axis1=1, axis2=2)[:, None, None] / 6.0 + 1e-12
    f = jnp.linalg.solve(A + damping * scale * jnp.eye(6, dtype=K.dtype),
                         jnp.einsum("cni,n->ci", K, tau)[..., None])[..., 0]  # fmt: skip
    fa = jax.vmap(_cone, in_axes=(0, None, None))(f[:, :3], nua, mu)
    fb = jax.vmap(_cone, in_axes=(0, 0, None))(f[:, 3:], nub, mu)
    res = jnp.linalg.norm(jnp.einsum("cni,ci->cn", K, jnp.concatenate([fa, fb], 1)) - tau, axis=1)
    return fa, fb, jnp.where(jnp.isfinite(res), res, jnp.inf).reshape(C)


def _pair(s: Setup, q, tau, mu, damping, gain, floor):
    d = kinematics(s.model, q)
    body = jnp.asarray(s.body)
    R = d.xmat[body]
    x = d.xpos[body] + jnp.einsum("cij,cj->ci", R, jnp.asarray(s.point))
    nu = jnp.einsum("cij,cj->ci", R, jnp.asarray(s.normal))
    J = point_jacobians(s.chain, d, body, x)
    tau = tau.astype(J.dtype)
    f1, r1 = candidate_forces(J, tau, nu, mu, damping)
    a = jnp.argmin(r1)
    _, _, rb = _pair_forces(J[a], J, nu[a], nu, tau, mu, damping)
    b = jnp.argmin(jnp.where(body == body[a], jnp.inf, rb))
    _, _, ra = _pair_forces(J[b], J, nu[b], nu, tau, mu, damping)  # a again, b fixed
    a2 = jnp.argmin(jnp.where(body == body[b], jnp.inf, ra))
    fa, fb, r = _pair_forces(J[a2], J[b][None], nu[a2], nu[b][None], tau, mu, damping)
    keep = (r[0] < (1.0 - gain) * r1[a]) & (r1[a] > floor)
    pa = jnp.where(keep, a2, a)
    points = jnp.stack([x[pa], jnp.where(keep, x[b], 0.0)])
    forces = jnp.stack([jnp.where(keep, fa[0], f1[a]), jnp.where(keep, fb[0], 0.0)])
    return pa, jnp.where(keep, b, -1), points, forces, jnp.where(keep, r[0], r1[a]), r1[a]


def localize_pair(robot: Robot, q, tau_ext, *, candidates: Candidates | None = None,
                  spacing: float = 0.02, friction: float = 0.5, damping: float = 1e-6,
                  gain: float = 0.2, floor: float = 0.05) -> PairLocalization:  # fmt: skip
    """Two contacts on different links per sample (module docstring).

    Args:
      robot, q, tau_ext, candidates, spacing, friction, damping: as
        :func:`~.localize.localize` (``q``, ``tau_ext`` ``(n,)`` or ``(T, n)``).
      gain: the relative drop of the residual a second contact must bring, in ``[0, 1)``.
      floor: the single contact's residual (N·m) below which no second one is sought
        (about the estimate's noise: a second contact would fit the noise), >= 0.

    Raises:
      ValueError: what :func:`~.localize.localize` refuses; ``gain`` outside ``[0, 1)``.
    """
    q, tau = check_samples(robot, q, tau_ext, friction, damping)
    if not (np.isfinite(gain) and 0 <= gain < 1):
        raise ValueError(f"gain must be a number in [0, 1), got {gain!r}")
    if not (np.isfinite(floor) and floor >= 0):
        raise ValueError(f"floor must be a number >= 0 (N m), got {floor!r}")
    cand = candidates if candidates is not None else contact_candidates(robot, spacing)

    def build(s: Setup):
        return jax.jit(jax.vmap(lambda q_, t_, mu, dm, g, fl: _pair(s, q_, t_, mu, dm, g, fl),
                                in_axes=(0, 0, None, None, None, None)))  # fmt: skip

    fn = cached(robot, cand, "pair", build)
    a, b, pts, frc, res, r1 = (np.asarray(v) for v in fn(
        jnp.atleast_2d(q), jnp.atleast_2d(tau), friction, damping, gain, floor))  # fmt: skip
    bodies = np.stack([cand.body[a], np.where(b >= 0, cand.body[np.maximum(b, 0)], -1)], 1)
    names = np.where(bodies >= 0, body_names(robot, np.maximum(bodies, 0)), "")
    out = PairLocalization(names, bodies, pts, frc, res, r1)
    if q.ndim == 1:
        out = PairLocalization(*(v[0] for v in out))
    return out
