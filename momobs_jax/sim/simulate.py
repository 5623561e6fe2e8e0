"""Closed-loop MJX simulation with external forces, measurement noise and exact ground truth.

The plant is stepped by MJX with the model's integrator at the observer's rate (one MJX
step per sample; ``arm7`` uses plain explicit Euler with implicit damping off, so the
discrete momentum balance closes, docs/dynamics.md). Per sample ``k``:

1. measure: ``q_mes = q`` quantised to the encoder resolution, ``qd_mes = qd + eps``
   (``eps ~ N(0, P)``, ``P`` the velocity-noise power per sample, docs/dynamics.md, noise);
2. control (on the measurements): ``tau = Kp (q_ref - q_mes) + Kd (qd_ref - qd_mes) + g(q_mes)``;
   the observer sees ``tau_mes = tau + N(0, torque_std^2)``;
3. apply: ``qfrc_applied = tau + tau_joint + tau_friction`` (``tau_friction = -b qd - c
   tanh(qd / v_c)``, unmodelled), the wrench on a body through ``xfrc_applied``;
4. ``mjx.forward``, record, then ``mjx.euler`` (or the model's integrator).

Ground truth (docs/dynamics.md): ``tau_ext = qfrc_constraint + J^T w + tau_joint +
tau_friction``, i.e. everything the rigid-body model (with its passive forces) does not
explain, acting over ``[t_k, t_k+1)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._checks import check_finite, check_float_dtype
from momobs_jax._mjx import mjx
from momobs_jax.robots.robot import Robot


class Controller(NamedTuple):
    """Joint PD gains around the reference, plus gravity compensation (N·m/rad, N·m·s/rad)."""

    kp: jax.Array
    kd: jax.Array


class Reference(NamedTuple):
    """The motion to follow: ``(T, n)`` joint positions and velocities."""

    q: jax.Array
    qd: jax.Array


class Disturbance(NamedTuple):
    """External forces over time.

    Attributes:
      joint_torque: ``(T, n)`` torque injected directly at the joints (N·m / N).
      wrench: ``(T, 6)`` force (N) and torque (N·m) in the world frame, applied at the
        centre of mass of the simulation's ``wrench_body`` through ``xfrc_applied``.
    """

    joint_torque: jax.Array
    wrench: jax.Array


class Noise(NamedTuple):
    """Measurement models (each 0 = off).

    Attributes:
      velocity_power: variance of the white velocity noise per sample, (rad/s)^2 (the
        paper: 50e-9 at 1 kHz).
      encoder_resolution: quantisation step of ``q`` (rad), e.g. ``2 pi / 2**19``.
      torque_std: standard deviation of the torque-measurement noise (N·m).
    """

    velocity_power: float | jax.Array = 0.0
    encoder_resolution: float | jax.Array = 0.0
    torque_std: float | jax.Array = 0.0


NO_NOISE = Noise()
PAPER_NOISE = Noise(velocity_power=50e-9)


class Friction(NamedTuple):
    """Unmodelled joint friction in the plant: ``-viscous qd - coulomb tanh(qd / v_c)``."""

    viscous: float | jax.Array = 0.0
    coulomb: float | jax.Array = 0.0
    v_c: float = 1e-2


NO_FRICTION = Friction()


class Trajectory(NamedTuple):
    """A simulated run; every field ``(T, n)`` unless stated. Sample ``k`` is the state at
    ``t_k`` and the forces acting over ``[t_k, t_k+1)``."""

    t: jax.Array  # (T,) s
    q: jax.Array  # true positions
    qd: jax.Array  # true velocities
    q_mes: jax.Array  # measured (quantised) positions
    qd_mes: jax.Array  # measured (noisy) velocities
    tau: jax.Array  # motor torque applied to the plant
    tau_mes: jax.Array  # motor torque as measured
    qacc: jax.Array  # true acceleration of the step from t_k
    tau_ext: jax.Array  # ground truth external torque (the sum of the four below)
    tau_contact: jax.Array  # qfrc_constraint: contacts, joint limits, friction loss
    tau_wrench: jax.Array  # J^T w of xfrc_applied
    tau_joint: jax.Array  # injected joint torque
    tau_friction: jax.Array  # unmodelled friction


def hold_reference(q0, n_samples: int) -> Reference:
    """Stay at ``q0``."""
    q0 = jnp.asarray(q0)
    return Reference(
        jnp.broadcast_to(q0, (n_samples, q0.shape[0])), jnp.zeros((n_samples, q0.shape[0]))
    )


def sinusoid_reference(q0, amplitude, freq, n_samples: int, dt: float) -> Reference:
    """``q0 + amplitude (1 - cos(2 pi freq t))``: starts at rest at ``q0``, smooth."""
    t = jnp.arange(n_samples)[:, None] * dt
    q0, amplitude, w = jnp.asarray(q0), jnp.asarray(amplitude), 2 * jnp.pi * jnp.asarray(freq)
    shape = (n_samples, q0.shape[0])
    q = jnp.broadcast_to(q0 + amplitude * (1 - jnp.cos(w * t)), shape)
    return Reference(q, jnp.broadcast_to(amplitude * w * jnp.sin(w * t), shape))


def smooth_move_reference(q0, q1, t_move: float, n_samples: int, dt: float) -> Reference:
    """A minimum-jerk move from ``q0`` to ``q1`` over ``t_move`` seconds, then hold ``q1``."""
    t = jnp.arange(n_samples)[:, None] * dt
    s = jnp.clip(t / t_move, 0.0, 1.0)
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / t_move
    q0, q1 = jnp.asarray(q0), jnp.asarray(q1)
    return Reference(q0 + (q1 - q0) * shape, (q1 - q0) * dshape)


def no_disturbance(n_samples: int, nv: int) -> Disturbance:
    return Disturbance(jnp.zeros((n_samples, nv)), jnp.zeros((n_samples, 6)))


def default_controller(robot: Robot, bandwidth: float = 5.0) -> Controller:
    """PD gains scaled by each joint's inertia at the model's default pose: a critically
    damped joint loop of ``bandwidth`` Hz (compliant enough for sustained contacts)."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    if m.nkey:
        mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    inertia = jnp.asarray(np.diag(full))
    w = 2 * np.pi * bandwidth
    return Controller(kp=inertia * w**2, kd=2 * inertia * w)


