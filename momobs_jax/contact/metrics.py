"""How well a contact is found: isolation accuracy, localisation error (distance to the true
point), force error, and the time to lock on (numpy; from a
:class:`~.localize.Localization`, a :class:`~.filter.Track`, or any object with ``body``,
``point`` and ``force``, against the ground truth of :mod:`.truth`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ContactMetrics(NamedTuple):
    """Over all samples given.

    Attributes:
      isolation: the fraction of samples whose link is the true one.
      point_median, point_p90: the distance to the true point, median and 90th percentile
        (m; every sample, right link or not).
      force_median: the median of ``|f - f_true| / |f_true|``.
      lock_on: ``(N,)`` per run (rows of ``(N, T)`` inputs): the time (s) of the first
        sample from which every later sample has the right link and a point within
        ``tolerance``; NaN where that never happens (``None`` for flat inputs).
      samples: how many samples.
    """

    isolation: float
    point_median: float
    point_p90: float
    force_median: float
    lock_on: np.ndarray | None
    samples: int


def lock_on_times(ok, dt: float) -> np.ndarray:
    """``(N,)`` for ``ok`` ``(N, T)``: ``dt`` times the first index from which ``ok`` stays
    true to the end, NaN if it does not end true."""
    ok = np.asarray(ok, bool)
    stays = np.flip(np.logical_and.accumulate(np.flip(ok, -1), -1), -1)
    first = np.argmax(stays, axis=-1).astype(float)
    return np.where(stays[..., -1], first * dt, np.nan)


def contact_metrics(est, true_body, true_point, true_force, *, dt: float | None = None,
                    tolerance: float = 0.05) -> ContactMetrics:  # fmt: skip
    """:class:`ContactMetrics` of an estimate against the truth.

    Args:
      est: ``.body`` ``(...)`` ids, ``.point`` ``(..., 3)`` world (m), ``.force``
        ``(..., 3)`` (N), e.g. :func:`~.localize.localize`'s or :func:`~.filter.track`'s.
      true_body: ``(...)``, or ``(N,)`` for ``(N, T)`` estimates (one contact per run);
        true_point, true_force: ``(..., 3)`` like ``est.point``.
      dt: the sample period (s) for ``lock_on`` (estimates ``(N, T)``); None: no lock-on.
      tolerance: the point error (m) that counts as locked on.

    Raises:
      ValueError: shapes that do not match, a zero true force.
    """
    body, point, force = np.asarray(est.body), np.asarray(est.point), np.asarray(est.force)
    tb, tp, tf = np.asarray(true_body), np.asarray(true_point), np.asarray(true_force)
    if tb.shape != body.shape and tb.shape == body.shape[:1] and body.ndim == 2:
        tb = np.broadcast_to(tb[:, None], body.shape)
    if (
        tb.shape != body.shape
        or point.shape != tp.shape
        or force.shape != tf.shape
        or (point.shape != body.shape + (3,))
    ):
        raise ValueError(f"estimate and truth shapes differ: body {body.shape} vs "
                         f"{tb.shape}, point {point.shape} vs {tp.shape}, force {force.shape} "
                         f"vs {tf.shape}")  # fmt: skip
    fnorm = np.linalg.norm(tf, axis=-1)
    if np.any(fnorm == 0):
        raise ValueError("true_force is 0 at some samples: give only samples in contact")
    right = body == tb
    err = np.linalg.norm(point - tp, axis=-1)
    lock = None
    if dt is not None and body.ndim == 2:
        lock = lock_on_times(right & (err <= tolerance), dt)
    return ContactMetrics(float(np.mean(right)), float(np.median(err)),
                          float(np.percentile(err, 90)),
                          float(np.median(np.linalg.norm(force - tf, axis=-1) / fnorm)), lock,
                          int(right.size))  # fmt: skip


class Estimate(NamedTuple):
    """Any contact estimate: ``body`` ids, ``point`` and ``force`` ``(..., 3)``."""

    body: np.ndarray
    point: np.ndarray
    force: np.ndarray


def metrics_by_link(est, true_body, true_point, true_force, **kw) -> dict:
    """:func:`contact_metrics` per true link: ``{body id: ContactMetrics}`` (runs of
    ``(N, T)`` estimates grouped by their contact's link, ``true_body`` ``(N,)``; or
    samples, ``true_body`` like ``est.body``)."""
    e = Estimate(np.asarray(est.body), np.asarray(est.point), np.asarray(est.force))
    tb, tp, tf = np.asarray(true_body), np.asarray(true_point), np.asarray(true_force)
    out = {}
    for b in np.unique(tb):
        m = tb == b
        out[int(b)] = contact_metrics(Estimate(e.body[m], e.point[m], e.force[m]), tb[m],
                                      tp[m], tf[m], **kw)  # fmt: skip
    return out
