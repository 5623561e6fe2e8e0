"""Isolation and localisation of one contact from the estimated external torques, per sample,
batched and jit-compiled on MJX.

A contact force ``f`` (N, world frame, applied to the robot) at a point ``x`` of link ``b``
gives the joint torques ``tau_e = J_b(x)^T f`` (``J_b`` the point's translational Jacobian,
``(3, n)``: only the joints between the base and ``b`` see it). For every candidate point
(:func:`momobs_jax.contact.candidates.contact_candidates`: the links' surfaces, outward
normals ``nu``) the force is the least-squares solution of ``J^T f = tau_e`` (damped:
``(J J^T + damping tr(J J^T)/3 I) f = J tau_e``), then moved into the friction cone of a
push (``-f . nu >= 0`` and ``|f_t| <= mu (-f . nu)``, the Euclidean projection onto the cone;
a pull is no contact: ``f = 0``), and its residual is ``|J^T f - tau_e|`` (N·m). The
candidate with the least residual gives the link (isolation), the point and the force; a
link's residual is its best candidate's. Everything is ``vmap``ped over candidates and
samples and ``jit``ted.

Where it cannot work: a link whose chain has fewer than 5 joints gives fewer equations than
the 5 unknowns of a surface point and a force (many candidates explain ``tau_e`` exactly; the
least residual then picks one of them, and the motion over time must supply the missing
equations: a filter over samples, not here yet); a force along the line through the joint
axes produces no torque at all.
"""

from __future__ import annotations

import hashlib
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._mjx import mjx
from momobs_jax.contact._kinematics import Chain, chain, kinematics, point_jacobians, solve_sym3
from momobs_jax.contact.candidates import Candidates, contact_candidates
from momobs_jax.robots.robot import Robot


class Localization(NamedTuple):
    """Per sample (leading axes of ``q``): ``link`` the contact link's name, ``body`` its id,
    ``point`` ``(..., 3)`` world (m), ``force`` ``(..., 3)`` on the robot, world (N),
    ``residual`` ``|J^T f - tau_e|`` (N·m), ``link_residual`` ``(..., L)`` each candidate
    link's best residual (``links`` names them)."""

    link: np.ndarray
    body: np.ndarray
    point: np.ndarray
    force: np.ndarray
    residual: np.ndarray
    link_residual: np.ndarray
    links: tuple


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


def _solve(model, ch, body, point, normal, link_index, q, tau, mu, damping, n_links,
           jacobian="mask"):  # fmt: skip
    """One sample: every candidate's force and residual, the best one, each link's best.
    ``jacobian="mask"``: :func:`point_jacobians` (the default); ``"mjx"``: ``mjx.jac`` per
    candidate (the baseline of benchmarks/localize.py)."""
    d = kinematics(model, q)
    R = d.xmat[body]  # (C, 3, 3)
    x = d.xpos[body] + jnp.einsum("cij,cj->ci", R, point)
    nu = jnp.einsum("cij,cj->ci", R, normal)
    if jacobian == "mjx":
        d = mjx.com_pos(model, d)
        jacp = jax.vmap(lambda p, b: mjx.jac(model, d, p, b)[0])(x, body)  # (C, n, 3)
    else:
        jacp = point_jacobians(ch, d, body, x)
    f, res = candidate_forces(jacp, tau, nu, mu, damping)
    best = jnp.argmin(res)
    per_link = jax.ops.segment_min(res, link_index, num_segments=n_links)
    return best, x[best], f[best], res[best], per_link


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


def samples_program(robot: Robot, cand: Candidates, jacobian: str = "mask"):
    """The jitted :func:`_solve` over samples: ``fn(q (T, n), tau (T, n), mu, damping) ->
    (best, point, force, residual, per_link)``, one compile per sample count."""

    def build(s: Setup):
        one = partial(_solve, s.model, s.chain, s.body, s.point, s.normal, s.link_index,
                      n_links=len(s.links), jacobian=jacobian)  # fmt: skip
        return jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)))

    return cached(robot, cand, "samples-" + jacobian, build)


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


def localize(robot: Robot, q, tau_ext, *, candidates: Candidates | None = None,
             spacing: float = 0.01, friction: float = 0.5,
             damping: float = 1e-6) -> Localization:  # fmt: skip
    """The contact link, point and force that best explain ``tau_ext`` at each sample.

    Args:
      robot: the robot (its MJX model; the observer's).
      q: ``(n,)`` or ``(T, n)`` joint positions.
      tau_ext: the same shape: estimated external torques (N·m).
      candidates: the candidate points (default :func:`contact_candidates` at ``spacing``).
      friction: the friction coefficient of the cone the force is kept in (>= 0).
      damping: the least squares' damping, relative to ``trace(J J^T) / 3``, > 0.

    Raises:
      ValueError: shapes that are not ``(n,)``/``(T, n)`` alike, NaN/inf, or a negative
        friction or non-positive damping.
    """
    q, tau = check_samples(robot, q, tau_ext, friction, damping)
    cand = candidates if candidates is not None else contact_candidates(robot, spacing)
    links = np.unique(cand.body)
    one = q.ndim == 1
    fn = samples_program(robot, cand)
    best, point, force, res, per_link = (
        np.asarray(a) for a in fn(jnp.atleast_2d(q), jnp.atleast_2d(tau), friction, damping)
    )
    body = cand.body[best]
    out = Localization(body_names(robot, body), body, point, force, res, per_link,
                       tuple(body_names(robot, links)))  # fmt: skip
    if one:
        out = out._replace(**{f: getattr(out, f)[0] for f in out._fields if f != "links"})
    return out
