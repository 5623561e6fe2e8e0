"""A log's contact-free (quiet) stretch: its time ranges (given, or the default rule), their
mask, and detection thresholds calibrated on it for a target false-alarm rate.

The library has no automatic contact-free detector: a stretch is contact-free because the user
knows it. Without one given, the beginning of a log is taken (:func:`default_quiet`), as a
robot is usually at rest or moving freely when logging starts.
"""

from __future__ import annotations

import numpy as np


def default_quiet(duration: float) -> list[tuple[float, float]]:
    """The quiet ranges taken when none are given: the first 20 % of a log lasting
    ``duration`` s, at most 2 s (seconds from the log's start)."""
    return [(0.0, min(0.2 * duration, 2.0))]


def time_mask(t, ranges) -> np.ndarray:
    """``(T,)`` True where ``t`` lies in any ``[start, end)`` of ``ranges`` (seconds)."""
    t = np.asarray(t, np.float64)
    out = np.zeros(t.shape, bool)
    for r in ranges:
        if len(r) != 2 or not r[0] < r[1]:
            raise ValueError(f"a time range must be [start, end) with start < end, got {r!r}")
        out |= (t >= r[0]) & (t < r[1])
    return out


def thresholds_for_rate(estimates, mask, rate: float = 1e-3) -> np.ndarray:
    """Per-joint thresholds with at most a fraction ``rate`` of the masked (contact-free)
    samples above them: the ``(1 - rate)`` quantile of ``|estimate|`` per joint, set midway
    between the largest sample it must pass and the smallest it may leave above, and at least
    8 ulps (of the estimates' float type) above the former, so that a rerun whose estimates
    differ by rounding (a chattering observer's do, by an ulp or two) counts no more samples
    above (pass the estimates in their own float type); ``rate = 0`` (or fewer than
    ``1 / rate`` samples) gives the largest, as :func:`momobs_jax.metrics.calibrate_thresholds`
    with margin 1.

    Args:
      estimates: ``(T, n)`` or ``(R, T, n)`` estimates on contact-free data.
      mask: ``(T,)`` or ``(R, T)`` samples to count.
      rate: the target false-alarm rate per sample, in ``[0, 1)``.
    """
    raw = np.asarray(estimates)
    eps = np.finfo(raw.dtype if raw.dtype.kind == "f" else np.float64).eps
    e = np.abs(raw.astype(np.float64))
    if e.ndim == 2:
        e = e[None]
    m = np.broadcast_to(np.asarray(mask, bool), e.shape[:2])
    if not 0 <= rate < 1:
        raise ValueError(f"rate must be a false-alarm fraction in [0, 1), got {rate!r}")
    x = e[m]  # (N, n)
    if x.shape[0] == 0:
        raise ValueError("the mask selects no contact-free samples to calibrate on")
    k = int(np.floor(rate * x.shape[0]))  # samples allowed strictly above the threshold
    s = np.sort(x, axis=0)[::-1]  # descending
    if k == 0:
        return s[0]
    k = min(k, x.shape[0] - 1)
    # at most k samples above: s[0 .. k-1] (fewer where ties or rounding-level gaps meet)
    return np.maximum(0.5 * (s[k] + s[k - 1]), s[k] * (1 + 8 * eps))