def simulate(
    plant: Robot,
    reference: Reference,
    disturbance: Disturbance,
    key: jax.Array,
    *,
    controller: Controller | None = None,
    noise: Noise = NO_NOISE,
    friction: Friction = NO_FRICTION,
    wrench_body: str | None = None,
) -> Trajectory:
    """Simulate the plant following ``reference`` under ``disturbance``; see the module doc.

    Pure in its array arguments: ``jax.vmap`` over ``disturbance``, ``key``, ``noise``,
    ``friction`` or ``reference`` runs many scenarios and seeds at once (one compile).

    Args:
      plant: the simulated robot (e.g. ``with_obstacle(load_robot("arm7"), ...)``); its
        ``opt.timestep`` is the sample period.
      reference: ``(T, n)`` positions and velocities to follow; ``q[0]``, ``qd[0]`` is the
        initial state.
      disturbance: external joint torques ``(T, n)`` and a wrench ``(T, 6)``.
      key: PRNG key of the measurement noise.
      controller: PD gains; :func:`default_controller` if None.
      noise, friction: measurement models and unmodelled plant friction.
      wrench_body: body that ``disturbance.wrench`` acts on (default: the last body).

    Returns:
      a :class:`Trajectory`.
    """
    nv = plant.nv
    for name, x in (("reference.q", reference.q), ("reference.qd", reference.qd),
                    ("disturbance.joint_torque", disturbance.joint_torque),
                    ("disturbance.wrench", disturbance.wrench)):  # fmt: skip
        check_float_dtype(name, x)
    n_samples = reference.q.shape[0] if reference.q.ndim else 0
    if n_samples < 1:
        raise ValueError(
            f"reference.q must be (T, {nv}) with T >= 1 samples, got {reference.q.shape}"
        )
    for name, x, shape in (
        ("reference.q", reference.q, (n_samples, nv)),
        ("reference.qd", reference.qd, (n_samples, nv)),
        ("disturbance.joint_torque", disturbance.joint_torque, (n_samples, nv)),
        ("disturbance.wrench", disturbance.wrench, (n_samples, 6)),
    ):
        if jnp.shape(x) != shape:
            raise ValueError(f"{name} must have shape {shape} (T, ...), got {jnp.shape(x)}")
        check_finite(name, x)
    if plant.mj_model.opt.integrator not in (
        mujoco.mjtIntegrator.mjINT_EULER,
        mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    ):
        raise ValueError(
            f"{plant.name}: integrator {mujoco.mjtIntegrator(plant.mj_model.opt.integrator).name} "
            "is not supported by this simulator; use Euler (eulerdamp disabled) or implicitfast"
        )
    body = plant.mj_model.nbody - 1 if wrench_body is None else plant.body_id(wrench_body)
    controller = default_controller(plant) if controller is None else controller
    return _simulate(plant, reference, disturbance, key, controller, noise, friction, body)


