"""Constant joint-torque offsets (a torque sensor's bias): identified from a log where the
robot holds still or its friction is known, and re-estimated online while it is known to be
free (docs/logs.md, "Offsets").

The offset is :class:`~momobs_jax.logs.FrictionModel`'s ``offset`` (the constant term of
``f``); a friction fit identifies it with the friction (:func:`identify_friction`,
:func:`~momobs_jax.logs.payload.identify_payload`). Without friction to fit, the windowed
momentum balance of :mod:`momobs_jax.logs.friction` less a known friction ``f_0`` is

    p[k+N] - p[k] - dt sum_j (tau_j + beta_j + f_0(qd_j)) = dt N o + noise

so ``o`` is the windows' mean over ``dt N`` and its standard error their spread over
``dt N sqrt(W)``.

Online, the same balance is accumulated sample by sample while a ``free`` flag holds on two
consecutive samples (a pure ``init`` / ``update`` pair over a NamedTuple state, jit-able,
as the observers are):

    num_k = lam num_{k-1} + (p_k - p_{k-1} - dt (tau_{k-1} + beta_{k-1}))
    den_k = lam den_{k-1} + dt,            o_k = num_k / den_k

``lam = 1``: the mean unexplained torque over every free sample so far, which over one free
stretch ``[a, b]`` is ``(p_b - p_a - dt sum_{a}^{b-1} (tau + beta)) / (dt (b - a))``
exactly; ``lam = exp(-dt / horizon)``: an exponential window of ``horizon`` seconds, which
follows a drifting bias. While not free, ``num`` and ``den`` hold.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.logs.friction import (
    FrictionModel,
    _structured,
    balance_windows,
    friction_torque,
    window_sums,
)
from momobs_jax.logs.joint_log import JointLog, LogWarning, check_robot_order
from momobs_jax.observers.inputs import ObserverInput


class OffsetFit(NamedTuple):
    """:func:`identify_offsets`' result.

    Attributes:
      model: the friction given (or none) with these offsets: what :func:`compensate` takes.
      offset: ``(n,)`` N·m; stderr: ``(n,)`` their standard errors.
      residual_std: ``(n,)`` the windows' spread as a torque (N·m).
      windows: how many windows; window: samples per window.
    """

    model: FrictionModel
    offset: np.ndarray
    stderr: np.ndarray
    residual_std: np.ndarray
    windows: int
    window: int


def identify_offsets(
    log: JointLog, robot, *, mask=None, window: int = 20, friction: FrictionModel | None = None
) -> OffsetFit:
    """Identify constant joint-torque offsets alone (module doc): on a log holding still, or
    moving with ``friction`` known.

    Args:
      log: a uniform log with velocities, joints in ``robot``'s order.
      mask: ``(T,)`` True on contact-free samples (default: all).
      window: samples per window (on a log holding still, longer windows do as well).
      friction: a known friction (its own offsets ignored), compensated first.

    Returns:
      an :class:`OffsetFit`. Where the residual varies with the velocity beyond its noise (the
      log moves and its friction is unknown), a :class:`~momobs_jax.logs.LogWarning` says to
      identify the friction with them.
    """
    check_robot_order(log, robot, "identify_offsets")
    bal = balance_windows(log, robot, mask, window, 2, "the offsets fit")
    n = log.n
    y = bal.y
    base = FrictionModel.zeros(n) if friction is None else friction
    if friction is not None:
        known = friction._replace(offset=np.zeros(n))
        y = y - bal.dt * window_sums(friction_torque(known, bal.qd), window)[bal.starts]
    span = bal.dt * window
    per = y / span  # each window's mean unexplained torque
    offset = per.mean(axis=0)
    spread = per.std(axis=0, ddof=1)
    stderr = spread / np.sqrt(per.shape[0])
    # a joint whose windows' mean velocities stay below 1e-3 rad/s holds still (noise)
    moving = [log.joints[j] for j in range(n) if np.max(np.abs(bal.v_mean[:, j])) > 1e-3
              and _structured(per[:, j] - offset[j], bal.v_mean[:, j])]  # fmt: skip
    if moving:
        warnings.warn(
            f"the offsets of joint(s) {moving} vary with the velocity beyond their noise: the "
            "log moves and its friction is not compensated; identify the friction with them "
            "(identify_friction) or pass friction=",
            LogWarning,
            stacklevel=2,
        )
    model = base._replace(offset=offset)
    return OffsetFit(model, offset, stderr, spread, int(per.shape[0]), window)


class OffsetState(NamedTuple):
    """The online offset estimator's state (module doc): ``num`` ``(n,)`` N·m·s, ``den`` ()
    s, the previous sample's ``p`` and ``tau + beta``, whether it was ``free``, and the
    ``prior`` offset returned until a free step has been seen."""

    num: jax.Array
    den: jax.Array
    p: jax.Array
    drive: jax.Array
    free: jax.Array
    prior: jax.Array


def offsets_init(first: ObserverInput, free=False, prior=None) -> OffsetState:
    """The state at sample 0 (rows of ``first``: ``(n,)``); ``prior`` the offset to return
    before any free step (default 0)."""
    p = jnp.asarray(first.p)
    prior = jnp.zeros_like(p) if prior is None else jnp.asarray(prior, p.dtype)
    return OffsetState(jnp.zeros_like(p), jnp.zeros((), p.dtype), p,
                       jnp.asarray(first.tau) + jnp.asarray(first.beta),
                       jnp.asarray(free, bool), prior)  # fmt: skip


def offsets_update(state: OffsetState, x: ObserverInput, free, dt, forget=1.0):
    """Consume sample ``k`` (rows ``(n,)`` of ``x``, ``free`` a bool: contact-free now);
    return the next state and the offset estimate at ``k`` (module doc). ``forget`` is
    ``lam`` (1: a running mean; ``exp(-dt / horizon)``: a window of ``horizon`` s).

    The ``tau`` of ``x`` is the torque without the offsets being estimated (friction may be
    compensated in it): feeding the compensated one back would estimate the remaining error.
    """
    free = jnp.asarray(free, bool)
    both = free & state.free
    inc = x.p - state.p - dt * state.drive
    lam = jnp.asarray(forget, state.den.dtype)
    num = jnp.where(both, lam * state.num + inc, state.num)
    den = jnp.where(both, lam * state.den + dt, state.den)
    seen = den > 0
    offset = jnp.where(seen, num / jnp.where(seen, den, 1.0), state.prior)
    new = OffsetState(num, den, x.p, x.tau + x.beta, free, state.prior)
    return new, offset


@jax.jit
def _scan(inputs: ObserverInput, free, dt, forget, prior):
    first = jax.tree.map(lambda a: a[0], inputs)
    state = offsets_init(first, free[0], prior)
    rest = jax.tree.map(lambda a: a[1:], inputs)

    def step(s, xs):
        x, f = xs
        return offsets_update(s, x, f, dt, forget)

    _, out = jax.lax.scan(step, state, (rest, free[1:]))
    return jnp.concatenate([prior[None], out], axis=0)


def online_offsets(inputs: ObserverInput, free, dt: float, horizon: float | None = None,
                   prior=None) -> jax.Array:  # fmt: skip
    """The online estimate at every sample: :func:`offsets_update` scanned over ``inputs``
    ``(T, n)`` with ``free`` ``(T,)`` (True: known contact-free), ``(T, n)``.

    Args:
      horizon: the window (s) of exponential forgetting; None: a running mean.
      prior: the offset before the first free step, ``(n,)`` (default 0).
    """
    free = jnp.asarray(free, bool)
    T, n = jnp.shape(inputs.p)
    if free.shape != (T,):
        raise ValueError(f"free must be (T,) = ({T},) booleans, got shape {free.shape}")
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt!r}")
    if horizon is not None and not horizon > 0:
        raise ValueError(f"horizon must be > 0 s (or None: a running mean), got {horizon!r}")
    dtype = jnp.result_type(inputs.p)
    forget = 1.0 if horizon is None else float(np.exp(-dt / horizon))
    prior = jnp.zeros(n, dtype) if prior is None else jnp.asarray(prior, dtype)
    return _scan(inputs, free, jnp.asarray(dt, dtype), jnp.asarray(forget, dtype), prior)
