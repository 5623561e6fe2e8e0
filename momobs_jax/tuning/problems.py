"""Tuning problems: batches of simulated runs (scenarios x noise seeds) for the point mass
and for arm7, with their masks and Theorem 1's ``delta``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.robots.bundled import point_mass
from momobs_jax.robots.load import load_robot
from momobs_jax.robots.perturb import perturb_inertia
from momobs_jax.robots.robot import Robot
from momobs_jax.sim import profiles
from momobs_jax.sim.simulate import Disturbance, Noise, default_controller, hold_reference, simulate
from momobs_jax.theory.design import delta_from_lipschitz
from momobs_jax.theory.theorem1 import Delta
from momobs_jax.tuning.loss import Batch


class Problem(NamedTuple):
    batch: Batch
    dt: float
    delta: Delta
    n: int
    description: str


def _simulate_batch(plant, observer_robot, ref, dists, keys, noise, wrench_body=None,
                    simulator="auto"):  # fmt: skip
    """Simulate every (disturbance, key) pair and turn it into observer inputs: on MuJoCo's
    C library (threads) or vmapped MJX (``simulator``, as studies resolve it); the MJX
    model's float dtype either way."""
    from momobs_jax.sim import native

    controller = default_controller(plant)
    if native.resolve_backend(simulator, [plant, observer_robot]) == "mujoco":
        traj, inputs = native.simulate_batch(
            plant, ref, dists, keys, controller=controller, noise=noise,
            wrench_body=wrench_body, observer=observer_robot,
        )  # fmt: skip
        dtype = jnp.result_type(plant.model.body_mass)
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), (inputs, traj.tau_ext))

    def one(dist, key):
        traj = simulate(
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
    simulator="auto",
) -> Problem:
    """The paper's single joint under smooth bumps of external force whose slope is at most
    ``lipschitz`` (N/s): each bump ``A sin^2(pi (t - t0)/w)`` with ``pi |A| / w <= L``, bumps
    one after another (so the sum keeps the bound), velocity noise of power
    ``noise_power``. ``delta = (0, L, 0, 0)``. ``simulator``: ``"auto"``, ``"mujoco"``
    or ``"mjx"`` (as in studies)."""
    rng = np.random.default_rng(seed)
    robot = point_mass(mass, dt)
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
            tau += np.asarray(profiles.smooth_bump(t, t0, w, A))
            onset |= (t >= t0) & (t < t0 + 0.05)
            active |= (t >= t0) & (t < t0 + w + 0.1)  # the bump and 0.1 s to relax after it
            cursor = t0 + w
        taus.append(tau)
        onsets.append(onset)
        busy.append(active)
    tau = np.repeat(np.stack(taus)[:, None], seeds, axis=1).reshape(-1, n_samples, 1)  # type: ignore[assignment]
    dists = Disturbance(jnp.asarray(tau), jnp.zeros(tau.shape[:2] + (6,)))
    keys = jax.random.split(jax.random.PRNGKey(seed), tau.shape[0])
    ref = hold_reference(jnp.zeros(1), n_samples)
    inputs, tau_ext = _simulate_batch(
        robot, robot, ref, dists, keys, Noise(velocity_power=noise_power),
        simulator=simulator,
    )  # fmt: skip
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
    return Problem(batch, dt, delta_from_lipschitz(lipschitz), 1, desc)


def _masks(b, t: np.ndarray, settle: float):
    """``(track, quiet, onset)`` of one built scenario: quiet before any force and away
    from the impact's ringing; onsets at the impact and over the press's build-up;
    tracking where it is possible (quiet, after the impact has settled, once the press is
    sustained)."""
    settled = t > settle
    quiet = settled.copy()
    onset = np.zeros_like(settled)
    busy = np.zeros_like(settled)
    if b.impact is not None:
        t0, t1 = b.impact
        busy |= (t >= t0) & (t < t1 + 0.15)
        onset |= (t >= t0) & (t < t0 + 0.03)
    if b.press is not None:
        t0, t1 = b.press
        busy |= t >= t0
        onset |= (t >= t0) & (t < t1)
    if b.impact is None and b.press is None and np.isfinite(b.event_t0):
        busy |= t >= b.event_t0  # a joint-torque profile: quiet before it, tracked after
        onset |= (t >= b.event_t0) & (t < b.event_t0 + 0.05)
    quiet &= ~busy
    track = quiet.copy() if b.impact is not None or b.press is not None else settled.copy()
    if b.press is not None:
        track |= t > b.press[1] + 0.3
    elif b.impact is not None:
        track |= t >= b.impact[1] + 0.15
    return track, quiet, onset


