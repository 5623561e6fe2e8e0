"""A log's observer inputs: ``robot.observer_input`` on the log's signals, compiled once per
robot (``jax.jit``: a 7-joint arm's 3,000 samples take milliseconds instead of the seconds an
eager ``vmap`` of MJX calls spends dispatching)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from momobs_jax.logs.joint_log import JointLog
from momobs_jax.observers.inputs import ObserverInput


@jax.jit
def _inputs(robot, q, qd, tau) -> ObserverInput:
    return robot.observer_input(q, qd, tau)


def observer_inputs(log: JointLog, robot, tau=None) -> ObserverInput:
    """``ObserverInput(tau + qfrc_passive, C^T qd - g, M qd)`` of ``log`` (joints in the
    robot's order, velocities present) in the robot's float dtype; ``tau`` overrides the
    log's torques (same shape)."""
    if log.qd is None:
        raise ValueError("the log has no velocities; derive them first (with_velocities)")
    if tuple(log.joints) != tuple(robot.joint_names):
        raise ValueError(
            f"the log's joints {list(log.joints)} are not the robot's {list(robot.joint_names)}"
            " in order; match them first (match_joints)"
        )
    dtype = robot.model.body_mass.dtype
    tau = log.tau if tau is None else tau
    return _inputs(
        robot, jnp.asarray(log.q, dtype), jnp.asarray(log.qd, dtype), jnp.asarray(tau, dtype)
    )
