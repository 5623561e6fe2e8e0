"""Random contacts on any robot (issue 32's scenario generator): a link, a point on its
collision surface, a force inside the friction cone around the inward normal, a magnitude
and a time window; fixed in the link's frame (the contact moves and turns with the link).

The points come from a fine :func:`~momobs_jax.contact.candidates.contact_candidates` grid
(``spacing``, 3 mm by default: on the surface, and off the coarser grid a localisation
searches). The sampling itself is JAX (``key`` in, arrays out), so ``vmap`` over keys works.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.contact.candidates import contact_candidates
from momobs_jax.robots.robot import Robot

#: arm7's links that the issue's pushes hit (links 3-7: 3 to 7 joints in their chains)
ARM7_PUSHED = ("link3", "link4", "link5", "link6", "link7")


class Contacts(NamedTuple):
    """``N`` contacts (leading axis ``N``), each held over ``[onset, onset + duration)``.

    Attributes:
      body: ``(N,)`` the link's body id.
      point: ``(N, 3)`` the point, in the link's frame (m).
      normal: ``(N, 3)`` the outward surface normal there, in the link's frame (unit).
      force: ``(N, 3)`` the force on the robot, in the link's frame (N): inside the cone
        ``|f_t| <= friction (-f . normal)``.
      onset: ``(N,)`` s; duration: ``(N,)`` s.
    """

    body: jax.Array
    point: jax.Array
    normal: jax.Array
    force: jax.Array
    onset: jax.Array
    duration: jax.Array


def _interval(name, value, low=0.0):
    lo, hi = (float(v) for v in value)
    if not (np.isfinite(lo) and np.isfinite(hi) and low <= lo <= hi):
        raise ValueError(f"{name} must be (low, high) with {low:g} <= low <= high, got {value!r}")
    return lo, hi


def random_contacts(robot: Robot, key, n: int, *, bodies=None, magnitude=(10.0, 30.0),
                    friction: float = 0.3, duration=(0.2, 0.4), onset=(0.05, 0.1),
                    spacing: float = 0.003) -> Contacts:  # fmt: skip
    """``n`` random contacts on ``robot``'s links.

    The link and point are uniform over the surface points of ``bodies`` (each link in
    proportion to its area); the direction makes an angle with the inward normal uniform in
    ``[0, atan(friction)]``, in a uniform tangent direction; magnitude, onset and duration are
    uniform in their ranges.

    Args:
      robot: the robot.
      key: a JAX PRNG key.
      n: how many contacts (>= 1).
      bodies: link names (default: every moving link with geometry).
      magnitude: force range (N); friction: the cone's coefficient (>= 0); duration, onset:
        ranges (s).
      spacing: the spacing of the surface points drawn from (m).

    Raises:
      ValueError: ``n`` not a whole number >= 1, an empty or inverted range, an unknown body.

    Example:
      >>> import jax
      >>> import momobs_jax as mo
      >>> arm = mo.load_robot("arm7")
      >>> c = random_contacts(arm, jax.random.PRNGKey(0), 64, bodies=ARM7_PUSHED)
      >>> c.force.shape, bool(np.all(np.linalg.norm(c.force, axis=1) >= 10.0))
      ((64, 3), True)
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a whole number >= 1, got {n!r}")
    mag, dur, on = (_interval(k, v) for k, v in (("magnitude", magnitude), ("duration", duration),
                                                 ("onset", onset)))  # fmt: skip
    if not (np.isfinite(friction) and friction >= 0):
        raise ValueError(f"friction must be a number >= 0, got {friction!r}")
    pool = contact_candidates(robot, spacing, bodies)
    ranges = jnp.array([mag, dur, on], dtype=jnp.result_type(float))
    return _draw(key, jnp.asarray(pool.body), jnp.asarray(pool.point), jnp.asarray(pool.normal),
                 ranges, float(np.arctan(friction)), n)  # fmt: skip


@partial(jax.jit, static_argnums=6)
def _draw(key, body, point, normal, ranges, max_angle, n):
    k = jax.random.split(key, 6)
    i = jax.random.randint(k[0], (n,), 0, body.shape[0])
    nu = normal[i]
    # a tangent: any vector not along nu, made orthogonal to it, turned by a uniform angle
    helper = jnp.where(jnp.abs(nu[:, :1]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    t1 = jnp.cross(nu, helper)
    t1 /= jnp.linalg.norm(t1, axis=1, keepdims=True)
    t2 = jnp.cross(nu, t1)
    phi = jax.random.uniform(k[1], (n, 1), maxval=2 * jnp.pi)
    theta = jax.random.uniform(k[2], (n, 1), maxval=max_angle)
    d = -jnp.cos(theta) * nu + jnp.sin(theta) * (jnp.cos(phi) * t1 + jnp.sin(phi) * t2)
    (m0, m1), (d0, d1), (o0, o1) = ranges
    m = jax.random.uniform(k[3], (n, 1), minval=m0, maxval=m1)
    return Contacts(
        body[i], point[i], nu, m * d,
        jax.random.uniform(k[4], (n,), minval=o0, maxval=o1),
        jax.random.uniform(k[5], (n,), minval=d0, maxval=d1),
    )  # fmt: skip
