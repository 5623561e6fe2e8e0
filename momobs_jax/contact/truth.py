"""Ground truth of point contacts along a motion, and closed-loop runs under them.

A contact of :mod:`.scenarios` (a point and a force fixed in link ``b``'s frame, held over a
window) acts at the world point ``x = x_b + R_b p`` with the world force ``F = R_b f`` and
gives the joint torques ``tau = J_b(x)^T F``. :func:`contact_truth` computes these along a
trajectory (JAX, batched over contacts and samples); :func:`simulate_contacts` runs the plant
under them on MuJoCo's C library (``sim.native.simulate_batch``, the observer's inputs too).

``simulate`` takes joint torques and a wrench at one body's centre of mass, fixed in time
before the run, not a force at a point of a moving link. So the torque is injected as
``Disturbance.joint_torque`` computed on the previous run's states, and the runs are
repeated (a fixed point: the contact moves the arm a little, the controller holds it):
``mismatch`` says how far the last run's injected torque is from ``J(x(q))^T F`` at its own
states. The hook ``simulate`` would need to do it in one run: a force at a body-fixed point
(``mj_applyFT`` per step at the current ``x``), i.e. ``Disturbance(point_force=(T, 3),
point=(3,) local)`` and the body, recorded as ``GroundTruth`` fields ``point``/``force``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax.contact._common import Setup, cached
from momobs_jax.contact._kinematics import chain, kinematics, point_jacobians
from momobs_jax.contact.scenarios import Contacts
from momobs_jax.robots.robot import Robot
from momobs_jax.sim import native
from momobs_jax.sim.loop import NO_NOISE, Controller, Disturbance, Noise, Reference, Trajectory


class ContactTruth(NamedTuple):
    """One contact along a trajectory (leading axes ``(N,)`` for ``N`` contacts, then
    ``(T,)``): ``active`` whether it acts, ``body`` the link's id (``(N,)``), ``point``
    ``(..., T, 3)`` world (m), ``force`` ``(..., T, 3)`` world, on the robot (N; 0 where
    inactive), ``tau`` ``(..., T, n)`` the joint torques ``J^T F`` (N·m)."""

    active: jax.Array
    body: jax.Array
    point: jax.Array
    force: jax.Array
    tau: jax.Array


def _one(s: Setup, body, point, force, onset, duration, q, t):
    def at(q_, t_):
        d = kinematics(s.model, q_)
        R = d.xmat[body]
        x = d.xpos[body] + R @ point
        on = (t_ >= onset) & (t_ < onset + duration)
        F = jnp.where(on, R @ force, 0.0)
        J = point_jacobians(s.chain, d, body[None], x[None])[0]  # (n, 3)
        return on, x, F, J @ F

    return jax.vmap(at)(q, t)


def contact_truth(robot: Robot, contacts: Contacts, q, t) -> ContactTruth:
    """The contacts' world points, forces and joint torques along ``q``.

    Args:
      robot: the robot.
      contacts: one contact (fields without a leading axis) or ``N``.
      q: ``(T, n)`` positions (one contact) or ``(N, T, n)`` (one trajectory per contact).
      t: ``(T,)`` the samples' times (s).
    """
    q, t = jnp.asarray(q), jnp.asarray(t)
    single = jnp.ndim(contacts.body) == 0
    if q.ndim != (2 if single else 3) or q.shape[-1] != robot.nv or q.shape[-2] != t.shape[0]:
        want = f"(T, {robot.nv})" if single else f"(N, T, {robot.nv})"
        raise ValueError(f"q must be {want} with T = len(t) = {t.shape[0]}, got {q.shape}")

    def build(s: Setup):
        one = jax.vmap(lambda *a: _one(s, *a), in_axes=(0, 0, 0, 0, 0, 0, None))
        return jax.jit(one)

    fn = cached(robot, None, "truth", build)
    c = jax.tree.map(lambda a: jnp.asarray(a)[None] if single else jnp.asarray(a), contacts)
    on, x, F, tau = fn(c.body, c.point, c.force, c.onset, c.duration, q[None] if single else q,
                       t)  # fmt: skip
    out = ContactTruth(on, c.body, x, F, tau)
    return jax.tree.map(lambda a: a[0], out) if single else out


class ContactRuns(NamedTuple):
    """:func:`simulate_contacts`' result, one run per contact (leading axis ``N``).

    Attributes:
      trajectory: the runs (float64 numpy, ``(N, T, n)``).
      inputs: the observer's inputs along each run (``ObserverInput``, ``(N, T, n)``).
      truth: the contacts at the runs' true states (:class:`ContactTruth`).
      mismatch: ``(N,)`` max over samples of ``|tau_injected - J^T F|`` (N·m): how far the
        fixed point is from the contact the truth describes.
    """

    trajectory: Trajectory
    inputs: object
    truth: ContactTruth
    mismatch: np.ndarray


def simulate_contacts(robot: Robot, contacts: Contacts, reference: Reference, key, *,
                      noise: Noise = NO_NOISE, controller: Controller | None = None,
                      iterations: int = 3,
                      observer: Robot | None = None) -> ContactRuns:  # fmt: skip
    """One closed-loop run per contact (``N`` of them) on MuJoCo's C library, the contact's
    joint torques injected (module docstring), measured with ``noise``.

    Args:
      robot: the plant; contacts: ``N`` contacts; reference: ``(T, n)`` shared by the runs,
        or ``(N, T, n)``.
      key: a PRNG key (run ``i`` uses ``fold_in(key, i)``).
      noise, controller: as for :func:`momobs_jax.simulate`.
      iterations: runs after the first contact-free one (>= 1).
      observer: the robot whose observer inputs to compute (default the plant).

    Raises:
      ValueError: ``iterations`` < 1; what ``simulate_batch`` refuses.
    """
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be a whole number >= 1, got {iterations!r}")
    n = int(np.shape(contacts.body)[0])
    T = int(np.shape(reference.q)[-2])
    t = jnp.arange(T) * robot.dt
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    tau = np.zeros((n, T, robot.nv))
    wrench = np.zeros((n, T, 6))
    for _ in range(iterations + 1):  # (a few runs of the whole batch, not a loop over time)
        traj, inputs = native.simulate_batch(
            robot, reference, Disturbance(jnp.asarray(tau), jnp.asarray(wrench)), keys, noise=noise,
            controller=controller, observer=observer or robot,
        )  # fmt: skip
        injected = tau
        truth = contact_truth(robot, contacts, traj.q, t)
        tau = np.asarray(truth.tau, np.float64)
    mismatch = np.abs(injected - tau).max(axis=(1, 2))
    return ContactRuns(traj, inputs, truth, mismatch)


class MujocoContacts(NamedTuple):
    """MuJoCo's own contacts along a run, up to ``K`` per sample on the robot's bodies:
    ``body`` ``(T, K)`` the robot body touched (-1: none), ``point`` ``(T, K, 3)`` the
    contact's world position (m), ``force`` ``(T, K, 3)`` the force on that body, world (N),
    ``n_contacts`` ``(T,)`` how many there were (more than ``K``: the rest dropped)."""

    body: np.ndarray
    point: np.ndarray
    force: np.ndarray
    n_contacts: np.ndarray


def mujoco_contacts(plant: Robot, traj: Trajectory, max_contacts: int = 4) -> MujocoContacts:
    """The contacts MuJoCo resolved along a run of ``simulate`` (one seed, ``(T, n)``
    fields), by re-running ``mj_forward`` at each recorded state with the forces the step
    applied (actuators from ``traj.ctrl``; the rest of ``traj.tau``, the injected torque and
    the unmodelled friction through ``qfrc_applied``) and reading ``mj_contactForce``.

    Post-processing in MuJoCo C, a loop over the stored samples (the hook ``simulate`` would
    need to record it in the loop: these three arrays per sample). Explicit integrators
    only (an implicit one's ``tau_implicit`` is not an applied force); the wrench of a
    ``Disturbance`` is not re-applied (``xfrc_applied``), so a run with one is refused.

    Raises:
      ValueError: an implicit integrator, a run with a wrench, ``max_contacts`` < 1.
    """
    m = plant.mj_model
    if int(m.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_EULER):
        raise ValueError(f"{plant.name}: mujoco_contacts re-runs explicit Euler runs only")
    if not isinstance(max_contacts, int) or max_contacts < 1:
        raise ValueError(f"max_contacts must be a whole number >= 1, got {max_contacts!r}")
    if np.abs(np.asarray(traj.tau_wrench)).max() > 0:
        raise ValueError("the run had a wrench (xfrc_applied), which this does not re-apply")
    d = mujoco.MjData(m)
    q, qd, tau = (np.asarray(a, np.float64) for a in (traj.q, traj.qd, traj.tau))
    extra = np.asarray(traj.tau_joint, np.float64) + np.asarray(traj.tau_friction, np.float64)
    ctrl = np.asarray(traj.ctrl, np.float64)
    T, K = q.shape[0], max_contacts
    body, point = np.full((T, K), -1), np.zeros((T, K, 3))
    force, count = np.zeros((T, K, 3)), np.zeros(T, int)
    robot_bodies = set(int(b) for b in np.nonzero(chain(plant).mask.any(axis=1))[0])
    f6 = np.zeros(6)
    for k in range(T):  # (a stored run, after the fact: no loop of the simulation itself)
        d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q[k], qd[k], 0.0
        if m.nu:
            d.ctrl[:] = ctrl[k]
        mujoco.mj_forward(m, d)
        d.qfrc_applied[:] = tau[k] - d.qfrc_actuator + extra[k]
        mujoco.mj_forward(m, d)
        j = 0
        for i in range(d.ncon):
            con = d.contact[i]
            mujoco.mj_contactForce(m, d, i, f6)
            frame = con.frame.reshape(3, 3)  # rows: the normal (geom1 to geom2), tangents
            on2 = frame.T @ f6[:3]  # the force on geom2's body, world
            for geom, sign in ((con.geom1, -1.0), (con.geom2, 1.0)):
                b = int(m.geom_bodyid[geom])
                if b in robot_bodies:
                    count[k] += 1
                    if j < K:
                        body[k, j], point[k, j], force[k, j] = b, con.pos, sign * on2
                        j += 1
    return MujocoContacts(body, point, force, count)
