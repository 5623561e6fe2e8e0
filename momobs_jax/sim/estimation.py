"""Robot-level estimation from measured signals: external torques, joint accelerations
(eq. 9), task-space wrench; the robot's dynamics on MJX or on MuJoCo's C library
(:mod:`momobs_jax.sim.native`)."""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax._checks import check_positive, is_concrete
from momobs_jax.observers.gains import Gains
from momobs_jax.observers.nonlinearities import check_eps
from momobs_jax.observers.registry import check_gains
from momobs_jax.observers.rollout import observe
from momobs_jax.observers.stability import warn_unstable
from momobs_jax.robots.robot import Robot, RobotTerms, inputs_from_terms
from momobs_jax.sim import native


class RobotEstimate(NamedTuple):
    """Estimates along a trajectory, each ``(T, n)``.

    Attributes:
      tau_ext: the observer's external-torque estimate.
      qacc: the joint-acceleration estimate of eq. (9).
      p_hat: the observer's momentum estimate.
    """

    tau_ext: jax.Array
    qacc: jax.Array
    p_hat: jax.Array


def acceleration(robot: Robot, q, qd, p_hat_dot):
    """Eq. (9), derived (the printed sign is garbled): from ``qd = M^-1 p``,

        qdd = d/dt (M^-1 p) = M^-1 (p' - M' qd),

    with ``p'`` replaced by the observer's own right-hand side ``d p^/dt`` and ``M' qd`` a
    JVP of ``M`` along ``qd``. Exact once the observer has converged (``p^ = p``,
    ``d p^/dt = p'``): it equals ``M^-1 (tau + tau_e - C qd - g)``. Single sample, ``(n,)``.
    """
    M = robot.mass_matrix(q)
    return jnp.linalg.solve(M, p_hat_dot - robot.mass_matrix_dot_qd(q, qd))


#: where :func:`estimate` evaluates the robot's dynamics
DYNAMICS = ("auto", "mjx", "mujoco")


def estimate(
    robot: Robot, gains: Gains, q, qd, tau, dt, *, smoothing=None, dynamics: str = "auto"
) -> RobotEstimate:
    """Turn measurements into estimates: ``tau^_e`` from any observer and ``qdd^`` (eq. 9).

    Args:
      robot: the observer's model of the robot.
      gains: any registered observer's gains (``FirstOrderGains``, ``SOSMLGains``, ...).
      q, qd, tau: ``(T, n)`` measured positions, velocities and motor torques.
      dt: sample period (s).
      smoothing: see :func:`momobs_jax.observe`.
      dynamics: where the robot's terms (``M``, ``C^T qd``, ``g``, passive torques, eq. 9's
        ``M' qd``) are evaluated: ``"mjx"`` (two compiled programs, cached: the robot's
        :meth:`Robot.trajectory_terms`, per robot and shapes and shared with
        :meth:`Robot.observer_input`, and the observer with eq. (9), per gain type, shapes,
        ``dt`` and ``smoothing``), ``"mujoco"`` (MuJoCo's C library, float64, no
        compilation but the observer's; eager calls only), or ``"auto"`` (default): MuJoCo
        C for an eager call where ``simulate`` would take it (a CPU, a C compiler, a model
        it supports), MJX otherwise (under ``jit``/``vmap``/``grad``, on an accelerator).
        The two agree to float32 round-off (tests/robots/test_dynamics.py).
    """
    robot.check_measurements(q, qd, tau)  # clear errors before compiling, as observe's:
    check_gains(gains, robot.nv)
    check_positive("dt", dt)
    check_eps(smoothing)
    if dynamics not in DYNAMICS:
        raise ValueError(f"dynamics must be one of {DYNAMICS}, got {dynamics!r}")
    warn_unstable(gains, dt, stacklevel=3)
    if _on_mujoco_c(robot, dynamics, q, qd, tau, *jax.tree.leaves(gains)):
        dtype = jnp.result_type(jnp.asarray(q))
        inputs = jax.tree.map(
            lambda x: jnp.asarray(x, dtype), native.observer_inputs(robot, q, qd, tau)
        )
        est = _observe(gains, inputs, float(dt), smoothing)
        qacc = native.accelerations(robot, q, qd, np.asarray(est.p_hat_dot, np.float64))
        return RobotEstimate(est.tau_ext, jnp.asarray(qacc, dtype), est.p_hat)
    terms = robot.trajectory_terms(q, qd)  # the robot's program, shared with observer_input
    return _estimate(gains, terms, jnp.asarray(qd), jnp.asarray(tau), float(dt), smoothing)


def _on_mujoco_c(robot: Robot, dynamics: str, *arrays) -> bool:
    if dynamics == "mjx":
        return False
    traced = not all(is_concrete(x) for x in arrays)
    if dynamics == "mujoco":
        if traced:
            raise ValueError("dynamics='mujoco' runs eagerly: call estimate outside "
                             "jit/vmap/grad, or use dynamics='mjx'")  # fmt: skip
        native.check_native(robot, "observer")
        return True
    return not traced and native.resolve_backend("auto", [robot]) == "mujoco"


@partial(jax.jit, static_argnums=(2, 3))
def _observe(gains: Gains, inputs, dt, smoothing):
    return observe(gains, inputs, dt, smoothing=smoothing)


@partial(jax.jit, static_argnums=(4, 5))
def _estimate(gains: Gains, terms: RobotTerms, qd, tau, dt, smoothing) -> RobotEstimate:
    est = observe(gains, inputs_from_terms(terms, qd, tau), dt, smoothing=smoothing)
    qacc = jnp.linalg.solve(terms.M, (est.p_hat_dot - terms.mass_matrix_dot_qd)[..., None])
    return RobotEstimate(est.tau_ext, qacc[..., 0], est.p_hat)


def damped_wrench(J, tau, damping: float, xp=jnp):
    """``w = (J J^T + damping^2 I)^-1 J tau``, damped least squares on ``tau = J^T w``, at one
    sample (``J`` ``(6, n)``, ``tau`` ``(n,)``): :func:`wrench`'s step, with numpy
    (``xp=np``) where a loop calls it per sample (the ROS 2 node)."""
    A = J @ J.T + damping**2 * xp.eye(6, dtype=J.dtype)
    return xp.linalg.solve(A, J @ tau)


def wrench(
    robot: Robot,
    q,
    tau_ext,
    *,
    body: str | None = None,
    site: str | None = None,
    damping: float = 1e-3,
):
    """Task-space wrench ``[f; m]`` (world frame) at a body's centre of mass or a site's
    origin, from joint torques: damped least squares on ``tau = J^T w``,

        w = (J J^T + damping^2 I)^-1 J tau.

    Args:
      robot: the robot.
      q: ``(T, n)`` positions; tau_ext: ``(T, n)`` estimated external torques.
      body, site: where the wrench acts (exactly one).
      damping: the damping factor (N·m scale); small values trust ``J`` near singularities.

    Returns:
      ``(T, 6)`` force (N) and torque (N·m).
    """
    if (body is None) == (site is None):
        raise ValueError("give exactly one of body= or site= for the wrench's point")

    def jac(q_):
        if body is not None:
            return robot.jacobian(q_, robot.body_id(body))
        return robot.site_jacobian(q_, robot.site_id(site))[0]

    def one(q_, t_):
        return damped_wrench(jac(q_), t_, damping)

    return jax.jit(jax.vmap(one))(jnp.asarray(q), jnp.asarray(tau_ext))
