"""Detection thresholds calibrated from a measurement-noise level, by simulation.

For a deployment whose thresholds were never calibrated: simulate the robot with no contact
(``momobs_jax.simulate``, holding its first keyframe or its zero pose) at the given velocity
noise power and torque noise, for ``seeds`` noise seeds; run the deployed observer on each
run's measured signals; and take ``margin`` times the largest ``|tau_ext|`` seen after
``settle`` on each joint (``momobs_jax.metrics.calibrate_thresholds``: what the paper does by
hand). The result is a calibration record for ``load_deployment(..., calibration=FILE)`` /
``momobs export --calibration FILE`` that says how it was made. It costs one MJX compile
(tens of seconds on a CPU).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from momobs_jax import _atomic
from momobs_jax.export.deploy import ExportError, load_deployment


def calibrate_from_noise(
    gains,
    robot,
    velocity_power: float,
    *,
    torque_std: float = 0.0,
    seeds: int = 16,
    duration: float = 1.0,
    settle: float = 0.2,
    margin: float = 1.5,
    seed: int = 0,
    **kwargs,
) -> dict:
    """Per-joint thresholds from contact-free simulated runs at a noise level.

    Args:
      gains: a gains.json path, a gain pytree or a Deployment.
      robot: a ``Robot`` or a name/path for ``load_robot`` (the plant and the observer's model).
      velocity_power: velocity-noise variance per sample, (rad/s)^2 (the paper: 5e-8).
      torque_std: torque-measurement noise, N·m.
      seeds, duration, settle: runs, their length and the samples left out at the start (s).
      margin: thresholds = margin x the noise floor (> 1).

    Returns:
      ``{"thresholds": [...], "how": {...}}``, strict-JSON ready.
    """
    import jax
    import jax.numpy as jnp

    from momobs_jax import metrics
    from momobs_jax.observers.rollout import observe
    from momobs_jax.robots.load import load_robot
    from momobs_jax.robots.robot import Robot
    from momobs_jax.sim.simulate import (
        Noise,
        default_controller,
        hold_reference,
        no_disturbance,
        simulate,
    )

    for name, value, ok in (
        ("velocity_power", velocity_power, velocity_power >= 0),
        ("torque_std", torque_std, torque_std >= 0),
        ("duration", duration, duration > 0),
        ("settle", settle, 0 <= settle < duration),
        ("margin", margin, margin > 1),
    ):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
            raise ExportError(f"{name} is out of range: {value!r}")
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ExportError(f"seeds must be an integer >= 1, got {seeds!r}")
    if velocity_power == 0 and torque_std == 0:
        raise ExportError("a noise level is needed: velocity_power or torque_std > 0")
    plant = robot if isinstance(robot, Robot) else load_robot(robot)
    dep = load_deployment(gains, robot=plant, **kwargs)
    dt = dep.dt if dep.dt is not None else plant.dt
    n = int(round(duration / dt))
    m = plant.mj_model
    q0 = m.key_qpos[0] if m.nkey else np.zeros(plant.nv)
    ref = hold_reference(jnp.asarray(q0), n)
    noise = Noise(velocity_power=velocity_power, torque_std=torque_std)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    dist = no_disturbance(n, plant.nv)
    controller = default_controller(plant)  # outside the trace: it checks on the host

    def one(key):
        run = simulate(plant, ref, dist, key, controller=controller, noise=noise)
        return run.q_mes, run.qd_mes, run.tau_mes

    q, qd, tau = jax.jit(jax.vmap(one))(keys)
    inputs = jax.vmap(plant.observer_input)(q, qd, tau)
    est = jax.vmap(lambda x: observe(dep.gains, x, dt).tau_ext)(inputs)
    mask = np.arange(n) * dt >= settle
    t = np.asarray(metrics.calibrate_thresholds(est, mask, margin), dtype=float)
    return {
        "thresholds": t.tolist(),
        "how": {
            "method": "margin x max |tau_ext| over contact-free simulated runs after settle",
            "robot": plant.name,
            "observer": dep.observer,
            "gains_source": dep.source,
            "velocity_power": velocity_power,
            "torque_std": torque_std,
            "seeds": seeds,
            "duration_s": duration,
            "settle_s": settle,
            "margin": margin,
            "dt_s": dt,
            "pose": "first keyframe" if m.nkey else "zero pose",
        },
    }


def write_calibration(record: dict, path) -> Path:
    """Write :func:`calibrate_from_noise`'s record as strict JSON (``momobs_jax._atomic``:
    atomically, never through a link at ``path``)."""
    return _atomic.write_json(Path(path), record)
