"""Input validation shared by the observers and the robot functions.

Shape and dtype checks run at trace time (they cost nothing inside ``jit``). Value checks
(NaN/inf, positivity) need concrete numbers: they run when the value is concrete (eager
calls) and are skipped on tracers; ``debug=True`` in :func:`momobs_jax.observe` adds them
inside compiled code through a host callback.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True where ``x`` holds a value now (not an abstract tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` holds NaN or inf."""
    if is_concrete(x):
        a = np.asarray(x)
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))
            raise ValueError(
                f"{name} contains NaN or inf (first at index {tuple(bad[0].tolist())} of shape "
                f"{a.shape}); clean or interpolate the signal before observing it"
            )


def check_positive(name: str, x) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` is not finite and > 0 everywhere."""
    if is_concrete(x):
        a = np.asarray(x)
        if not np.all(np.isfinite(a)) or not np.all(a > 0):
            raise ValueError(f"{name} must be finite and > 0 everywhere, got {a!r}")


def check_float_dtype(name: str, x) -> None:
    """Raise ``TypeError`` if ``x`` is not a floating-point array."""
    dtype = np.dtype(x.dtype) if hasattr(x, "dtype") else np.result_type(x)
    if not np.issubdtype(dtype, np.floating):
        raise TypeError(f"{name} must be a floating-point array, got dtype {dtype}")
