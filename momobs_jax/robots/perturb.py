"""Plant/model mismatch: the observer's robot with perturbed inertial parameters."""

from __future__ import annotations

import copy

import jax
import mujoco
import numpy as np

from momobs_jax.robots.robot import Robot


def perturb_inertia(robot: Robot, key: jax.Array, relative: float = 0.05) -> Robot:
    """A copy of ``robot`` whose link masses and inertias are scaled by ``1 + relative * N(0, 1)``
    (one factor per body, the same for its mass and its rotational inertia so that the
    inertia stays physical; centres of mass unchanged). Use it as the observer's model of a
    plant simulated with the nominal one. The robot keeps its ``MjSpec``: later edits
    (``with_obstacle``, ``with_torque_control``, ...) keep the error (``robots/edit.py``).

    Args:
      robot: the nominal robot.
      key: PRNG key (the same key gives the same perturbation).
      relative: standard deviation of the relative error, in [0, 0.5).
    """
    if not 0 <= relative < 0.5:
        raise ValueError(f"relative inertia error must be in [0, 0.5), got {relative!r}")
    m = copy.copy(robot.mj_model)
    factors = 1.0 + relative * np.asarray(jax.random.normal(key, (m.nbody,)), dtype=float)
    factors = np.clip(factors, 0.1, None)
    factors[0] = 1.0  # the world
    m.body_mass[:] = m.body_mass * factors
    m.body_inertia[:] = m.body_inertia * factors[:, None]
    # the quantities MuJoCo derives from the inertias at compile time (the constant inertia
    # of "simple" dofs, dof_M0, which MuJoCo C's mass matrix reads for them; subtree masses,
    # inverse weights): recomputed, or the C library would keep the nominal inertia
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return robot.with_model(m, name=f"{robot.name} (inertia +-{100 * relative:g} %)")
