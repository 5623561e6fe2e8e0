"""Study scenarios: what the plant does and what hits it, built from plain settings.

A scenario is a dict (from a study config) with a ``type`` and its parameters:

- ``free``: the reference motion, no external force (noise floor, false positives);
- ``joint_sine``: a sinusoidal external joint torque (``amplitude`` N·m, ``freq`` Hz, on
  ``joint``) from ``t0`` on (tracking, lag);
- ``joint_bump``: a smooth bump ``amplitude sin^2`` of ``width`` s at ``t0`` on ``joint``;
- ``impact``: a padded impact, a half-sine force of ``peak`` N for ``duration`` s at ``t0``
  along ``direction`` on ``body`` (default: the last body);
- ``contact`` (bundled ``arm7`` only): the arm moves from ``t0`` onto a sphere and presses
  on it (a sustained MJX contact);
- ``impact_contact`` (``arm7``): an impact, then the contact.

Every scenario may set its own ``noise_power`` (velocity-noise power per sample).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax.robots.robot import Robot
from momobs_jax.robots.scene import with_obstacle
from momobs_jax.sim import profiles
from momobs_jax.sim.simulate import Disturbance, Reference, hold_reference, smooth_move_reference

TYPES = {
    "free": set(),
    "joint_sine": {"amplitude", "freq", "joint", "t0"},
    "joint_bump": {"amplitude", "width", "joint", "t0"},
    "impact": {"peak", "duration", "t0", "direction", "body"},
    "contact": {"t0"},
    "impact_contact": {"peak", "duration", "t0", "direction", "body", "contact_t0"},
}
COMMON = {"name", "type", "noise_power"}


class BuiltScenario(NamedTuple):
    name: str
    plant: Robot
    reference: Reference
    disturbance: Disturbance
    wrench_body: str | None
    noise_power: float
    event_t0: float  # when the first external force starts (inf for "free")


def _reference(robot: Robot, n: int, move_t0: float | None) -> Reference:
    q0 = robot.mj_model.key_qpos[0] if robot.mj_model.nkey else np.zeros(robot.nv)
    if move_t0 is None:
        return hold_reference(jnp.asarray(q0), n)
    q1 = q0 + np.eye(robot.nv)[1] * 0.12  # joint 2 forward: link 7 down onto the sphere
    k0 = int(round(move_t0 / robot.dt))
    hold, move = (
        hold_reference(jnp.asarray(q0), k0),
        smooth_move_reference(q0, q1, 0.5, n - k0, robot.dt),
    )
    return Reference(jnp.concatenate([hold.q, move.q]), jnp.concatenate([hold.qd, move.qd]))


def _obstacle_scene(robot: Robot) -> Robot:
    if robot.name != "arm7":
        raise ValueError("contact scenarios need the bundled arm7 (its sphere is placed for it)")
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = robot.mj_model.key_qpos[0]
    mujoco.mj_forward(robot.mj_model, d)
    ee = d.site_xpos[robot.site_id("ee")]
    return with_obstacle(robot, ee + np.array([0.03, 0.0, -0.09]), 0.04)


def build(robot: Robot, spec: dict, duration: float, default_noise: float) -> BuiltScenario:
    """A scenario of ``duration`` seconds on ``robot`` from its settings ``spec``."""
    kind = spec["type"]
    n = int(round(duration / robot.dt))
    t = np.arange(n) * robot.dt
    joint_torque = np.zeros((n, robot.nv))
    wrench = np.zeros((n, 6))
    plant, move_t0, body, t_event = robot, None, None, np.inf
    if kind == "joint_sine":
        j, t0 = int(spec.get("joint", 0)), float(spec.get("t0", 0.0))
        joint_torque[:, j] = np.where(
            t >= t0,
            np.asarray(profiles.sine(t - t0, spec.get("amplitude", 5.0), spec.get("freq", 2.0))),
            0.0,
        )
        t_event = t0
    elif kind == "joint_bump":
        j, t0 = int(spec.get("joint", 0)), float(spec.get("t0", 0.3))
        joint_torque[:, j] = np.asarray(
            profiles.smooth_bump(t, t0, spec.get("width", 0.2), spec.get("amplitude", 5.0))
        )
        t_event = t0
    if kind in ("impact", "impact_contact"):
        t0 = float(spec.get("t0", 0.45))
        direction = np.asarray(spec.get("direction", [-1.0, 0.0, 0.0]), float)
        direction = direction / np.linalg.norm(direction)
        pulse = np.asarray(
            profiles.padded_impact(t, t0, spec.get("duration", 0.02), spec.get("peak", 30.0))
        )
        wrench[:, :3] = pulse[:, None] * direction
        body = spec.get("body")
        t_event = t0
    if kind in ("contact", "impact_contact"):
        plant = _obstacle_scene(robot)
        move_t0 = float(spec.get("contact_t0" if kind == "impact_contact" else "t0", 0.7))
        t_event = min(t_event, move_t0)
    return BuiltScenario(
        name=spec["name"],
        plant=plant,
        reference=_reference(robot, n, move_t0),
        disturbance=Disturbance(jnp.asarray(joint_torque), jnp.asarray(wrench)),
        wrench_body=body,
        noise_power=float(spec.get("noise_power", default_noise)),
        event_t0=float(t_event),
    )
