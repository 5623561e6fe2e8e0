"""The sliding-mode nonlinearities ``sgn(x)`` and ``|x|^1/2 sgn(x)``, exact and smoothed.

Exact (``eps=None``): forward values are exactly ``sign(x)`` and ``sign(x) sqrt|x|``. Their
derivatives are replaced where they do not exist, so that gradients stay finite:
``d sgn/dx = 0`` (as JAX does), and ``d(|x|^1/2 sgn x)/dx = 1/(2 sqrt|x|)`` for ``x != 0`` and
``0`` at ``x = 0`` (a custom JVP; the naive form gives ``inf * 0 = NaN`` at ``p~ = 0``, which
is exactly the observer's first sample). These are the pathwise derivatives of a
discontinuous map: finite, but through chattering unrelated to the slope of a loss.

Smoothed (``eps > 0``, in units of ``x``, i.e. of momentum ``p~``): a surrogate for gradient
based tuning (docs/observers.md),

    sgn(x)            -> tanh(x / eps)
    |x|^1/2 sgn(x)    -> x / sqrt(|x| + eps)

both within ``eps``-relative distance of the exact maps for ``|x| >> eps``. Widths of
1e-4 to 1e-2 N·s gave gradients equal to finite differences to three digits (docs/environment.md);
below 1e-4 they explode again. Always report metrics on the exact observer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_jvp
def sqrt_sign(x):
    """``sign(x) * sqrt(|x|)`` with a finite derivative (0) at ``x = 0``."""
    return jnp.sign(x) * jnp.sqrt(jnp.abs(x))


@sqrt_sign.defjvp
def _sqrt_sign_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    a = jnp.abs(x)
    nonzero = a > 0
    safe = jnp.where(nonzero, a, jnp.ones_like(a))  # double-where: no inf in the unused branch
    slope = jnp.where(nonzero, 0.5 / jnp.sqrt(safe), jnp.zeros_like(a))
    return sqrt_sign(x), slope * t


def sign(x, eps: float | None = None):
    """``sgn(x)``; with ``eps`` its smooth surrogate ``tanh(x / eps)``."""
    if eps is None:
        return jnp.sign(x)
    return jnp.tanh(x / eps)


def root(x, eps: float | None = None):
    """``|x|^1/2 sgn(x)``; with ``eps`` its smooth surrogate ``x / sqrt(|x| + eps)``."""
    if eps is None:
        return sqrt_sign(x)
    return x / jnp.sqrt(jnp.abs(x) + eps)


def check_eps(eps) -> None:
    """``eps`` is configuration: ``None`` or a Python number > 0."""
    if eps is None:
        return
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or not eps > 0:
        raise ValueError(
            f"smoothing must be None (exact observer) or a Python number > 0 in units of "
            f"momentum (N·s), e.g. 1e-3; got {eps!r}"
        )
