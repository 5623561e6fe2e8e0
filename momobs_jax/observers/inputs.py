"""Per-sample observer inputs (docs/observers.md)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from momobs_jax._checks import check_finite, check_float_dtype
from momobs_jax._types import Series, Validated


class ObserverInput(NamedTuple):
    """What every momentum observer consumes, one row per sample ``k``.

    All three are evaluated on the *measured* state.

    Attributes:
      tau: ``(T, n)`` known joint torque: motor torque plus MuJoCo's ``qfrc_passive``
        (docs/dynamics.md), N·m or N.
      beta: ``(T, n)`` ``beta = C(q, qd)^T qd - g(q)``, N·m or N.
      p: ``(T, n)`` generalised momentum ``p = M(q) qd``, N·m·s or N·s.
    """

    tau: Series
    beta: Series
    p: Series


def check_inputs(inputs: Validated[ObserverInput]) -> tuple[int, int]:
    """Validate an :class:`ObserverInput` and return ``(T, n)``.

    Shapes and dtypes are checked always (trace time); NaN/inf only where values are
    concrete.

    Raises:
      TypeError: not an ObserverInput, a field that is not a float32/float64 array (a list,
        integers, bfloat16), or mixed dtypes.
      ValueError: a field that is not ``(T, n)``, mismatched shapes, or NaN/inf values.
    """
    if not isinstance(inputs, ObserverInput):
        raise TypeError(
            f"inputs must be a momobs_jax.ObserverInput(tau, beta, p), got "
            f"{type(inputs).__name__}; robots build one with robot.observer_input(q, qd, tau)"
        )
    for field, x in zip(inputs._fields, inputs, strict=True):
        check_float_dtype(f"ObserverInput.{field}", x)
    shapes = {f: jnp.shape(x) for f, x in zip(inputs._fields, inputs, strict=True)}
    for field, shape in shapes.items():
        if len(shape) != 2:
            raise ValueError(
                f"ObserverInput.{field} must be (T, n) = (samples, joints), got shape {shape}; "
                "a single joint is (T, 1), and batches go through jax.vmap"
            )
    if len(set(shapes.values())) != 1:
        raise ValueError(f"ObserverInput fields must all have the same (T, n) shape, got {shapes}")
    dtypes = {jnp.result_type(x) for x in inputs}
    if len(dtypes) != 1:
        raise TypeError(
            f"ObserverInput fields must share one float dtype, got {sorted(map(str, dtypes))}; "
            "cast them all to float32 or all to float64"
        )
    T, n = shapes["tau"]
    if T < 1 or n < 1:
        raise ValueError(f"ObserverInput needs at least one sample and one joint, got {(T, n)}")
    for field, x in zip(inputs._fields, inputs, strict=True):
        check_finite(f"ObserverInput.{field}", x)
    return T, n
