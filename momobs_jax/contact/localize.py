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

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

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


def _solve(model, body, point, normal, link_index, q, tau, mu, damping, n_links):
    """One sample: every candidate's force and residual, the best one, each link's best."""
    d = mjx.make_data(model).replace(qpos=q.astype(jnp.result_type(float)))
    d = mjx.com_pos(model, mjx.kinematics(model, d))
    R = d.xmat[body]  # (C, 3, 3)
    x = d.xpos[body] + jnp.einsum("cij,cj->ci", R, point)
    nu = jnp.einsum("cij,cj->ci", R, normal)
    jacp = jax.vmap(lambda p, b: mjx.jac(model, d, p, b)[0])(x, body)  # (C, n, 3)
    tau = tau.astype(jacp.dtype)
    JJ = jnp.einsum("cni,cnj->cij", jacp, jacp)
    # damping relative to J J^T's size (float32: an absolute 1e-8 is below its rounding)
    scale = jnp.trace(JJ, axis1=1, axis2=2)[:, None, None] / 3.0 + 1e-12
    A = JJ + damping * scale * jnp.eye(3, dtype=jacp.dtype)
    f = jnp.linalg.solve(A, jnp.einsum("cni,n->ci", jacp, tau)[..., None])[..., 0]
    f = jax.vmap(_cone, in_axes=(0, 0, None))(f, nu, mu)
    res = jnp.linalg.norm(jnp.einsum("cni,ci->cn", jacp, f) - tau, axis=1)
    res = jnp.where(jnp.isfinite(res), res, jnp.inf)  # (a degenerate candidate never wins)
    best = jnp.argmin(res)
    per_link = jax.ops.segment_min(res, link_index, num_segments=n_links)
    return best, x[best], f[best], res[best], per_link


@partial(jax.jit, static_argnames=("n_links",))
def _solve_samples(model, body, point, normal, link_index, q, tau, mu, damping, n_links):
    """:func:`_solve` over samples ``(T, n)``: one compiled program per robot, candidate
    count and sample count."""
    one = partial(_solve, model, body, point, normal, link_index, mu=mu, damping=damping,
                  n_links=n_links)  # fmt: skip
    return jax.vmap(one)(q, tau)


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
    cand = candidates if candidates is not None else contact_candidates(robot, spacing)
    links, link_index = np.unique(cand.body, return_inverse=True)
    model = robot.model
    args = (jnp.asarray(cand.body), jnp.asarray(cand.point), jnp.asarray(cand.normal),
            jnp.asarray(link_index))  # fmt: skip
    one = q.ndim == 1
    best, point, force, res, per_link = (np.asarray(a) for a in _solve_samples(
        model, *args, jnp.atleast_2d(q), jnp.atleast_2d(tau), friction, damping,
        n_links=len(links)))  # fmt: skip
    body = cand.body[best]
    names = np.array([mujoco.mj_id2name(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, int(b))
                      for b in body])  # fmt: skip
    out = Localization(names, body, point, force, res, per_link,
                       tuple(mujoco.mj_id2name(robot.mj_model, mujoco.mjtObj.mjOBJ_BODY, int(b))
                             for b in links))  # fmt: skip
    if one:
        out = out._replace(**{f: getattr(out, f)[0] for f in out._fields if f != "links"})
    return out
