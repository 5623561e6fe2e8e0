"""Step-response metrics of an estimate (pure, jit/vmap-able, one signal ``(T,)`` each).

``t`` is the time of each sample (s), ``target`` the value of the step after its onset
``t0``. A metric that is not reached within the signal is ``inf`` (times) or ``nan``
(chattering of a signal that never converged).
"""

from __future__ import annotations

import jax.numpy as jnp


def rise_time(estimate, t, target, t0, fraction: float = 0.9):
    """Time from ``t0`` until the estimate first reaches ``fraction * target`` (s)."""
    reached = (t >= t0) & (estimate * jnp.sign(target) >= fraction * jnp.abs(target))
    k = jnp.argmax(reached)
    return jnp.where(jnp.any(reached), t[k] - t0, jnp.inf)


def convergence_time(estimate, t, target, t0, band: float = 0.01):
    """Time from ``t0`` after which the estimate stays within ``band * |target|`` of ``target``.

    Defined as the time of the first sample after the last one outside the band.
    """
    outside = (t >= t0) & (jnp.abs(estimate - target) > band * jnp.abs(target))
    last = t.shape[0] - 1 - jnp.argmax(outside[::-1])  # index of the last sample outside
    converged = ~outside[-1]
    first_inside = jnp.minimum(last + 1, t.shape[0] - 1)
    t_conv = jnp.where(jnp.any(outside), t[first_inside], t0)
    return jnp.where(converged, t_conv - t0, jnp.inf)


def peak_to_peak_after(estimate, t, t_start):
    """``max - min`` of the estimate over ``t >= t_start`` (``nan`` if ``t_start`` is inf)."""
    mask = t >= t_start
    hi = jnp.max(jnp.where(mask, estimate, -jnp.inf))
    lo = jnp.min(jnp.where(mask, estimate, jnp.inf))
    return jnp.where(jnp.isfinite(t_start) & jnp.any(mask), hi - lo, jnp.nan)
