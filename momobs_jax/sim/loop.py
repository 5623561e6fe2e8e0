"""Closed-loop MJX simulation with external forces, measurement noise and exact ground truth.

The plant is stepped by MJX with the model's integrator at the observer's rate (one MJX
step per sample; ``arm7`` uses plain explicit Euler with implicit damping off, so the
discrete momentum balance closes, docs/dynamics.md). Per sample ``k``:

1. measure: ``q_mes = q`` quantised to the encoder resolution, ``qd_mes = qd + eps``
   (``eps ~ N(0, P)``, ``P`` the velocity-noise power per sample, docs/dynamics.md, noise);
2. control (on the measurements): the library's ``tau_c = Kp (q_ref - q_mes) + Kd (qd_ref -
   qd_mes) + g(q_mes)``. A joint driven by one of the model's own actuators gets it through
   the actuator: its set-point (``ctrl``) is chosen so that at the reference state it applies
   ``g(q_mes)`` plus the PD terms it lacks (a position servo its stiffness, a motor both), and
   its own gains act on the rest (``robots/actuators.py``); other joints get ``tau_c``
   through ``qfrc_applied``;
3. apply: ``qfrc_applied += tau_joint + tau_friction`` (``tau_friction = -b qd - c tanh(qd /
   v_c)``, unmodelled), the wrench on a body through ``xfrc_applied``;
4. ``mjx.forward``, record, then the model's integrator (``Euler`` or ``implicitfast``).

The recorded motor torque ``tau`` is what the actuators (``qfrc_actuator``) and the library
controller applied, plus, for an implicit integrator, the implicit part of the velocity
forces (``tau_implicit = M a - f``, ``a`` the acceleration the step used): the observer then
sees exactly the forces the step integrated. The observer sees ``tau_mes = tau + N(0,
torque_std^2)``.

Ground truth (docs/dynamics.md, :class:`GroundTruth`): ``tau_ext = contacts + joint limits +
equality constraints + J^T w + tau_joint + tau_friction``; friction loss (a constraint in
MuJoCo) is reported apart and by default *not* counted as external (``friction_loss=``).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._checks import check_finite, check_float_dtype
from momobs_jax._mjx import mjx
from momobs_jax.robots.actuators import Servos, servos, set_points
from momobs_jax.robots.robot import Robot

FRICTION_LOSS = ("apart", "known", "external")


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


class GroundTruth(NamedTuple):
    """The joint torques the rigid-body model does not explain, by origin; each ``(T, n)``.

    ``contact``, ``limit``, ``friction_loss`` and ``equality`` split MuJoCo's
    ``qfrc_constraint`` by constraint row (their sum is ``qfrc_constraint``).
    """

    contact: jax.Array  # contacts (with obstacles, self-collisions)
    limit: jax.Array  # joint and tendon limits
    friction_loss: jax.Array  # joint and tendon frictionloss (a constraint in MuJoCo)
    equality: jax.Array  # equality constraints (e.g. coupled fingers)
    wrench: jax.Array  # J^T w of xfrc_applied
    joint: jax.Array  # injected joint torque
    friction: jax.Array  # the plant's unmodelled Friction (viscous + Coulomb)


class Trajectory(NamedTuple):
    """A simulated run; every field ``(T, n)`` unless stated. Sample ``k`` is the state at
    ``t_k`` and the forces acting over ``[t_k, t_k+1)``."""

    t: jax.Array  # (T,) s
    q: jax.Array  # true positions
    qd: jax.Array  # true velocities
    q_mes: jax.Array  # measured (quantised) positions
    qd_mes: jax.Array  # measured (noisy) velocities
    tau: jax.Array  # motor torque the step integrated (actuators + controller + tau_implicit)
    tau_mes: jax.Array  # motor torque as measured
    qacc: jax.Array  # true acceleration of the step from t_k (the one the integrator used)
    tau_ext: jax.Array  # ground truth external torque: what the observer should estimate
    tau_contact: jax.Array  # qfrc_constraint: contacts, limits, friction loss, equalities
    tau_wrench: jax.Array  # J^T w of xfrc_applied (= truth.wrench)
    tau_joint: jax.Array  # injected joint torque (= truth.joint)
    tau_friction: jax.Array  # unmodelled friction (= truth.friction)
    tau_implicit: jax.Array  # implicit integrator's velocity-force correction (in tau)
    ctrl: jax.Array  # (T, nu) the actuators' controls (servo set-points)
    truth: GroundTruth  # tau_ext by origin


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


def _pose(m: mujoco.MjModel) -> mujoco.MjData:
    d = mujoco.MjData(m)
    if m.nkey:
        mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    return d


def _servos(plant: Robot) -> Servos | None:
    return servos(plant.mj_model, plant.name) if plant.mj_model.nu else None


def loop_radius(plant: Robot, controller: Controller) -> float:
    """Spectral radius of the closed loop, linearised at the model's default pose (keyframe
    0, else ``qpos0``), one step of the model's integrator at its timestep: < 1 is stable.

    The loop is ``M e'' = -K e - C e'`` with ``K`` the library's ``kp`` on joints without a
    position servo plus the servos' stiffness, and ``C`` the library's ``kd`` (on joints
    without velocity feedback), the servos' damping and the joint damping. Euler is
    semi-implicit (``v+ = v + h a``, ``e+ = e + h v+``); its implicit damping (``eulerdamp``)
    and ``implicitfast`` (damping and servo damping) solve ``(M + h C_implicit) a = f``.
    Gravity's stiffness and contacts are not in it.
    """
    m = plant.mj_model
    nv, h = m.nv, float(m.opt.timestep)
    full = np.zeros((nv, nv))
    mujoco.mj_fullM(m, _pose(m), full)
    sv = _servos(plant)
    kp_s = sv.kp if sv is not None else np.zeros(nv)
    kv_s = sv.kv if sv is not None else np.zeros(nv)
    kp_lib = np.where(kp_s != 0, 0.0, np.broadcast_to(np.asarray(controller.kp, float), (nv,)))
    kd_lib = np.where(kv_s != 0, 0.0, np.broadcast_to(np.asarray(controller.kd, float), (nv,)))
    damping = np.asarray(m.dof_damping, float)
    implicit_fast = m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    eulerdamp = not int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    c_imp = damping * (implicit_fast or eulerdamp) + kv_s * implicit_fast
    K = np.diag(kp_lib + kp_s)
    C = np.diag(kd_lib + kv_s + damping)
    X = np.linalg.inv(full + h * np.diag(c_imp))
    eye = np.eye(nv)
    A = np.block([[eye - h * h * X @ K, h * (eye - h * X @ C)], [-h * X @ K, eye - h * X @ C]])
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _pd(robot: Robot, bandwidth: float) -> Controller:
    m = robot.mj_model
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, _pose(m), full)
    inertia = jnp.asarray(np.diag(full))
    w = 2 * np.pi * bandwidth
    return Controller(kp=inertia * w**2, kd=2 * inertia * w)


def default_controller(robot: Robot, bandwidth: float = 5.0) -> Controller:
    """PD gains scaled by each joint's inertia at the model's default pose: a critically
    damped joint loop of ``bandwidth`` Hz (compliant enough for sustained contacts).

    The loop's stability at the model's timestep is checked (:func:`loop_radius`, with the
    model's own servos and damping): if it is unstable, a ``UserWarning`` says so and the
    largest stable bandwidth among ``bandwidth / 2**k`` is used; if even a vanishing
    bandwidth is unstable (the model's servos are too stiff for its integrator at its
    timestep), the warning says what to change.
    """
    if not (np.isfinite(bandwidth) and bandwidth > 0):
        raise ValueError(f"bandwidth must be a finite number of Hz > 0, got {bandwidth!r}")
    ctrl = _pd(robot, bandwidth)
    rho = loop_radius(robot, ctrl)
    if rho < 1.0:
        return ctrl
    for k in range(1, 21):
        bw = bandwidth / 2**k
        trial = _pd(robot, bw)
        if loop_radius(robot, trial) < 1.0:
            warnings.warn(
                f"{robot.name}: a {bandwidth:g} Hz joint PD is unstable at the model's "
                f"timestep {robot.dt:g} s (loop spectral radius {rho:.3g} >= 1); using "
                f"{bw:.3g} Hz. A smaller timestep (momobs_jax.robots.edit.with_options) keeps "
                "the bandwidth",
                UserWarning,
                stacklevel=2,
            )
            return trial
    rho0 = loop_radius(robot, _pd(robot, bandwidth / 2**20))
    warnings.warn(
        f"{robot.name}: the closed loop is unstable at the model's timestep {robot.dt:g} s "
        f"whatever the PD bandwidth (spectral radius {rho0:.3g} with a vanishing PD): the "
        "model's own servo gains or joint damping are too stiff for its integrator. Use "
        "with_options(robot, integrator='implicitfast') or a smaller timestep, or "
        "load_robot(..., actuation='torque')",
        UserWarning,
        stacklevel=2,
    )
    return ctrl


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def check_run(
    plant: Robot,
    reference: Reference,
    disturbance: Disturbance,
    friction_loss: str = "apart",
    batched: bool = False,
) -> int:
    """``ValueError``/``TypeError`` for a run :func:`simulate` cannot do, before any compute
    (shapes, dtypes, NaN/inf, the integrator, the actuators); returns ``T``. With
    ``batched``, arrays may carry a leading world axis (``(B, T, n)``)."""
    nv = plant.nv
    for name, x in (("reference.q", reference.q), ("reference.qd", reference.qd),
                    ("disturbance.joint_torque", disturbance.joint_torque),
                    ("disturbance.wrench", disturbance.wrench)):  # fmt: skip
        check_float_dtype(name, x)

    def lead(x):  # batched: a leading world axis is allowed
        return jnp.shape(x)[:1] if batched and jnp.ndim(x) == 3 else ()

    lr, ld = lead(reference.q), lead(disturbance.joint_torque)
    n_samples = reference.q.shape[len(lr)] if reference.q.ndim > len(lr) else 0
    if n_samples < 1:
        raise ValueError(
            f"reference.q must be (T, {nv}) with T >= 1 samples, got {reference.q.shape}"
        )
    for name, x, shape in (
        ("reference.q", reference.q, (*lr, n_samples, nv)),
        ("reference.qd", reference.qd, (*lr, n_samples, nv)),
        ("disturbance.joint_torque", disturbance.joint_torque, (*ld, n_samples, nv)),
        ("disturbance.wrench", disturbance.wrench, (*ld, n_samples, 6)),
    ):
        if jnp.shape(x) != shape:
            where = "(B, T, ...) or (T, ...)" if batched else "(T, ...)"
            raise ValueError(f"{name} must have shape {shape} {where}, got {jnp.shape(x)}")
        check_finite(name, x)
    if friction_loss not in FRICTION_LOSS:
        raise ValueError(f"friction_loss must be one of {FRICTION_LOSS}, got {friction_loss!r}")
    if plant.mj_model.opt.integrator not in (
        mujoco.mjtIntegrator.mjINT_EULER,
        mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    ):
        raise ValueError(
            f"{plant.name}: integrator {mujoco.mjtIntegrator(plant.mj_model.opt.integrator).name} "
            "is not supported by this simulator; use Euler or implicitfast "
            "(momobs_jax.robots.edit.with_options(robot, integrator=...))"
        )
    _servos(plant)  # ValueError naming an unsupported actuator, before any compute
    return n_samples


def colliding_meshes(plant: Robot) -> int:
    """The number of mesh geoms that collide (contacts enabled, ``contype`` or
    ``conaffinity`` set)."""
    m = plant.mj_model
    if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return 0
    mesh = np.asarray(m.geom_type) == mujoco.mjtGeom.mjGEOM_MESH
    collide = (np.asarray(m.geom_contype) != 0) | (np.asarray(m.geom_conaffinity) != 0)
    return int(np.sum(mesh & collide))


def _check_finite_run(plant: Robot, traj: Trajectory, controller: Controller) -> None:
    """On the host, after the scan: the first sample whose state is not finite, if any."""
    state = np.concatenate([np.asarray(traj.q), np.asarray(traj.qd)], axis=-1)
    bad = ~np.isfinite(state).reshape(-1, state.shape[-1]).all(axis=-1)
    if not bad.any():
        return
    k = int(np.argmax(bad))
    n_t = state.shape[-2] if state.ndim >= 2 else 1
    sample, run = k % n_t, k // n_t
    qd = np.abs(np.asarray(traj.qd)).reshape(-1, plant.nv)
    before = qd[max(k - 1, 0)]
    rho = loop_radius(plant, jax.tree.map(np.asarray, controller))
    if rho >= 1.0:
        cause = (
            f"the closed loop is unstable at dt = {plant.dt:g} s (spectral radius {rho:.3g}): "
            "lower the controller's gains, use default_controller(), a smaller timestep or "
            "implicitfast"
        )
    elif np.nanmax(before) > 1e3:
        cause = (
            f"|qd| had grown to {np.nanmax(before):.3g} before: an instability the linear "
            "check does not see (stiff contacts or servos for this timestep, or huge inputs)"
        )
    else:
        cause = "a sudden blow-up: check the disturbance and the contact parameters"
    where = f"run {run}, " if state.ndim > 2 else ""
    raise ValueError(
        f"simulate: the state of {plant.name} is not finite from {where}sample {sample} "
        f"(t = {sample * plant.dt:.4g} s) on; likely cause: {cause}"
    )


def _constraint_masks(m: mujoco.MjModel):
    """Static row masks of ``efc`` by origin: contact, limit, friction loss, equality."""
    from mujoco.mjx._src import constraint  # type: ignore[import-untyped]  # MJX row layout

    t = constraint.make_efc_type(m)
    c = mujoco.mjtConstraint
    contact = np.isin(t, [c.mjCNSTR_CONTACT_FRICTIONLESS, c.mjCNSTR_CONTACT_PYRAMIDAL,
                          c.mjCNSTR_CONTACT_ELLIPTIC])  # fmt: skip
    limit = np.isin(t, [c.mjCNSTR_LIMIT_JOINT, c.mjCNSTR_LIMIT_TENDON])
    floss = np.isin(t, [c.mjCNSTR_FRICTION_DOF, c.mjCNSTR_FRICTION_TENDON])
    equality = t == c.mjCNSTR_EQUALITY
    return contact, limit, floss, equality


def _needs_implicit_correction(m: mujoco.MjModel) -> bool:
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return True
    eulerdamp = not int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    return bool(eulerdamp and np.any(m.dof_damping > 0))


def _simulate_impl(plant, reference, disturbance, key, controller, noise, friction, body):
    m = plant.model
    mj = plant.mj_model
    dtype = jnp.result_type(m.body_mass)
    nv, h = plant.nv, float(mj.opt.timestep)
    sv = _servos(plant)
    masks = _constraint_masks(mj)
    correct = _needs_implicit_correction(mj)
    if sv is not None:
        driven = jnp.asarray(sv.driven)
        pos_fb, vel_fb = jnp.asarray(sv.kp != 0), jnp.asarray(sv.kv != 0)
        integ = np.flatnonzero(sv.integrator)
        act_adr = mj.actuator_actadr[integ]
    else:
        driven = pos_fb = vel_fb = jnp.zeros(nv, bool)

    def controls(q_ref, qd_ref, q_mes, qd_mes, act):
        """The library's torque on undriven joints; the actuators' controls."""
        g = plant.gravity(q_mes)
        e_p = controller.kp * (q_ref - q_mes)
        e_d = controller.kd * (qd_ref - qd_mes)
        tau_c = (e_p + e_d + g).astype(dtype)
        if sv is None:
            return tau_c, jnp.zeros(0, dtype)
        tau_des = g + jnp.where(pos_fb, 0.0, e_p) + jnp.where(vel_fb, 0.0, e_d)
        ctrl = set_points(sv, tau_des, q_ref, qd_ref).astype(dtype)
        if integ.size:  # intvelocity: reach the activation in one step
            ctrl = ctrl.at[integ].set((ctrl[integ] - act[act_adr]) / h)
        return jnp.where(driven, 0.0, tau_c), ctrl

    d0 = mjx.make_data(m)
    d0 = d0.replace(qpos=reference.q[0].astype(dtype), qvel=reference.qd[0].astype(dtype))
    if sv is not None and integ.size:
        g0 = plant.gravity(reference.q[0])
        target = set_points(sv, g0, reference.q[0], reference.qd[0]).astype(dtype)
        d0 = d0.replace(act=d0.act.at[act_adr].set(target[integ]))

    def split(d, mask):
        if not mask.any():
            return jnp.zeros(nv, dtype)
        idx = np.flatnonzero(mask)
        return d._impl.efc_J[idx].T @ d._impl.efc_force[idx]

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
        tau_c, ctrl = controls(q_ref, qd_ref, q_mes, qd_mes, d.act)
        tau_fric = -(friction.viscous * qd + friction.coulomb * jnp.tanh(qd / friction.v_c))
        tau_fric = jnp.broadcast_to(tau_fric, (nv,)).astype(dtype)
        tau_joint = tau_joint.astype(dtype)
        d = d.replace(
            ctrl=ctrl,
            qfrc_applied=tau_c + tau_joint + tau_fric,
            xfrc_applied=jnp.zeros((m.nbody, 6), dtype).at[body].set(wrench.astype(dtype)),
        )
        d = mjx.forward(m, d)
        d_next = (
            mjx.euler(m, d)
            if mj.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
            else (mjx.implicit(m, d))
        )
        if correct:
            qacc = (d_next.qvel - qd) / h
            M = mjx.full_m(m, d)
            tau_implicit = M @ qacc - (d.qfrc_smooth + d.qfrc_constraint)
        else:
            qacc, tau_implicit = d.qacc, jnp.zeros(nv, dtype)
        tau_wrench = mjx.xfrc_accumulate(m, d)
        truth = GroundTruth(*(split(d, mk) for mk in masks), tau_wrench, tau_joint, tau_fric)
        tau = d.qfrc_actuator + tau_c + tau_implicit
        tau_ext = truth.contact + truth.limit + truth.equality + tau_wrench + tau_joint + tau_fric
        tau_mes = tau + jnp.asarray(noise.torque_std, dtype) * jax.random.normal(k_t, (nv,), dtype)
        out = (q, qd, q_mes, qd_mes, tau, tau_mes, qacc, tau_ext, d.qfrc_constraint,
               tau_wrench, tau_joint, tau_fric, tau_implicit, ctrl, truth)  # fmt: skip
        return (d_next, key), out

    xs = (reference.q, reference.qd, disturbance.joint_torque, disturbance.wrench)
    _, outs = jax.lax.scan(step, (d0, key), xs)
    t = jnp.arange(reference.q.shape[0], dtype=dtype) * m.opt.timestep
    return Trajectory(t, *outs)


_simulate_scan = jax.jit(_simulate_impl, static_argnames=("body",))


def _simulate(plant, reference, disturbance, key, controller, noise, friction, body, friction_loss):
    """The scan (compiled once whatever ``friction_loss``), then the friction loss placed."""
    traj = _simulate_scan(plant, reference, disturbance, key, controller, noise, friction, body)
    return place_friction_loss(traj, friction_loss)


def place_friction_loss(traj: Trajectory, friction_loss: str) -> Trajectory:
    """MuJoCo's joint friction loss where ``friction_loss`` says (see :func:`simulate`)."""
    fl = traj.truth.friction_loss
    if friction_loss == "known":  # the observer is told it, as a perfect friction model would
        traj = traj._replace(tau=traj.tau + fl, tau_mes=traj.tau_mes + fl)
    elif friction_loss == "external":
        traj = traj._replace(tau_ext=traj.tau_ext + fl)
    return traj
