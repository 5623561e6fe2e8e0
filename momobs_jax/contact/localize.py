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
equations: :mod:`.filter`, or ``localize(..., filter=FilterParams(...))``); a force along
the line through the joint axes produces no torque at all. docs/contact.md says where it
works, measured.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax._mjx import mjx
from momobs_jax.contact._common import (
    Setup,
    body_names,
    cached,
    candidate_forces,
    check_samples,
)
from momobs_jax.contact._kinematics import kinematics, point_jacobians
from momobs_jax.contact.candidates import Candidates, contact_candidates
from momobs_jax.contact.filter import FilterParams, track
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


#: candidates x samples solved at once: more samples are taken in chunks (``lax.map``), so
#: that the ``(samples, C, n, 3)`` Jacobians stay near 90 MB (float32) whatever ``T``
CHUNK_ELEMENTS = 2**20


def samples_program(robot: Robot, cand: Candidates, jacobian: str = "mask"):
    """The jitted :func:`_solve` over samples: ``fn(q (T, n), tau (T, n), mu, damping) ->
    (best, point, force, residual, per_link)``, one compile per sample count; in chunks of
    ``CHUNK_ELEMENTS // C`` samples."""

    def build(s: Setup):
        one = partial(_solve, s.model, s.chain, s.body, s.point, s.normal, s.link_index,
                      n_links=len(s.links), jacobian=jacobian)  # fmt: skip
        many = jax.vmap(one, in_axes=(0, 0, None, None))
        chunk = max(1, CHUNK_ELEMENTS // len(s.body))

        def fn(q, tau, mu, damping):
            T = q.shape[0]
            if T <= chunk:
                return many(q, tau, mu, damping)
            k = -(-T // chunk)
            pad = ((0, k * chunk - T), (0, 0))
            qc = jnp.pad(q, pad, mode="edge").reshape(k, chunk, -1)
            tc = jnp.pad(tau, pad, mode="edge").reshape(k, chunk, -1)
            out = jax.lax.map(lambda x: many(x[0], x[1], mu, damping), (qc, tc))
            return jax.tree.map(lambda a: a.reshape((k * chunk,) + a.shape[2:])[:T], out)

        return jax.jit(fn)

    return cached(robot, cand, "samples-" + jacobian, build)


def localize(robot: Robot, q, tau_ext, *, candidates: Candidates | None = None,
             spacing: float = 0.01, friction: float = 0.5, damping: float = 1e-6,
             filter: FilterParams | None = None, key=None,
             particles: int = 256) -> Localization:  # fmt: skip
    """The contact link, point and force that best explain ``tau_ext`` at each sample.

    Args:
      robot: the robot (its MJX model; the observer's).
      q: ``(n,)`` or ``(T, n)`` joint positions.
      tau_ext: the same shape: estimated external torques (N·m).
      candidates: the candidate points (default :func:`contact_candidates` at ``spacing``).
      friction: the friction coefficient of the cone the force is kept in (>= 0).
      damping: the least squares' damping, relative to ``trace(J J^T) / 3``, > 0.
      filter: None (default): each sample alone. :class:`~.filter.FilterParams`: ``q``,
        ``tau_ext`` ``(T, n)`` are one trajectory over a contact, filtered over time
        (:func:`~.filter.track`, its ``friction`` and ``damping`` used; ``key``,
        ``particles`` passed on); ``link_residual`` is then NaN (the filter keeps none).

    Raises:
      ValueError: shapes that are not ``(n,)``/``(T, n)`` alike, NaN/inf, or a negative
        friction or non-positive damping.
    """
    q, tau = check_samples(robot, q, tau_ext, friction, damping)
    cand = candidates if candidates is not None else contact_candidates(robot, spacing)
    if filter is not None:
        if q.ndim != 2:
            raise ValueError(f"filter= takes one trajectory q, tau_ext (T, {robot.nv}); got "
                             f"{q.shape}")  # fmt: skip
        tr = track(robot, q, tau, filter, key=key, particles=particles, candidates=cand)
        links = np.unique(cand.body)
        return Localization(tr.link, tr.body, tr.point, tr.force, tr.residual,
                            np.full((q.shape[0], len(links)), np.nan),
                            tuple(map(str, body_names(robot, links))))  # fmt: skip
    links = np.unique(cand.body)
    one = q.ndim == 1
    fn = samples_program(robot, cand)
    best, point, force, res, per_link = (
        np.asarray(a) for a in fn(jnp.atleast_2d(q), jnp.atleast_2d(tau), friction, damping)
    )
    body = cand.body[best]
    out = Localization(body_names(robot, body), body, point, force, res, per_link,
                       tuple(map(str, body_names(robot, links))))  # fmt: skip
    if one:
        out = out._replace(**{f: getattr(out, f)[0] for f in out._fields if f != "links"})
    return out
