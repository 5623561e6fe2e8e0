"""Tuning problems: batches of simulated runs (scenarios x noise seeds) for the point mass
and for arm7, with their masks and Theorem 1's ``delta``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import momobs_jax as mo
from momobs_jax.tuning.loss import Batch


class Problem(NamedTuple):
    batch: Batch
    dt: float
    delta: mo.Delta
    n: int
    description: str


def _simulate_batch(plant, observer_robot, ref, dists, keys, noise, wrench_body=None):
    """Simulate every (disturbance, key) pair and turn it into observer inputs (vmapped)."""
    controller = mo.default_controller(plant)

    def one(dist, key):
        traj = mo.simulate(
            plant, ref, dist, key, controller=controller, noise=noise, wrench_body=wrench_body
        )
        inputs = observer_robot.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
        return inputs, traj.tau_ext

    return jax.jit(jax.vmap(one))(dists, keys)


def point_mass_problem(
    mass=1.0,
    duration=2.5,
    dt=1e-3,
    lipschitz=40.0,
    noise_power=50e-9,
    seeds=8,
    scenarios=4,
    settle=0.2,
    bumps=3,
    seed=0,
) -> Problem:
    """The paper's single joint under smooth bumps of external force whose slope is at most
    ``lipschitz`` (N/s): each bump ``A sin^2(pi (t - t0)/w)`` with ``pi |A| / w <= L``, bumps
    one after another (so the sum keeps the bound), velocity noise of power
    ``noise_power``. ``delta = (0, L, 0, 0)``."""
    rng = np.random.default_rng(seed)
    robot = mo.point_mass(mass, dt)
    n_samples = int(round(duration / dt))
    t = np.arange(n_samples) * dt
    taus, onsets, busy = [], [], []
    for _ in range(scenarios):
        tau = np.zeros(n_samples)
        onset = np.zeros(n_samples, bool)
        active = np.zeros(n_samples, bool)
        cursor = settle
        for _ in range(bumps):
            A = rng.uniform(1.0, 5.0) * rng.choice([-1.0, 1.0])
            w = np.pi * abs(A) / (lipschitz * rng.uniform(0.6, 1.0))
            t0 = cursor + rng.uniform(0.1, 0.3)
            if t0 + w > duration - 0.1:
                break
            tau += np.asarray(mo.profiles.smooth_bump(t, t0, w, A))
            onset |= (t >= t0) & (t < t0 + 0.05)
            active |= (t >= t0) & (t < t0 + w + 0.1)  # the bump and 0.1 s to relax after it
            cursor = t0 + w
        taus.append(tau)
        onsets.append(onset)
        busy.append(active)
    tau = np.repeat(np.stack(taus)[:, None], seeds, axis=1).reshape(-1, n_samples, 1)
    dists = mo.Disturbance(jnp.asarray(tau), jnp.zeros(tau.shape[:2] + (6,)))
    keys = jax.random.split(jax.random.PRNGKey(seed), tau.shape[0])
    ref = mo.hold_reference(jnp.zeros(1), n_samples)
    inputs, tau_ext = _simulate_batch(
        robot, robot, ref, dists, keys, mo.Noise(velocity_power=noise_power)
    )
    rep = lambda x: np.repeat(np.stack(x)[:, None], seeds, axis=1).reshape(-1, n_samples)  # noqa: E731
    settled = np.broadcast_to(t > settle, (tau.shape[0], n_samples))
    batch = Batch(
        inputs=inputs,
        tau_ext=tau_ext,
        track=jnp.asarray(settled, inputs.tau.dtype),
        quiet=jnp.asarray(settled & ~rep(busy), inputs.tau.dtype),
        onset=jnp.asarray(rep(onsets), inputs.tau.dtype),
    )
    desc = (
        f"point mass {mass:g} kg, {scenarios} scenarios x {seeds} seeds, {duration:g} s at "
        f"{1 / dt:g} Hz, bumps with slope <= {lipschitz:g} N/s, velocity noise {noise_power:g}"
    )
    return Problem(batch, dt, mo.delta_from_lipschitz(lipschitz), 1, desc)


def arm7_problem(
    duration=1.6,
    noise_power=50e-9,
    seeds=8,
    settle=0.2,
    impact_time=0.45,
    impact_peak=30.0,
    impact_duration=0.02,
    contact_move_start=0.7,
    lipschitz=50.0,
    inertia_error=0.0,
    seed=0,
) -> Problem:
    """arm7 at rest, hit on link 7 by a padded impact (a half-sine force pulse along -x),
    then moving onto a sphere and pressing on it (a sustained MJX contact), with velocity
    noise; ``seeds`` noise seeds. The observer uses arm7 (with ``inertia_error`` relative
    inertial mismatch if > 0). ``delta2 = lipschitz`` (N·m/s): the slope the observer is
    designed to track (the contact's build-up); the impact is steeper on purpose (its slope
    ``pi * peak / duration`` is about 4700 N/s), which is what detection is about. With
    ``lipschitz=None`` the impact's slope mapped to the joints by ``|J^T|`` is used."""
    arm = mo.load_robot("arm7")
    dt = arm.dt
    n_samples = int(round(duration / dt))
    t = np.arange(n_samples) * dt
    q0 = arm.mj_model.key_qpos[0]
    q1 = q0 + np.array([0, 0.12, 0, 0, 0, 0, 0])
    d = mujoco.MjData(arm.mj_model)
    d.qpos[:] = q0
    mujoco.mj_forward(arm.mj_model, d)
    ee = d.site_xpos[arm.site_id("ee")].copy()
    plant = mo.with_obstacle(arm, ee + np.array([0.03, 0, -0.09]), 0.04)
    k0 = int(round(contact_move_start / dt))
    move = mo.smooth_move_reference(q0, q1, 0.5, n_samples - k0, dt)
    hold = mo.hold_reference(q0, k0)
    ref = mo.Reference(jnp.concatenate([hold.q, move.q]), jnp.concatenate([hold.qd, move.qd]))
    wrench = np.zeros((n_samples, 6))
    wrench[:, 0] = -np.asarray(
        mo.profiles.padded_impact(t, impact_time, impact_duration, impact_peak)
    )
    dists = mo.Disturbance(
        jnp.zeros((seeds, n_samples, 7)),
        jnp.broadcast_to(jnp.asarray(wrench), (seeds, n_samples, 6)),
    )
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    observer = (
        arm
        if inertia_error <= 0
        else mo.perturb_inertia(arm, jax.random.PRNGKey(seed + 1), inertia_error)
    )
    inputs, tau_ext = _simulate_batch(
        plant, observer, ref, dists, keys, mo.Noise(velocity_power=noise_power), "link7"
    )
    if lipschitz is None:
        J = np.asarray(arm.jacobian(jnp.asarray(q0), arm.body_id("link7")))
        lipschitz = np.pi * impact_peak / impact_duration * np.abs(J[0])
    quiet = (t > settle) & (
        (t < impact_time) | ((t > impact_time + 0.15) & (t < contact_move_start))
    )
    onset = ((t >= impact_time) & (t < impact_time + 0.03)) | (
        (t >= contact_move_start + 0.2) & (t < contact_move_start + 0.35)
    )
    # tracking counts where it is possible: before the impact, after it has settled, and
    # once the contact is sustained (the move ends 0.5 s after it starts); the impact and
    # the contact's build-up are the detection windows instead
    track = quiet | (t > contact_move_start + 0.6)
    b = lambda m: jnp.broadcast_to(jnp.asarray(m, inputs.tau.dtype), (seeds, n_samples))  # noqa: E731
    batch = Batch(inputs, tau_ext, b(track), b(quiet), b(onset))
    desc = (
        f"arm7: padded impact {impact_peak:g} N / {1e3 * impact_duration:g} ms at "
        f"{impact_time:g} s, then a sustained contact; {seeds} seeds, velocity noise "
        f"{noise_power:g}, inertia error {100 * inertia_error:g} %"
    )
    return Problem(batch, dt, mo.delta_from_lipschitz(jnp.asarray(lipschitz)), 7, desc)
