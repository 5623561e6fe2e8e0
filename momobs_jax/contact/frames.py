"""The wrench in a chosen frame: :func:`momobs_jax.wrench` (world axes, at a body's centre of
mass or a site's origin) re-expressed in the axes of the world, the body, the site, or any
other body or site (users ask for the end effector's frame).

A wrench ``[f; m]`` about a fixed point changes frame by rotation only: in frame ``F``
(world rotation ``R_F``), ``[R_F^T f; R_F^T m]``; the point stays the one it was computed at.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.contact._common import cached
from momobs_jax.contact._kinematics import kinematics
from momobs_jax.robots.robot import Robot
from momobs_jax.sim.estimation import damped_wrench

FRAMES = ("world", "body", "site")


def _program(robot: Robot, body: str | None, site: str | None, kind: str, ident: int):
    """The jitted wrench, rotated: one compile per robot, point, frame and shape (cached;
    ``momobs_jax.wrench`` builds a new ``jit`` per call)."""

    def build(s):
        def one(q_, tau_, damping):
            if body is not None:
                J = robot.jacobian(q_, robot.body_id(body))
            else:
                J = robot.site_jacobian(q_, robot.site_id(str(site)))[0]
            w = damped_wrench(J, tau_.astype(J.dtype), damping)
            if kind == "world":
                return w
            d = kinematics(s.model, q_)
            R = (d.xmat if kind == "body" else d.site_xmat)[ident].astype(w.dtype)
            return jnp.concatenate([R.T @ w[:3], R.T @ w[3:]])

        return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))

    return cached(robot, None, f"wrench-{body}-{site}-{kind}-{ident}", build)


def wrench_in_frame(robot: Robot, q, tau_ext, *, body: str | None = None,
                    site: str | None = None, frame: str = "world",
                    damping: float = 1e-3):  # fmt: skip
    """``(T, 6)`` ``[f; m]`` at ``body``'s centre of mass or ``site``'s origin (exactly one),
    :func:`momobs_jax.wrench`'s damped least squares (its step,
    ``sim.estimation.damped_wrench``), in the axes of ``frame``.

    Args:
      robot, q, tau_ext, body, site, damping: as :func:`momobs_jax.wrench` (``q``,
        ``tau_ext`` ``(T, n)``).
      frame: ``"world"``; ``"body"`` (the body's axes; with ``site``, the site's body's) or
        ``"site"`` (the site's axes; with ``site`` only); or ``"body:NAME"`` /
        ``"site:NAME"``, another body's or site's axes.

    Raises:
      ValueError: a frame not of these forms, ``"site"`` without a site, an unknown name,
        not exactly one of ``body``/``site``, shapes that are not ``(T, n)`` alike.
    """
    if (body is None) == (site is None):
        raise ValueError("give exactly one of body= or site= for the wrench's point")
    kind, _, name = frame.partition(":") if isinstance(frame, str) else ("?", "", "")
    if kind not in FRAMES or (name and kind == "world"):
        raise ValueError(f"frame must be 'world', 'body', 'site', 'body:NAME' or 'site:NAME', "
                         f"got {frame!r}")  # fmt: skip
    ident = 0
    if kind != "world" and not name:
        if kind == "site" and site is None:
            raise ValueError("frame='site' needs site=; name one with frame='site:NAME'")
        if kind == "body":
            ident = (robot.body_id(body) if body is not None
                     else int(robot.mj_model.site_bodyid[robot.site_id(str(site))]))  # fmt: skip
        else:
            ident = robot.site_id(str(site))
    elif name:
        ident = robot.body_id(name) if kind == "body" else robot.site_id(name)
    if body is not None:
        robot.body_id(body)  # (a clear error for an unknown one)
    else:
        robot.site_id(str(site))
    q, tau = np.asarray(q, float), np.asarray(tau_ext, float)
    if q.shape != tau.shape or q.ndim != 2 or q.shape[1] != robot.nv:
        raise ValueError(f"q and tau_ext must both be (T, {robot.nv}); got {q.shape} and "
                         f"{tau.shape}")  # fmt: skip
    dtype = jnp.result_type(float)
    return _program(robot, body, site, kind, int(ident))(
        jnp.asarray(q, dtype), jnp.asarray(tau, dtype), damping
    )
