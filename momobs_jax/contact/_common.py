"""What the contact modules share: the push cone, the per-candidate solve, the compiled
programs' cache, the input checks (private: the public names are re-exported by
:mod:`.localize` and :mod:`momobs_jax.contact`)."""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax.contact._kinematics import Chain, chain, solve_sym3
from momobs_jax.contact.candidates import Candidates
from momobs_jax.robots.robot import Robot


def _cone(f, nu, mu):
    """``f`` projected onto the cone of pushes along ``-nu`` with friction ``mu``."""
    fn = -jnp.dot(f, nu)  # the push (>= 0 inside)
    ft = f + fn * nu  # the tangential part
    s = jnp.linalg.norm(ft)
    inside = s <= mu * fn
    polar = mu * s <= -fn  # (a pull: the nearest push is none)
    a = (mu * s + fn) / (mu**2 + 1.0)
    scale = jnp.where(s > 0, mu * a / jnp.where(s > 0, s, 1.0), 0.0)
    proj = -a * nu + scale * ft
    return jnp.where(inside, f, jnp.where(polar, jnp.zeros_like(f), proj))


def candidate_forces(jacp, tau, nu, mu, damping):
    """Every candidate's force and residual at one sample: the damped least squares of
    ``J^T f = tau``, projected onto the push cone. ``jacp`` ``(C, n, 3)`` (row ``j`` dof
    ``j``), ``tau`` ``(n,)``, ``nu`` ``(C, 3)`` world outward normals; returns ``f``
    ``(C, 3)`` and ``|J^T f - tau|`` ``(C,)`` (inf where not finite)."""
    tau = tau.astype(jacp.dtype)
    JJ = jnp.einsum("cni,cnj->cij", jacp, jacp)
    # damping relative to J J^T's size (float32: an absolute 1e-8 is below its rounding)
    scale = jnp.trace(JJ, axis1=1, axis2=2)[:, None, None] / 3.0 + 1e-12
    A = JJ + damping * scale * jnp.eye(3, dtype=jacp.dtype)
    f = solve_sym3(A, jnp.einsum("cni,n->ci", jacp, tau))
    f = jax.vmap(_cone, in_axes=(0, 0, None))(f, nu, mu)
    res = jnp.linalg.norm(jnp.einsum("cni,ci->cn", jacp, f) - tau, axis=1)
    return f, jnp.where(jnp.isfinite(res), res, jnp.inf)  # (a degenerate one never wins)


class Setup(NamedTuple):
    """What the compiled programs close over for one robot and candidate set: the MJX model,
    the :class:`Chain` and the candidates (body ids, local points and normals, link index per
    candidate, ``links`` the candidate links' body ids)."""

    model: object
    chain: Chain
    body: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    link_index: np.ndarray
    links: np.ndarray


_CACHE: dict = {}


def cached(robot: Robot, cand: Candidates | None, what: str, build):
    """``build(setup)`` once per robot, candidate set (None: none) and ``what`` (a few
    kept): the model is closed over rather than passed, since flattening its 124 leaves on
    every call costs 0.4 ms, more than the localisation itself (benchmarks/localize.py)."""
    if cand is None:
        cand = Candidates(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)))
    digest = hashlib.blake2b(digest_size=16)
    for a in cand:
        digest.update(np.ascontiguousarray(a).tobytes())
    key = (id(robot), digest.hexdigest(), what)  # candidates by content: rebuilt ones hit
    if key not in _CACHE:
        if len(_CACHE) >= 16:
            _CACHE.pop(next(iter(_CACHE)))
        links, index = np.unique(cand.body, return_inverse=True)
        setup = Setup(robot.model, chain(robot), np.asarray(cand.body), np.asarray(cand.point),
                      np.asarray(cand.normal), index, links)  # fmt: skip
        _CACHE[key] = (robot, build(setup))  # (the robot kept: its id stays its own)
    return _CACHE[key][1]


def check_samples(robot: Robot, q, tau_ext, friction, damping):
    """``q``, ``tau_ext`` as float arrays, checked (:func:`localize`'s errors)."""
    q, tau = np.asarray(q, float), np.asarray(tau_ext, float)
    n = robot.nv
    if q.shape != tau.shape or q.ndim not in (1, 2) or q.shape[-1] != n:
        raise ValueError(
            f"q and tau_ext must both be ({n},) or (T, {n}) for {robot.name}; got {q.shape} "
            f"and {tau.shape}"
        )
    for name, a in (("q", q), ("tau_ext", tau)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds NaN or inf; clean the signal first")
    if not (np.isfinite(friction) and friction >= 0):
        raise ValueError(f"friction must be a number >= 0, got {friction!r}")
    if not (np.isfinite(damping) and damping > 0):
        raise ValueError(f"damping must be a number > 0, got {damping!r}")
    return q, tau


def body_names(robot: Robot, ids) -> np.ndarray:
    """The bodies' names, as a string array shaped like ``ids``."""
    ids = np.asarray(ids)
    names = [mujoco.mj_id2name(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, int(b))
             for b in ids.ravel()]  # fmt: skip
    return np.array(names, dtype=str).reshape(ids.shape)
