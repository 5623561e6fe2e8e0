"""A log's observer inputs: ``robot.observer_input`` on the log's signals. Without an
accelerator on MuJoCo's C library (``sim.native.observer_inputs``: the same terms to
round-off, no XLA compilation: a minute-long log at 1 kHz takes a fraction of a second instead
of the ~25 s of compiling MJX's autodiff terms); else compiled once per robot (``jax.jit``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from momobs_jax.logs.joint_log import JointLog, check_robot_order
from momobs_jax.observers.inputs import ObserverInput


@jax.jit
def _inputs(robot, q, qd, tau) -> ObserverInput:
    return robot.observer_input(q, qd, tau)


def observer_inputs(log: JointLog, robot, tau=None) -> ObserverInput:
    """``ObserverInput(tau + qfrc_passive, C^T qd - g, M qd)`` of ``log`` (joints in the
    robot's order, velocities present) in the robot's float dtype; ``tau`` overrides the
    log's torques (same shape)."""
    check_robot_order(log, robot, "observer_inputs")
    dtype = robot.model.body_mass.dtype
    tau = log.tau if tau is None else tau
    from momobs_jax.sim import native

    if native.resolve_backend("auto", [robot]) == "mujoco":
        c = native.observer_inputs(robot, log.q, log.qd, tau)
        return ObserverInput(*(jnp.asarray(x, dtype) for x in c))
    return _inputs(
        robot, jnp.asarray(log.q, dtype), jnp.asarray(log.qd, dtype), jnp.asarray(tau, dtype)
    )
