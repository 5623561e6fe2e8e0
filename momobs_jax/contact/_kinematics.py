"""Point Jacobians of many candidate points at once, from one forward-kinematics pass.

MJX's ``mjx.jac`` walks a body's chain per call: ``vmap``ped over ``C`` candidate points it
repeats the walk ``C`` times. For hinge and slide joints the translational Jacobian of a
world point ``x`` on body ``b`` is, column by column (dof ``j``, world axis ``a_j``, anchor
``p_j`` from the kinematics),

    J_b(x)[:, j] = mask[b, j] * (a_j x (x - p_j))   (hinge),   mask[b, j] * a_j   (slide),

with ``mask[b, j]`` true when dof ``j`` moves body ``b`` (a static ancestor mask, numpy,
once per robot). That is ``C`` cross products per dof and no chain walk (the speed idea of
issue 32: benchmarks/localize.py measures both).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._mjx import mjx
from momobs_jax.robots.robot import Robot


class Chain(NamedTuple):
    """Static facts of a robot's joint tree: ``mask`` ``(nbody, nv)`` whether dof ``j``
    moves body ``b``; ``joint`` ``(nv,)`` each dof's joint; ``slide`` ``(nv,)`` whether that
    joint slides (else it is a hinge)."""

    mask: np.ndarray
    joint: np.ndarray
    slide: np.ndarray


def chain(robot: Robot) -> Chain:
    """The robot's :class:`Chain`.

    Raises:
      ValueError: a ball or free joint (the mask form holds for hinges and slides only).
    """
    m = robot.mj_model
    kinds = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    bad = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(m.njnt)
           if int(m.jnt_type[j]) not in kinds]  # fmt: skip
    if bad:
        raise ValueError(f"{robot.name}: contact localisation takes hinge and slide joints "
                         f"only; {bad} are ball or free joints")  # fmt: skip
    mask = np.zeros((m.nbody, m.nv), bool)
    for b in range(1, m.nbody):
        a = b
        while a > 0:
            mask[b, m.dof_bodyid == a] = True
            a = int(m.body_parentid[a])
    joint = np.asarray(m.dof_jntid, int)
    slide = np.asarray(m.jnt_type[joint] == int(mujoco.mjtJoint.mjJNT_SLIDE))
    return Chain(mask, joint, slide)


def kinematics(model, q):
    """MJX forward kinematics at ``q`` ``(n,)``: the data with ``xpos``, ``xmat``,
    ``xanchor``, ``xaxis``."""
    d = mjx.make_data(model).replace(qpos=q.astype(jnp.result_type(float)))
    return mjx.kinematics(model, d)


def point_jacobians(ch: Chain, d, body, x):
    """``(C, n, 3)`` translational Jacobians (transposed: row ``j`` is dof ``j``'s column) of
    world points ``x`` ``(C, 3)`` fixed on bodies ``body`` ``(C,)``, at the kinematics ``d``.

    ``mjx.jac(model, d, x[c], body[c])[0]`` for each ``c`` (tested against MuJoCo C's
    ``mj_jac``)."""
    axis = d.xaxis[ch.joint]  # (n, 3)
    anchor = d.xanchor[ch.joint]
    hinge = jnp.cross(axis[None], x[:, None, :] - anchor[None])  # (C, n, 3)
    col = jnp.where(jnp.asarray(ch.slide)[None, :, None], axis[None], hinge)
    return jnp.where(jnp.asarray(ch.mask)[body][..., None], col, 0.0)


def solve_sym3(A, b):
    """``A^-1 b`` for symmetric positive definite ``(..., 3, 3)`` ``A`` and ``(..., 3)``
    ``b`` by the adjugate (elementwise, far faster than a batched LAPACK call on 3 x 3)."""
    a, bb, c = A[..., 0, 0], A[..., 1, 1], A[..., 2, 2]
    d, e, f = A[..., 0, 1], A[..., 1, 2], A[..., 0, 2]
    c00, c11, c22 = bb * c - e * e, a * c - f * f, a * bb - d * d
    c01, c12, c02 = f * e - d * c, d * f - a * e, d * e - bb * f
    det = a * c00 + d * c01 + f * c02
    x0 = c00 * b[..., 0] + c01 * b[..., 1] + c02 * b[..., 2]
    x1 = c01 * b[..., 0] + c11 * b[..., 1] + c12 * b[..., 2]
    x2 = c02 * b[..., 0] + c12 * b[..., 1] + c22 * b[..., 2]
    return jnp.stack([x0, x1, x2], axis=-1) / det[..., None]
