"""Metrics of an estimate against ground truth: pure, ``jit``/``vmap``-able functions.

Conventions: a signal is one joint's ``(T,)`` series (``vmap`` over joints, seeds, gain sets
at the edge); ``t`` the ``(T,)`` sample times in s; a ``mask`` is ``(T,)`` (bool or 0/1),
selecting the samples a metric looks at (after a settling window, contact-free windows...).
Times that are never reached are ``inf``; statistics of an empty mask are ``nan``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax._types import (
    GainLeaf,
    Index,
    JointVector,
    Mask,
    Number,
    Numbers,
    RunMask,
    RunPeaks,
    Runs,
    Scalar,
    Series,
    Signal,
    Thresholds,
    Values,
)


def _weights(mask, like):
    return jnp.asarray(mask, dtype=jnp.result_type(like, jnp.float32))


# --- masked means (the one place they are written: metrics, observe_stats, the tuning loss) --
def mean_of(total: Values, count: Values, empty=jnp.nan) -> Numbers:
    """The mean of a masked sum: ``total / count``, and ``empty`` where ``count`` is 0.

    ``empty=None`` returns ``total / max(count, 1)`` everywhere instead (the sum itself for an
    empty mask: 0 for finite values, no ``where``), what the tuning loss and
    :func:`momobs_jax.stats_metrics` use. ``total`` and ``count`` broadcast.

    Example:
      >>> float(mean_of(6.0, 4.0)), float(mean_of(0.0, 0.0)), float(mean_of(0.0, 0.0, None))
      (1.5, nan, 0.0)
    """
    mean = jnp.asarray(total) / jnp.maximum(count, 1)
    return mean if empty is None else jnp.where(count > 0, mean, empty)


def masked_mean(x: Values, mask: Values, axis=None, empty=jnp.nan) -> Numbers:
    """``sum(x * mask) / sum(mask)`` over ``axis`` (all by default): the mean of the samples
    a 0/1 (or bool) ``mask`` selects, ``empty`` for an empty mask (see :func:`mean_of`).
    ``mask`` broadcasts against ``x``; its sum is over ``axis`` of the mask as given.

    Example:
      >>> import jax.numpy as jnp
      >>> float(masked_mean(jnp.array([1.0, 2.0, 3.0, 10.0]), jnp.array([1, 1, 1, 0])))
      2.0
    """
    w = _weights(mask, x)
    return mean_of(jnp.sum(x * w, axis), jnp.sum(w, axis), empty)


# --- accuracy -------------------------------------------------------------------------
def rmse(estimate: Signal, truth: Signal, mask: Mask) -> Number:
    """Root-mean-square error ``sqrt(mean((est - truth)^2))`` over the masked samples.

    Example:
      A sine estimated 1.0 too high for 0.5 s, then 0.1 too high: over the second half the
      RMSE is the offset.

      >>> import jax.numpy as jnp
      >>> t = jnp.arange(1000) * 1e-3; truth = jnp.sin(2 * jnp.pi * t)
      >>> estimate = truth + jnp.where(t < 0.5, 1.0, 0.1)
      >>> late, all_ = t >= 0.5, t >= 0  # sqrt(0.5 * 1.0**2 + 0.5 * 0.1**2) = 0.7106
      >>> round(float(rmse(estimate, truth, late)), 6), round(float(rmse(estimate, truth, all_)), 4)
      (0.1, 0.7106)
    """
    return jnp.sqrt(masked_mean((estimate - truth) ** 2, mask))


def peak_error(estimate: Signal, truth: Signal, mask: Mask) -> Number:
    """Largest absolute error ``max |est - truth|`` over the masked samples."""
    err = jnp.where(jnp.asarray(mask, bool), jnp.abs(estimate - truth), -jnp.inf)
    return jnp.where(jnp.any(jnp.asarray(mask, bool)), jnp.max(err), jnp.nan)


def lag(estimate: Signal, truth: Signal, dt: Scalar, max_lag: int) -> Number:
    """Delay of the estimate behind the truth (s): the shift ``L`` in ``0..max_lag`` samples
    that maximises the cross-correlation ``sum_k (truth_k - mean)(est_{k+L} - mean)``.
    ``max_lag`` is static (an int)."""
    a = truth - jnp.mean(truth)
    b = estimate - jnp.mean(estimate)
    n = truth.shape[0]

    def corr(L):
        shifted = jnp.roll(b, -L)  # shifted[k] = b[k + L]
        valid = jnp.arange(n) < n - L
        return jnp.sum(jnp.where(valid, a * shifted, 0.0))

    c = jax.vmap(corr)(jnp.arange(max_lag + 1))
    return jnp.argmax(c) * dt


# --- noise ----------------------------------------------------------------------------
def noise_std(estimate: Signal, mask: Mask) -> Number:
    """Standard deviation of the estimate in the masked (contact-free) samples.

    Example:
      >>> import jax.numpy as jnp
      >>> k = jnp.arange(1000); estimate = 3.0 + 0.5 * (-1.0) ** k  # 3 +- 0.5, alternating
      >>> float(noise_std(estimate, k < 500))
      0.5
    """
    mean = masked_mean(estimate, mask)
    return jnp.sqrt(masked_mean((estimate - mean) ** 2, mask))


def noise_peak_to_peak(estimate: Signal, mask: Mask) -> Number:
    """``max - min`` of the estimate in the masked (contact-free) samples."""
    m = jnp.asarray(mask, bool)
    hi = jnp.max(jnp.where(m, estimate, -jnp.inf))
    lo = jnp.min(jnp.where(m, estimate, jnp.inf))
    return jnp.where(jnp.any(m), hi - lo, jnp.nan)


def masked_max_abs(estimate: Signal, mask: Mask) -> Number:
    """``max |est|`` over the masked samples (0 for an empty mask)."""
    return jnp.max(jnp.where(jnp.asarray(mask, bool), jnp.abs(estimate), 0.0))


# --- time to converge, to detect ---------------------------------------------------------
def convergence_time(
    estimate: Signal, t: Signal, target: Scalar, t0: Scalar, band: float = 0.01
) -> Number:
    """Time from ``t0`` after which the estimate stays within ``band * |target|`` of
    ``target`` (a constant): the time of the first sample after the last one outside."""
    outside = (t >= t0) & (jnp.abs(estimate - target) > band * jnp.abs(target))
    return _settle_time(outside, t, t0)


def convergence_time_to(
    estimate: Signal, truth: Signal, t: Signal, t0: Scalar, band: Scalar
) -> Number:
    """Time from ``t0`` after which ``|est - truth| <= band`` (absolute, e.g. N·m) for good."""
    outside = (t >= t0) & (jnp.abs(estimate - truth) > band)
    return _settle_time(outside, t, t0)


def _settle_time(outside, t, t0):
    t = jnp.asarray(t)
    last = t.shape[0] - 1 - jnp.argmax(outside[::-1])  # index of the last sample outside
    converged = ~outside[-1]
    first_inside = jnp.minimum(last + 1, t.shape[0] - 1)
    t_conv = jnp.where(jnp.any(outside), t[first_inside], t0)
    return jnp.where(converged, t_conv - t0, jnp.inf)


def rise_time(
    estimate: Signal, t: Signal, target: Scalar, t0: Scalar, fraction: float = 0.9
) -> Number:
    """Time from ``t0`` until the estimate first reaches ``fraction * target`` (s)."""
    t = jnp.asarray(t)
    reached = (t >= t0) & (estimate * jnp.sign(target) >= fraction * jnp.abs(target))
    k = jnp.argmax(reached)
    return jnp.where(jnp.any(reached), t[k] - t0, jnp.inf)


def peak_to_peak_after(estimate: Signal, t: Signal, t_start: Scalar) -> Number:
    """``max - min`` of the estimate over ``t >= t_start`` (``nan`` if ``t_start`` is inf)."""
    mask = t >= t_start
    hi = jnp.max(jnp.where(mask, estimate, -jnp.inf))
    lo = jnp.min(jnp.where(mask, estimate, jnp.inf))
    return jnp.where(jnp.isfinite(t_start) & jnp.any(mask), hi - lo, jnp.nan)


def crossing_time(estimate: Signal, t: Signal, threshold: Scalar, t0: Scalar) -> Number:
    """First time ``t >= t0`` at which ``|est| > threshold`` (``inf`` if never)."""
    t = jnp.asarray(t)
    above = (t >= t0) & (jnp.abs(estimate) > threshold)
    return jnp.where(jnp.any(above), t[jnp.argmax(above)], jnp.inf)


def detection_delay(
    estimate: Signal, t: Signal, threshold: Scalar, t_onset: Scalar, window: float = jnp.inf
) -> Number:
    """Delay (s) from the contact's onset ``t_onset`` until ``|est|`` first exceeds
    ``threshold``; ``inf`` if not within ``window`` seconds after the onset."""
    d = crossing_time(estimate, t, threshold, t_onset) - t_onset
    return jnp.where(d <= window, d, jnp.inf)


def false_positive_rate(estimate: Signal, threshold: Scalar, mask: Mask) -> Number:
    """Fraction of the masked (contact-free) samples where ``|est| > threshold``."""
    return masked_mean(jnp.abs(estimate) > threshold, mask)


# --- across runs ----------------------------------------------------------------------
def roc(
    quiet_max: RunPeaks, event_max: RunPeaks, thresholds: Thresholds
) -> tuple[Numbers, Numbers]:
    """ROC curve of a threshold detector over runs.

    Args:
      quiet_max: ``(R,)`` per run, ``max |est|`` over its contact-free window.
      event_max: ``(R,)`` per run, ``max |est|`` over its contact window.
      thresholds: ``(K,)``.

    Returns:
      ``(false_positive_rate, true_positive_rate)``, each ``(K,)``: the fraction of runs
      whose quiet window raises an alarm, and of runs whose contact is detected.
    """
    th = jnp.asarray(thresholds)[:, None]
    return jnp.mean(quiet_max[None] > th, axis=1), jnp.mean(event_max[None] > th, axis=1)


def first_joint(estimate: Series, t: Signal, thresholds: GainLeaf, t0: Scalar) -> Index:
    """Collision isolation: the joint whose ``|est|`` crosses its threshold first after
    ``t0`` (``estimate`` ``(T, n)``, ``thresholds`` scalar or ``(n,)``); -1 if none."""
    times = jax.vmap(crossing_time, in_axes=(1, None, 0, None))(
        estimate, t, jnp.broadcast_to(thresholds, (estimate.shape[1],)), t0
    )
    return jnp.where(jnp.isfinite(jnp.min(times)), jnp.argmin(times), -1)


def calibrate_thresholds(estimates: Runs, mask: Mask | RunMask, margin: float = 1.5) -> JointVector:
    """Per-joint collision thresholds from contact-free runs: ``margin`` times the noise
    floor, the largest ``|est|`` seen over all runs and masked samples (what the paper
    does by hand).

    Args:
      estimates: ``(R, T, n)`` estimates of contact-free runs.
      mask: ``(T,)`` or ``(R, T)`` samples to use (e.g. after settling).
      margin: > 1.

    Returns:
      ``(n,)`` thresholds.
    """
    m = jnp.broadcast_to(jnp.asarray(mask, bool), estimates.shape[:2])[..., None]
    return margin * jnp.max(jnp.where(m, jnp.abs(estimates), 0.0), axis=(0, 1))


class OperatingPoint(NamedTuple):
    """A detector's operating characteristic at per-joint thresholds calibrated on
    contact-free runs (:func:`operating_characteristic`); every field ``(Q,)`` over the
    calibration levels unless stated.

    Attributes:
      level: per-joint fraction of contact-free runs allowed above the threshold (0: none).
      thresholds: ``(Q, n)`` the thresholds (N·m), from the grid.
      false_alarm_rate: measured fraction of contact-free runs with an alarm on any joint.
      detection_rate: fraction of event runs detected on any joint.
      delay_median, delay_p90: detection delay (s) over the detected event runs (NaN where
        none is detected); the first joint to cross its threshold counts.
    """

    level: np.ndarray
    thresholds: np.ndarray
    false_alarm_rate: np.ndarray
    detection_rate: np.ndarray
    delay_median: np.ndarray
    delay_p90: np.ndarray


def operating_characteristic(quiet_max, delays, grid, levels=None) -> OperatingPoint:
    """Detection delay against false-alarm rate, at thresholds calibrated per joint.

    For each level ``q``, joint ``j``'s threshold is the smallest ``grid`` value that at most a
    fraction ``q`` of the contact-free runs exceed (``q = 0``: above every run's largest
    ``|estimate|``); an event run's delay is the first crossing over the joints, each at its
    own threshold. Numpy, over a study's stored metrics (``quiet_max`` of contact-free runs,
    ``delay@threshold`` of event runs at the grid's thresholds).

    Args:
      quiet_max: ``(R0, n)`` largest ``|estimate|`` of each contact-free run and joint.
      delays: ``(R1, n, K)`` detection delay (s, inf: not detected) of each event run and
        joint at each grid threshold.
      grid: ``(K,)`` thresholds (N·m), increasing.
      levels: ``(Q,)`` calibration levels in [0, 1) (default: 0, then 1/R0 to 1/2
        geometrically).

    Returns:
      :class:`OperatingPoint`.
    """
    quiet_max, delays, grid = (np.asarray(a, float) for a in (quiet_max, delays, grid))
    if grid.ndim != 1 or np.any(np.diff(grid) <= 0):
        raise ValueError("grid must be a 1-D array of increasing thresholds")
    R0, n = quiet_max.shape
    if delays.shape[1:] != (n, grid.size):
        raise ValueError(
            f"delays must be (runs, {n}, {grid.size}) for {n} joints and {grid.size} grid "
            f"thresholds, got {delays.shape}"
        )
    if levels is None:
        levels = np.concatenate([[0.0], np.geomspace(1.0 / R0, 0.5, 10)])
    levels = np.asarray(levels, float)
    above = (quiet_max[:, :, None] > grid).mean(axis=0)  # (n, K): runs over each threshold
    ok = above[None] <= levels[:, None, None] + 1e-12  # (Q, n, K)
    k = np.where(ok.any(-1), ok.argmax(-1), grid.size - 1)  # (Q, n): the first grid value
    thresholds = grid[k]
    alarm = (quiet_max[None] > thresholds[:, None, :]).any(-1).mean(-1)
    first = np.take_along_axis(delays[None], k[:, None, :, None], axis=-1)[..., 0].min(-1)
    detected = np.isfinite(first)
    median, p90 = np.full(levels.size, np.nan), np.full(levels.size, np.nan)
    for i in np.nonzero(detected.any(-1))[0]:  # levels (a dozen), not runs
        median[i], p90[i] = np.percentile(first[i][detected[i]], [50, 90])
    return OperatingPoint(levels, thresholds, alarm, detected.mean(-1), median, p90)


def stats_metrics(stats, track, quiet, onset_start: int | None, dt) -> dict:
    """The sums of :func:`momobs_jax.observe_stats` (its :class:`momobs_jax.Stats`) as metrics,
    per gain set (and seed) and joint: ``rmse`` (tracking), ``noise_std`` (quiet
    window), ``delay`` (s from ``onset_start`` to the first detection, inf if none),
    ``false_alarm`` (fraction of quiet samples above the threshold). ``track``/``quiet``
    are the weights given to :func:`observe_stats` (``(T,)``); a metric whose sums were left
    out (``statistics=...``) is absent."""
    n_track, n_quiet = jnp.sum(jnp.asarray(track)), jnp.sum(jnp.asarray(quiet))
    T = jnp.asarray(track).shape[-1]
    out = {}
    if stats.sse is not None:
        out["rmse"] = jnp.sqrt(mean_of(stats.sse, n_track, None))
    if stats.quiet_s is not None and stats.quiet_ss is not None:
        mean = mean_of(stats.quiet_s, n_quiet, None)  # the sums were accumulated in the loop
        out["noise_std"] = jnp.sqrt(
            jnp.maximum(mean_of(stats.quiet_ss, n_quiet, None) - mean**2, 0.0)
        )
    if stats.alarms is not None:
        out["false_alarm"] = mean_of(stats.alarms, n_quiet, None)
    if onset_start is not None and stats.first is not None:
        out["delay"] = jnp.where(stats.first < T, (stats.first - onset_start) * dt, np.inf)
    return out
