"""Built-in robot models."""

from __future__ import annotations

import mujoco

from momobs_jax._checks import check_positive
from momobs_jax.robots.robot import Robot

_POINT_MASS = """
<mujoco model="point_mass">
  <option gravity="0 0 0" timestep="{dt}" integrator="Euler"/>
  <worldbody>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0"/>
      <geom type="sphere" size="0.05" mass="{mass!r}"/>
    </body>
  </worldbody>
</mujoco>
"""


def point_mass(mass: float = 1.0, dt: float = 1e-3) -> Robot:
    """The paper's single joint: a mass on a 1-DoF slide joint, no gravity, no friction.

    ``M = mass`` (kg), ``C^T qd = 0``, ``g = 0``: the momentum is ``p = mass * qd``.

    Args:
      mass: in kg, > 0.
      dt: the model's timestep (s), the paper's 1 kHz by default.
    """
    check_positive("mass", mass)
    check_positive("dt", dt)
    xml = _POINT_MASS.format(mass=float(mass), dt=float(dt))
    spec = mujoco.MjSpec.from_string(xml)
    return Robot.from_mj_model(
        spec.compile(), name=f"point_mass({mass:g} kg)", source=xml, spec=spec
    )
