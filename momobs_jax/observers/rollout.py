"""Running an observer over a whole signal: ``rollout`` (one ``lax.scan``) and ``observe``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax._checks import check_number, check_positive
from momobs_jax._types import Validated
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import FirstOrderGains, Gains
from momobs_jax.observers.inputs import ObserverInput, check_inputs
from momobs_jax.observers.nonlinearities import check_eps
from momobs_jax.observers.registry import (
    FIRST_ORDER,
    SLIDING_MODE,
    SLIDING_MODE_IMPLICIT,
    Observer,
    check_gains,
    observer_spec,
)
from momobs_jax.observers.stability import warn_unstable


def rollout(observer: Observer, gains, inputs: ObserverInput, dt, eps=None, unroll: int = 1
            ) -> Estimate:  # fmt: skip
    """Run ``observer`` over every sample of ``inputs`` with one ``lax.scan`` (``unroll``
    steps per loop iteration).

    No validation or casting: :func:`observe` is the checked entry point.
    """
    first = jax.tree_util.tree_map(lambda x: x[0], inputs)
    state = observer.init(gains, first)

    def body(state, x):
        return observer.step(gains, state, x, dt, eps)

    _, out = jax.lax.scan(body, state, inputs, unroll=unroll)
    return out


def _prepare(gains: Gains, n: int, dtype) -> Gains:
    """Cast every gain leaf to the inputs' dtype and broadcast it to ``(n,)``."""
    return type(gains)(*(jnp.broadcast_to(jnp.asarray(g, dtype), (n,)) for g in gains))


def _host_check(gains, inputs, dt, explicit=True):
    """``debug=True``: the eager checks on the values inside compiled code (same messages;
    JAX re-raises them as a ``JaxRuntimeError`` whose last line is the message)."""
    for field, leaf in zip(gains._fields, gains, strict=True):
        check_positive(f"{type(gains).__name__}.{field}", np.asarray(leaf))
    check_inputs(ObserverInput(*(np.asarray(x) for x in inputs)))
    check_positive("dt", np.asarray(dt))
    if explicit:  # backward Euler is stable for any gains > 0
        warn_unstable(gains, np.asarray(dt))


def observe(
    gains: Validated[Gains],
    inputs: Validated[ObserverInput],
    dt,
    *,
    smoothing: Validated[float | None] = None,
    debug: bool = False,
    discretization: Validated[str] = "explicit",
    unroll: int = 1,
) -> Estimate:
    """Estimate the external joint torque with the observer chosen by the gains' type.

    ``FirstOrderGains`` runs eqs. (5)-(6), ``SOSMGains`` eq. (7), ``SOSMLGains`` eq. (10),
    all in explicit Euler at sample period ``dt`` (docs/observers.md). Pure: ``jit``-, ``vmap``-
    (over gain sets and over inputs) and ``grad``-able; the dtype of ``inputs`` is kept.

    Args:
      gains: a gain pytree; each leaf a scalar or ``(n,)``.
      inputs: ``ObserverInput(tau, beta, p)``, each ``(T, n)``.
      dt: sample period in seconds, > 0 (a Python number, or a scalar array).
      smoothing: ``None`` for the exact observer, or the width (N·s) of the smooth
        surrogate used for gradient-based tuning (see
        ``momobs_jax.observers.nonlinearities``). Ignored by the first-order observer, which is
        smooth.
      discretization: ``"explicit"`` (default: explicit Euler, as in the paper) or
        ``"implicit"`` (backward Euler with the set-valued sign, solved exactly per sample:
        no numerical chattering; see ``momobs_jax.observers.implicit``) for the SOSM/SOSML. The
        first-order observer has one form and ignores it; ``smoothing`` is ignored by the
        implicit form, which is continuous.
      debug: also check values (gains > 0, finite inputs, dt > 0) inside ``jit``/``vmap``
        through a host callback; a failed check raises ``jax.errors.JaxRuntimeError``
        whose last line is the eager check's message. Concrete (eager) values are always
        checked, and gains for which explicit Euler diverges at ``dt`` are warned about
        (:class:`momobs_jax.DiscretizationWarning`).
      unroll: samples per iteration of the compiled loop (``lax.scan``'s ``unroll``): the
        same arithmetic; a GPU runs the loop faster unrolled (the tuner's loss uses 8
        there), at a longer compile.

    Returns:
      An :class:`Estimate` with ``tau_ext``, ``p_hat`` and ``p_hat_dot``, each ``(T, n)``.

    Raises:
      TypeError, ValueError: naming the argument to fix (shapes, lengths, values).

    Example:
      A constant 2 N push on the paper's point mass (no gravity, no motor force): its
      momentum is ``p_k = 2 dt k`` (explicit Euler). The first-order estimate follows eq.
      (6)'s closed form ``2 (1 - (1 - K dt)^k)`` and settles on the push; the SOSML's mean
      is the push too, chattering by about ``S1 dt = 0.08`` N in explicit Euler and not at
      all in the implicit form (float32, the inputs' dtype).

      >>> import jax.numpy as jnp, momobs_jax as mo
      >>> dt = 1e-3; p = 2.0 * dt * jnp.arange(2000.0)[:, None]  # (T, n) = (2000, 1)
      >>> x = mo.ObserverInput(tau=0 * p, beta=0 * p, p=p)
      >>> fo = mo.observe(mo.FirstOrderGains(K=25.0), x, dt).tau_ext
      >>> fo.shape, round(float(fo[100, 0]), 4), round(2 * (1 - (1 - 25 * dt) ** 100), 4)
      ((2000, 1), 1.841, 1.841)
      >>> round(float(fo[-1, 0]), 3)
      2.0
      >>> for form in ("explicit", "implicit"):
      ...     e = mo.observe(mo.PAPER_GAINS[1]["SOSML"], x, dt, discretization=form).tau_ext
      ...     e = e[1000:]  # the last second
      ...     print(f"{form}: mean {float(e.mean()):.2f} N, band {float(e.max() - e.min()):.2f} N")
      explicit: mean 2.00 N, band 0.08 N
      implicit: mean 2.00 N, band 0.00 N
    """
    spec = observer_spec(gains)
    _, n = check_inputs(inputs)
    check_gains(gains, n)
    check_positive("dt", dt)
    check_eps(smoothing)
    check_number("unroll", unroll, low=1, integer=True)  # samples per loop iteration
    observer = spec.observer(discretization)  # checks discretization
    if jnp.ndim(dt) != 0:
        raise ValueError(f"dt must be a scalar sample period in seconds, got shape {jnp.shape(dt)}")
    if discretization == "explicit":  # backward Euler is stable for any gains > 0
        warn_unstable(gains, dt)
    if debug:
        explicit = discretization == "explicit"
        check = functools.partial(_host_check, explicit=explicit)
        jax.debug.callback(check, gains, inputs, dt)
    dtype = jnp.result_type(inputs.tau)
    dt = jnp.asarray(dt, dtype)
    gains = _prepare(spec.canonical(gains), n, dtype)
    return rollout(observer, gains, inputs, dt, smoothing, unroll)


__all__ = [
    "FIRST_ORDER",
    "SLIDING_MODE",
    "SLIDING_MODE_IMPLICIT",
    "FirstOrderGains",
    "Observer",
    "observe",
    "rollout",
]
