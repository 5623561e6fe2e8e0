"""The tuning loss over a batch of scenarios x noise seeds (vmapped)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax import metrics
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.registry import observer_spec
from momobs_jax.observers.rollout import observe
from momobs_jax.observers.stats import observe_stats


class Batch(NamedTuple):
    """Observer inputs and ground truth of ``B`` runs, computed once and shared by every
    gain set (dynamics are never recomputed per gain set).

    Attributes:
      inputs: ``ObserverInput`` with ``(B, T, n)`` leaves.
      tau_ext: ``(B, T, n)`` ground truth.
      track: ``(B, T)`` 1 where tracking counts (after the settling window), else 0.
      quiet: ``(B, T)`` 1 in contact-free windows (for the estimate-noise term), else 0.
      onset: ``(B, T)`` 1 in detection windows just after contact onsets, else 0.
    """

    inputs: ObserverInput
    tau_ext: jax.Array
    track: jax.Array
    quiet: jax.Array
    onset: jax.Array


class LossWeights(NamedTuple):
    """``loss = tracking MSE + noise * quiet-window mean square + delay * detection term``.

    ``delay`` weights a detection-delay surrogate: the mean square shortfall of ``|tau^|``
    below ``threshold`` where ``|tau_e| > threshold`` inside the onset windows (a late
    detection keeps ``|tau^|`` below the threshold longer)."""

    noise: float = 1.0
    delay: float = 0.0
    threshold: float = 3.0


DEFAULT_WEIGHTS = LossWeights()
UNSTABLE_LOSS = 1e30


#: samples per loop iteration of the tuner's rollouts on a GPU (a loop iteration there costs
#: a few microseconds whatever it holds; the CPU keeps 1)
GPU_UNROLL = 8


def _estimates(gains, batch: Batch, dt, smoothing, discretization="explicit"):
    unroll = GPU_UNROLL if jax.default_backend() == "gpu" else 1

    def one(x):
        return observe(gains, x, dt, smoothing=smoothing, discretization=discretization,
                       unroll=unroll)  # fmt: skip

    return jax.vmap(lambda x: one(x).tau_ext)(batch.inputs)


def _terms(est, batch: Batch, weights: LossWeights):
    def mean(x, mask):  # per joint over runs and samples; an empty window adds 0
        return metrics.masked_mean(x, mask, axis=(0, 1), empty=None)

    track = mean((est - batch.tau_ext) ** 2, batch.track[..., None])  # (n,)
    noise = mean(est**2, batch.quiet[..., None])
    hit = (jnp.abs(batch.tau_ext) > weights.threshold) * batch.onset[..., None]
    delay = mean(jax.nn.relu(weights.threshold - jnp.abs(est)) ** 2, hit)
    return track, noise, delay


STABILITY_WEIGHT = 10.0


def euler_penalty(gains, dt):
    """``sum relu(dt S2 / T2 - 0.9)``: explicit Euler of the SOSML's linear part is stable
    only for ``dt S2 < T2`` (``momobs_jax.observers.stability``); Theorem 1 pushes ``S2`` above a
    multiple of ``T2^2``, so the tuner is kept inside with a 10 % margin. 0 for gains without
    that linear part (the SOSM, the first order)."""
    if not observer_spec(gains).linear:
        return 0.0
    return jnp.sum(jax.nn.relu(dt * gains.S2 / gains.T2 - 0.9))


def _total(est, gains, batch: Batch, dt, weights: LossWeights, discretization):
    """The summed loss of estimates ``est`` and its per-joint terms."""
    terms = _terms(est, batch, weights)
    track, noise, delay = terms
    total = jnp.sum(track + weights.noise * noise + weights.delay * delay)
    if discretization == "explicit":
        total = total + STABILITY_WEIGHT * euler_penalty(gains, dt)
    return total, terms


def loss(
    gains,
    batch: Batch,
    dt,
    weights: LossWeights = DEFAULT_WEIGHTS,
    smoothing=1e-3,
    discretization: str = "explicit",
):
    """Scalar loss of one gain set (per-joint gains; summed over joints), plus
    ``STABILITY_WEIGHT * euler_penalty`` for the explicit form (backward Euler is stable for
    any gains; it is continuous, so ``smoothing`` does not apply to it)."""
    est = _estimates(gains, batch, dt, smoothing, discretization)
    total, _ = _total(est, gains, batch, dt, weights, discretization)
    # gains that Theorem 1 allows can still be unstable in discrete time (S2 dt^2, T2 dt
    # large): such a rollout overflows; give it a large finite loss (its gradient is
    # zeroed by the optimiser) rather than NaN
    return jnp.where(jnp.isfinite(total), total, UNSTABLE_LOSS)


def stats_loss(gains, batch: Batch, dt, weights: LossWeights = DEFAULT_WEIGHTS, smoothing=1e-3,
               discretization: str = "explicit", fused=None, block="auto"):  # fmt: skip
    """:func:`loss` of ``B`` gain sets at once (gain leaves ``(B, n)``; returns ``(B,)``),
    through :func:`momobs_jax.observe_stats`: the estimates are never stored, the kernel
    runs on a GPU (``fused``), and ``jax.grad`` takes the observer's forward sensitivities
    (tangents carried in the loop, memory O(gain sets), no reverse-mode tape). The same
    value as :func:`loss` per gain set (to rounding); no detection-delay term. ``block``:
    the kernel's shape, as :func:`momobs_jax.observe_stats` takes it (``"auto"``, default:
    8 gain sets x 1 warp per program with the rows loaded ahead when differentiated: the
    tuning step in 1.4 ms against 3.6 ms with 128 x 4 on an H100, benchmarks/RESULTS.md).

    Raises:
      ValueError: ``weights.delay`` is not 0 (that term needs per-joint onset masks; use
        :func:`loss`).
    """
    if weights.delay != 0:
        raise ValueError(
            f"stats_loss has no detection-delay term: weights.delay must be 0, got "
            f"{weights.delay!r} (use momobs_jax.tuning.loss.loss, reverse-mode gradients)"
        )
    st = observe_stats(gains, batch.inputs, batch.tau_ext, batch.track, batch.quiet, dt,
                          statistics=("sse", "quiet_ss"), smoothing=smoothing, fused=fused,
                          discretization=discretization, block=block)  # fmt: skip
    assert st.sse is not None and st.quiet_ss is not None  # the two asked for
    track = metrics.mean_of(jnp.sum(st.sse, 0), jnp.sum(batch.track), None)  # (B, n)
    noise = metrics.mean_of(jnp.sum(st.quiet_ss, 0), jnp.sum(batch.quiet), None)
    total = jnp.sum(track + weights.noise * noise, axis=-1)
    if discretization == "explicit":
        total = total + STABILITY_WEIGHT * jax.vmap(euler_penalty, (0, None))(gains, dt)
    return jnp.where(jnp.isfinite(total), total, UNSTABLE_LOSS)


def joint_losses(
    gains,
    batch: Batch,
    dt,
    weights: LossWeights = DEFAULT_WEIGHTS,
    discretization: str = "explicit",
):
    """The exact observer's loss of each joint, ``(n,)`` (the loss is a sum over joints: each
    joint's observer sees its own inputs only), without the Euler penalty; non-finite (an
    unstable observer) as :data:`UNSTABLE_LOSS`. ``jax.vmap`` it over gain sets."""
    est = _estimates(gains, batch, dt, None, discretization)
    track, noise, delay = _terms(est, batch, weights)
    total = track + weights.noise * noise + weights.delay * delay
    return jnp.where(jnp.isfinite(total), total, UNSTABLE_LOSS)


_STATIC = ("dt", "weights", "discretization")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _exact_total(gains, batch: Batch, dt, weights: LossWeights, discretization):
    """:func:`evaluate`'s numbers, compiled once per gain type, batch shape and settings
    (each tuning run evaluates many gain sets on one batch)."""
    est = _estimates(gains, batch, dt, None, discretization)
    return _total(est, gains, batch, dt, weights, discretization)


_loss = jax.jit(loss, static_argnames=(*_STATIC, "smoothing"))


def static_settings(dt, weights) -> tuple[float, LossWeights]:
    """``dt`` and ``weights`` as hashable Python floats (the compiled programs' settings)."""
    return float(dt), LossWeights(*(float(w) for w in weights))


def jitted_loss(gains, batch: Batch, dt, weights: LossWeights = DEFAULT_WEIGHTS,
                smoothing=1e-3, discretization: str = "explicit"):  # fmt: skip
    """:func:`loss` compiled once per gain type, batch shape and settings."""
    return _loss(gains, batch, *static_settings(dt, weights), smoothing, discretization)


def evaluate(
    gains, batch: Batch, dt, weights: LossWeights = DEFAULT_WEIGHTS, discretization="explicit"
) -> dict:
    """Metrics of the *exact* observer (no smoothing): the loss and its parts, per joint
    RMSE after settling and estimate-noise std in quiet windows."""
    total, (track, noise, delay) = _exact_total(gains, batch, *static_settings(dt, weights),
                                                discretization)  # fmt: skip
    return {
        "loss": float(total),
        "rmse": [float(x) for x in jnp.sqrt(track)],
        "noise_std": [float(x) for x in jnp.sqrt(noise)],
        "delay_term": [float(x) for x in delay],
    }
