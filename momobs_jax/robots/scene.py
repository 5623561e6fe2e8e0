"""Scenes for simulation: the robot plus things it can touch."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from momobs_jax.robots.robot import Robot


def _spec(robot: Robot) -> mujoco.MjSpec:
    if not robot.source:
        raise ValueError(
            f"{robot.name}: no model source to build a scene from; load it with "
            "momobs_jax.load_robot(path) or point_mass()"
        )
    if os.path.isfile(robot.source):
        return mujoco.MjSpec.from_file(robot.source)
    return mujoco.MjSpec.from_string(robot.source)


def with_obstacle(robot: Robot, pos, radius: float = 0.05, name: str = "obstacle") -> Robot:
    """The robot's scene with a fixed sphere that the robot's geoms collide with.

    The sphere is world geometry (no joint): the scene has the robot's joints, so the
    plant simulated in it and the robot the observer uses share ``q``. The sphere collides
    with every geom of the robot whose ``contype`` is odd (arm7: all links).

    Args:
      robot: from :func:`momobs_jax.load_robot` (or :func:`momobs_jax.point_mass`).
      pos: ``(3,)`` world position of the sphere's centre, m.
      radius: m, > 0.
    """
    pos = np.asarray(pos, dtype=float)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"obstacle pos must be a finite (3,) position in m, got {pos!r}")
    if not radius > 0:
        raise ValueError(f"obstacle radius must be > 0 m, got {radius!r}")
    spec = _spec(robot)
    spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[radius, 0, 0],
        pos=pos.tolist(),
        contype=0,
        conaffinity=1,
        rgba=[0.8, 0.2, 0.2, 1],
    )
    return robot.with_model(spec.compile(), name=f"{robot.name}+{name}")
