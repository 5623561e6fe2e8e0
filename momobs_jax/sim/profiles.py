"""External-force profiles: pure functions of time ``t`` (s), vmap-able, jit-able.

Each returns the signal at ``t`` (same shape as ``t``) and, in its docstring, its Lipschitz
constant (the largest slope), which bounds ``delta2`` of Theorem 1 (docs/theory.md).
"""

from __future__ import annotations

import jax.numpy as jnp


def step(t, t0, amplitude):
    """``amplitude`` from ``t0`` on (not Lipschitz: an infinite slope at ``t0``)."""
    return jnp.where(t >= t0, amplitude, 0.0) * jnp.ones_like(t)


def ramp(t, t0, slope, t1=jnp.inf):
    """0 before ``t0``, then rising with ``slope`` until ``t1``, then held. Lipschitz: |slope|."""
    return slope * (jnp.clip(t, t0, t1) - t0)


def sine(t, amplitude, freq, phase=0.0):
    """``amplitude sin(2 pi freq t + phase)``. Lipschitz: ``2 pi freq |amplitude|``."""
    return amplitude * jnp.sin(2 * jnp.pi * freq * t + phase)


def chirp(t, amplitude, f0, f1, duration):
    """Linear chirp from ``f0`` to ``f1`` Hz over ``duration``. Lipschitz:
    ``2 pi max(f0, f1) |amplitude|`` (the instantaneous frequency at most ``max(f0, f1)``)."""
    k = (f1 - f0) / duration
    tc = jnp.clip(t, 0.0, duration)
    return amplitude * jnp.sin(2 * jnp.pi * (f0 * tc + 0.5 * k * tc**2))


def smooth_bump(t, t0, width, amplitude):
    """``amplitude sin^2(pi (t - t0) / width)`` on ``[t0, t0 + width]``, 0 elsewhere.
    Lipschitz: ``pi |amplitude| / width``."""
    s = jnp.clip((t - t0) / width, 0.0, 1.0)
    return amplitude * jnp.sin(jnp.pi * s) ** 2


def smooth_bump_lipschitz(width, amplitude):
    """The Lipschitz constant of :func:`smooth_bump`."""
    return jnp.pi * jnp.abs(amplitude) / width


def padded_impact(t, t0, duration, peak):
    """A padded impact: a half-sine force pulse ``peak sin(pi (t - t0) / duration)`` of
    ``duration`` s (10-30 ms for a padded impactor). Lipschitz: ``pi |peak| / duration``."""
    s = (t - t0) / duration
    return jnp.where((s >= 0) & (s <= 1), peak * jnp.sin(jnp.pi * jnp.clip(s, 0, 1)), 0.0)


def mass_spring(t, mass, freq, amplitude, damping_ratio=0.02, g=9.81):
    """Vertical force (N, +z up) that a hanging mass on a spring puts on the point it hangs
    from, held still, after an initial displacement ``amplitude`` (m): the mass's weight
    plus the spring's oscillation, ``-m g - m w^2 A e^(-z w t) cos(w_d t)`` (the paper's first
    experiment: 1.8 and 4.4 Hz). Lipschitz: about ``m w^3 |A|``."""
    w = 2 * jnp.pi * freq
    wd = w * jnp.sqrt(1 - damping_ratio**2)
    osc = amplitude * jnp.exp(-damping_ratio * w * t) * jnp.cos(wd * t)
    return -mass * g - mass * w**2 * osc
