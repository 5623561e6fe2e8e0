"""Input validation shared by the observers, the robot functions, studies and tuning.

Shape and dtype checks run at trace time (they cost nothing inside ``jit``). Value checks
(NaN/inf, positivity) need concrete numbers: they run when the value is concrete (eager
calls) and are skipped on tracers; ``debug=True`` in :func:`momobs_jax.observe` adds them
inside compiled code through a host callback, with the same messages.

Every message is one line: what is wrong with which argument or key, and what to do.
"""

from __future__ import annotations

import math

import jax
import numpy as np

#: dtypes the observers run in: half precision cannot resolve one sample's momentum change
FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def is_concrete(x) -> bool:
    """True where ``x`` holds a value now (not an abstract tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def show(a) -> str:
    """A short, repr-free rendering of a value for messages (``-0.001``, ``[80.0, -1.0]``)."""
    a = np.asarray(a)
    if a.size > 8:
        return f"an array of shape {a.shape}"
    if a.dtype.kind == "f":  # 7 digits: float32 and float64 read alike
        a = np.asarray([float(f"{v:.7g}") for v in a.ravel()]).reshape(a.shape)
    return str(a.tolist())


def as_numbers(name: str, x) -> np.ndarray:
    """``x`` as a numpy array of numbers; ``TypeError`` naming ``name`` for strings etc."""
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a number or an array of numbers ({err})") from None
    if a.dtype.kind not in "biuf" and a.dtype.name not in ("bfloat16", "float16"):
        raise TypeError(
            f"{name} must be a number or an array of numbers, got {type(x).__name__} {x!r}"
        )
    return a.astype(np.float64) if a.dtype.kind == "V" or a.dtype.name == "bfloat16" else a


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` holds NaN or inf."""
    if is_concrete(x):
        a = as_numbers(name, x)
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))
            raise ValueError(
                f"{name} contains NaN or inf (first at index {tuple(bad[0].tolist())} of shape "
                f"{a.shape}); clean or interpolate the signal before observing it"
            )


def check_positive(name: str, x) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` is not finite and > 0 everywhere."""
    if is_concrete(x):
        a = as_numbers(name, x)
        if not np.all(np.isfinite(a)) or not np.all(a > 0):
            raise ValueError(f"{name} must be finite and > 0 everywhere, got {show(a)}")


def check_float_dtype(name: str, x) -> None:
    """Raise ``TypeError`` if ``x`` is not a float32/float64 array (lists, ints, bfloat16)."""
    if not hasattr(x, "dtype"):
        raise TypeError(
            f"{name} must be an array, got a {type(x).__name__}; convert it with "
            "jnp.asarray(..., jnp.float32) (or float64)"
        )
    dtype = np.dtype(x.dtype)
    if dtype not in FLOAT_DTYPES:
        hint = (
            "half precision cannot resolve one sample's momentum change"
            if dtype.kind in "fV"
            else "integers would truncate the observer's state"
        )
        raise TypeError(
            f"{name} must be a floating-point (float32 or float64) array, got dtype {dtype.name} "
            f"({hint}); "
            "cast it with .astype(jnp.float32)"
        )


def check_number(
    where: str,
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    error: type[Exception] = ValueError,
) -> float | int:
    """A config value: a finite number (``int`` if ``integer``) in the given range.

    ``where`` names the file and key (``"cfg.toml: [study] duration"``); ``error`` is the
    caller's error class (e.g. a config error, a ``ValueError``). Returns the value.
    """
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds):
        what = "an integer" if integer else "a number"
        raise error(f"{where} must be {what}, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise error(f"{where} must be a finite number, got {value!r}")
    bad_low = low is not None and (value <= low if low_open else value < low)
    bad_high = high is not None and (value >= high if high_open else value > high)
    if bad_low or bad_high:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
        raise error(f"{where} must be {' and '.join(x for x in (lo, hi) if x)}, got {value!r}")
    return value