def robot_problem(
    robot="arm7",
    scenarios=None,
    duration=1.6,
    noise_power=50e-9,
    seeds=8,
    settle=0.2,
    lipschitz=50.0,
    inertia_error=0.0,
    seed=0,
    simulator="auto",
) -> Problem:
    """A robot (``"arm7"``, a model file or a :class:`momobs_jax.Robot`) under the named
    scenarios of :mod:`momobs_jax.sim.scenarios` (the ones studies run; default: one
    ``impact_contact``), each with ``seeds`` noise seeds. The observer uses the robot (with
    ``inertia_error`` relative inertial mismatch if > 0). ``delta2 = lipschitz`` (N·m/s):
    the slope the observer is designed to track (a contact's build-up); an impact is
    steeper on purpose (``pi * peak / duration``, about 4700 N/s), which is what detection
    is about. ``simulator``: ``"auto"``, ``"mujoco"`` or ``"mjx"`` (as in studies)."""
    from momobs_jax.sim import scenarios as named

    arm = robot if isinstance(robot, Robot) else load_robot(robot)
    dt = arm.dt
    n_samples = int(round(duration / dt))
    t = np.arange(n_samples) * dt
    if scenarios is None:
        scenarios = [{"name": "impact_contact", "type": "impact_contact"}]
    checked = [
        sc if isinstance(sc, named.ScenarioConfig)
        else named.check_scenario(sc, i, arm, duration, "scenarios", ValueError)
        for i, sc in enumerate(scenarios)
    ]  # fmt: skip
    observer = (
        arm
        if inertia_error <= 0
        else perturb_inertia(arm, jax.random.PRNGKey(seed + 1), inertia_error)
    )
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    parts = []
    for sc in checked:  # one compile per scenario (each its own plant)
        b = named.build(arm, sc, duration, noise_power)
        dists = jax.tree.map(lambda x: jnp.broadcast_to(x, (seeds,) + x.shape), b.disturbance)
        inputs, tau_ext = _simulate_batch(
            b.plant, observer, b.reference, dists, keys, Noise(velocity_power=b.noise_power),
            b.wrench_body, simulator,
        )  # fmt: skip
        masks = [np.broadcast_to(m, (seeds, n_samples)) for m in _masks(b, t, settle)]
        parts.append((inputs, tau_ext, *masks))
    cat = lambda *xs: jnp.concatenate([jnp.asarray(x) for x in xs])  # noqa: E731
    inputs = jax.tree.map(cat, *[p[0] for p in parts])
    tau_ext = cat(*[p[1] for p in parts])
    as_mask = lambda k: jnp.asarray(np.concatenate([p[k] for p in parts]), inputs.tau.dtype)  # noqa: E731
    batch = Batch(inputs, tau_ext, as_mask(2), as_mask(3), as_mask(4))
    if lipschitz is None:  # the steepest impact's slope, mapped to the joints by |J^T|
        hits = [sc for sc in checked if sc.peak is not None]
        if not hits:
            raise ValueError("lipschitz = None needs an impact scenario (its slope is used)")
        q0 = jnp.asarray(named.reference_pose(arm))
        slopes = [
            np.pi * abs(sc.peak) / sc.duration
            * np.abs(np.asarray(arm.jacobian(q0, arm.body_id(sc.body)))[:3].T @ named._unit(
                sc.direction))
            for sc in hits
        ]  # fmt: skip
        lipschitz = np.max(slopes, axis=0)
    names = ", ".join(f"{sc.name} ({sc.type})" for sc in checked)
    desc = (
        f"{arm.name}: scenarios {names}; {seeds} seeds each, velocity noise {noise_power:g}, "
        f"inertia error {100 * inertia_error:g} %"
    )
    return Problem(batch, dt, delta_from_lipschitz(jnp.asarray(lipschitz)), arm.nv, desc)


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
    then pressing on a sphere (a sustained MJX contact): the ``impact_contact`` scenario
    of :mod:`momobs_jax.sim.scenarios` (the demo study's), through :func:`robot_problem`."""
    scenario = {"name": "impact_contact", "type": "impact_contact", "t0": impact_time,
                "peak": impact_peak, "duration": impact_duration,
                "contact_t0": contact_move_start}  # fmt: skip
    if contact_move_start >= duration:  # a short batch: the impact alone
        scenario = {"name": "impact", "type": "impact", "t0": impact_time, "peak": impact_peak,
                    "duration": impact_duration}  # fmt: skip
    return robot_problem("arm7", [scenario], duration, noise_power, seeds, settle, lipschitz,
                         inertia_error, seed)  # fmt: skip
