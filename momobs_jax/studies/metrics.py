"""A study's metrics: each named by a typed :class:`MetricKey`, computed per run and joint.

The metric axis of a study's results is labelled by ``str(key)``: ``"rmse"``,
``"delay@3"`` (the detection delay at a 3 N·m threshold), so ``load_study(DIR).sel(
metric="delay@3")`` and ``sel(metric=MetricKey("delay", 3.0))`` read the same values.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax import metrics

#: metrics of every run, without a threshold
PLAIN = ("rmse", "peak_error", "noise_std", "noise_ptp", "quiet_max", "event_max", "lag",
         "convergence_time")  # fmt: skip
#: metrics at each threshold of the study
AT_THRESHOLD = ("delay", "false_positive", "first")


@dataclasses.dataclass(frozen=True, order=True)
class MetricKey:
    """A metric's name and, for detection metrics, its threshold (N·m).

    ``str(MetricKey("delay", 3.0)) == "delay@3"``, ``str(MetricKey("rmse")) == "rmse"``.
    """

    name: str
    threshold: float | None = None

    def __post_init__(self):
        known = PLAIN if self.threshold is None else AT_THRESHOLD
        if self.name not in known:
            raise ValueError(
                f"no metric '{self.name}'"
                + ("" if self.threshold is None else " at a threshold")
                + f"; the metrics are {list(PLAIN)} and, with a threshold, "
                f"{list(AT_THRESHOLD)}"
            )

    def __str__(self) -> str:
        return self.name if self.threshold is None else f"{self.name}@{self.threshold:g}"


def metric_keys(thresholds) -> tuple[MetricKey, ...]:
    """The metric axis of a study with these thresholds, in order."""
    keys = [MetricKey(name) for name in PLAIN]
    for th in thresholds:
        keys += [MetricKey(name, float(th)) for name in AT_THRESHOLD]
    return tuple(keys)


class MetricSettings(NamedTuple):
    """The numbers the metrics need (static Python numbers, nothing traced but arrays)."""

    settle: float
    track_after: float
    onset_level: float
    band: float
    max_lag: int
    thresholds: tuple


def settings_of(study) -> MetricSettings:
    """The metric settings of a study's ``[study]`` table."""
    return MetricSettings(float(study.settle), float(study.track_after),
                          float(study.onset_level), float(study.band), int(study.max_lag),
                          tuple(float(x) for x in study.thresholds))  # fmt: skip


def run_metrics(est, truth, t, settings: MetricSettings, event_t0: float):
    """``(n, M)`` metrics of one run (``est``, ``truth``: ``(T, n)``), in
    :func:`metric_keys` order."""
    settled = t > settings.settle
    # event_t0 may be traced (one compile for every scenario); inf: no event (free)
    finite = jnp.isfinite(event_t0)
    quiet = settled & (t < event_t0)
    event = jnp.where(finite, t >= event_t0, settled)
    track = jnp.where(finite, t >= event_t0 + settings.track_after, settled)
    # the true onset: when any joint's |tau_e| first exceeds onset_level
    onset = metrics.crossing_time(
        jnp.max(jnp.abs(truth), axis=1), t, settings.onset_level, settings.settle
    )
    onset = jnp.where(jnp.isfinite(onset), onset, t[-1])

    ths = jnp.asarray(settings.thresholds, est.dtype)  # (K,): one batched program for all

    def per_joint(e, tr):
        plain = [
            metrics.rmse(e, tr, track),
            metrics.peak_error(e, tr, track),
            metrics.noise_std(e, quiet),
            metrics.noise_peak_to_peak(e, quiet),
            metrics.masked_max_abs(e, quiet),
            metrics.masked_max_abs(e, event),
            metrics.lag(e, tr, t[1] - t[0], settings.max_lag),
            metrics.convergence_time_to(e, tr, t, onset, settings.band),
        ]
        plain = jnp.stack([jnp.asarray(x, est.dtype) for x in plain])
        delay = jax.vmap(lambda th: metrics.detection_delay(e, t, th, onset))(ths)
        fpr = jax.vmap(lambda th: metrics.false_positive_rate(e, th, quiet))(ths)
        isolation = jnp.full_like(delay, jnp.nan)  # filled below
        at = jnp.stack([delay.astype(est.dtype), fpr.astype(est.dtype), isolation], axis=1)
        return jnp.concatenate([plain, at.reshape(-1)])  # AT_THRESHOLD per threshold

    out = jax.vmap(per_joint, in_axes=(1, 1))(est, truth)  # (n, M)
    if ths.size:
        first = jax.vmap(lambda th: metrics.first_joint(est, t, th, onset))(ths)  # (K,)
        cols = len(PLAIN) + len(AT_THRESHOLD) * np.arange(ths.size) + AT_THRESHOLD.index("first")
        hit = jnp.arange(est.shape[1])[:, None] == first[None, :]
        out = out.at[:, cols].set(hit.astype(est.dtype))
    return out