def _simulate_impl(plant, reference, disturbance, key, controller, noise, friction, body):
    m = plant.model
    dtype = jnp.result_type(m.body_mass)
    d0 = mjx.make_data(m)
    d0 = d0.replace(qpos=reference.q[0].astype(dtype), qvel=reference.qd[0].astype(dtype))
    nv = plant.nv

    def step(carry, xs):
        d, key = carry
        q_ref, qd_ref, tau_joint, wrench = xs
        key, k_v, k_t = jax.random.split(key, 3)
        q, qd = d.qpos, d.qvel
        res = jnp.asarray(noise.encoder_resolution, dtype)
        safe_res = jnp.where(res > 0, res, 1.0)
        q_mes = jnp.where(res > 0, jnp.round(q / safe_res) * safe_res, q)
        sigma_v = jnp.sqrt(jnp.asarray(noise.velocity_power, dtype))
        qd_mes = qd + sigma_v * jax.random.normal(k_v, (nv,), dtype)
        tau = (
            controller.kp * (q_ref - q_mes)
            + controller.kd * (qd_ref - qd_mes)
            + plant.gravity(q_mes)
        ).astype(dtype)
        tau_mes = tau + jnp.asarray(noise.torque_std, dtype) * jax.random.normal(k_t, (nv,), dtype)
        tau_fric = -(friction.viscous * qd + friction.coulomb * jnp.tanh(qd / friction.v_c))
        tau_fric = jnp.broadcast_to(tau_fric, (nv,)).astype(dtype)
        d = d.replace(
            qfrc_applied=tau + tau_joint.astype(dtype) + tau_fric,
            xfrc_applied=jnp.zeros((m.nbody, 6), dtype).at[body].set(wrench.astype(dtype)),
        )
        d = mjx.forward(m, d)
        tau_wrench = mjx.xfrc_accumulate(m, d)
        tau_contact = d.qfrc_constraint
        tau_ext = tau_contact + tau_wrench + tau_joint.astype(dtype) + tau_fric
        out = (
            q,
            qd,
            q_mes,
            qd_mes,
            tau,
            tau_mes,
            d.qacc,
            tau_ext,
            tau_contact,
            tau_wrench,
            tau_joint.astype(dtype),
            tau_fric,
        )
        if m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
            d = mjx.euler(m, d)
        else:
            d = mjx.implicit(m, d)
        return (d, key), out

    xs = (reference.q, reference.qd, disturbance.joint_torque, disturbance.wrench)
    _, outs = jax.lax.scan(step, (d0, key), xs)
    t = jnp.arange(reference.q.shape[0], dtype=dtype) * m.opt.timestep
    return Trajectory(t, *outs)


_simulate = jax.jit(_simulate_impl, static_argnames=("body",))
