"""Thresholds calibrated on contact-free data for a target false-alarm rate, with a
finite-sample guarantee: split conformal calibration of a state-dependent rule.

Two halves of the contact-free data (docs/detection.md):

1. **The shape** (fit half). Per joint, ``|tau_ext|`` is regressed on the rule's features,
   ``|tau_ext_j| ~ c0 + c1 |qd_j| + c2 |a_j| + c3 |tau_j|`` with ``c0 > 0`` and the slopes
   ``>= 0`` (least squares over every active set: exact non-negative least squares for these
   few unknowns).
   This is the mean noise-and-model-error floor as the motion changes it; without features it
   is the joint's mean ``|tau_ext|``.
2. **The scale** (calibration half). The score of a sample is ``s = max_j |tau_ext_j| / h_j``,
   the fitted shape ``h``; the rule is ``k h``, the alarm ``s > k``. ``k`` is the conformal
   quantile:

   - ``unit="sample"``: the ``ceil((N + 1)(1 - alpha))``-th smallest of the ``N`` calibration
     scores. For a new sample exchangeable with them, ``P(alarm) <= alpha`` (and
     ``> alpha - 1 / (N + 1)`` with continuous scores): Vovk et al., "Algorithmic learning in
     a random world" (2005); Lei et al., "Distribution-free predictive inference for
     regression" (2018), whose locally weighted scores these are. Samples of one run are
     correlated, so exchangeability of samples is an assumption (a good one between runs'
     samples far apart in time, weaker for neighbours).
   - ``unit="run"``: conformal risk control (Angelopoulos et al., "Conformal risk control",
     2022) with the loss a run's false-alarm fraction, ``L_r(k) in [0, 1]``: the least ``k``
     with ``(sum_r L_r(k) + 1) / (m + 1) <= alpha`` over the ``m`` calibration runs. For a
     new run exchangeable with them (independent noise seeds, the same kind of motion),
     ``E[its false-alarm fraction] <= alpha``: no assumption about samples within a run. It
     needs ``m >= 1 / alpha - 1`` runs.

The guarantee is marginal (on average over calibration sets), for data like the calibration
data: a model error, noise level or motion the calibration never saw is outside it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from momobs_jax.detection.rule import (
    StateThresholds,
    features,
    state_thresholds,
    threshold_series,
)

UNITS = ("sample", "run")
FEATURES = ("qd", "qdd", "tau")


class Calibration(NamedTuple):
    """A calibrated rule and what it guarantees.

    Attributes:
      rule: the thresholds (``k`` times the fitted shape).
      alpha: the target false-alarm rate per sample.
      unit: ``"sample"`` or ``"run"`` (module doc).
      scale: ``k``.
      n_fit, n_calibration: samples (``unit="sample"``) or runs (``"run"``) in each half.
      calibration_rate: the fraction of calibration samples that alarm.
      guarantee: the guarantee, in words.
    """

    rule: StateThresholds
    alpha: float
    unit: str
    scale: float
    n_fit: int
    n_calibration: int
    calibration_rate: float
    guarantee: str

    def as_json(self) -> dict:
        return {
            **self.rule.as_json(),
            "alpha": self.alpha,
            "unit": self.unit,
            "scale": self.scale,
            "n_fit": self.n_fit,
            "n_calibration": self.n_calibration,
            "calibration_rate": self.calibration_rate,
            "guarantee": self.guarantee,
        }


def _runs(name: str, x, ndim: int) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim == ndim - 1:
        a = a[None]
    if a.ndim != ndim:
        raise ValueError(
            f"{name} must be ({'R, ' if ndim == 3 else ''}T, n) or one run, got {a.shape}"
        )
    return a


def _check(estimates, qd, mask, tau=None):
    e = _runs("estimates", estimates, 3).astype(np.float64)
    v = _runs("qd", qd, 3).astype(np.float64)
    if v.shape != e.shape:
        raise ValueError(f"qd must have the estimates' shape {e.shape}, got {v.shape}")
    u = None
    if tau is not None:
        u = _runs("tau", tau, 3).astype(np.float64)
        if u.shape != e.shape:
            raise ValueError(f"tau must have the estimates' shape {e.shape}, got {u.shape}")
    m = np.ones(e.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.ndim == 1:
        m = np.broadcast_to(m, e.shape[:2])
    if m.shape != e.shape[:2]:
        raise ValueError(f"mask must be (T,) or (R, T) = {e.shape[:2]}, got {m.shape}")
    for name, a in (("estimates", e), ("qd", v), ("tau", u)):
        if a is not None and not np.all(np.isfinite(a[m])):
            raise ValueError(f"{name} has NaN or infinite values on the masked samples")
    return e, v, m, u


def _series(v, u, fn):
    """``fn(qd, tau)`` over runs (``tau`` None or ``(R, T, n)``)."""
    if u is None:
        return jax.vmap(lambda x: fn(x, None))(v)
    return jax.vmap(fn)(v, u)


def _nonnegative_fit(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares ``y ~ X c`` with ``c[0] > 0`` and ``c[1:] >= 0``: the best of the active
    sets (every subset of the slopes; exact for the few columns here)."""
    k = X.shape[1]
    best, best_rss = None, np.inf
    for bits in range(2 ** (k - 1)):
        cols = [0] + [i + 1 for i in range(k - 1) if bits >> i & 1]
        c, *_ = np.linalg.lstsq(X[:, cols], y, rcond=None)
        if c[0] <= 0 or np.any(c[1:] < 0):
            continue
        full = np.zeros(k)
        full[cols] = c
        rss = float(np.sum((X @ full - y) ** 2))
        if rss < best_rss:
            best, best_rss = full, rss
    if best is None:  # mean |y| > 0 is always feasible unless y is all zero
        raise ValueError("the contact-free estimates are all zero: nothing to calibrate on")
    return best


def _features_used(features_used, tau) -> tuple:
    if features_used is None:
        return FEATURES if tau is not None else ("qd", "qdd")
    used = tuple(features_used)
    bad = set(used) - set(FEATURES)
    if bad:
        raise ValueError(f"features must be among {FEATURES}, got {sorted(bad)}")
    if "tau" in used and tau is None:
        raise ValueError("feature 'tau' needs the observer's torque input: pass tau")
    return used


def fit_shape(
    estimates, qd, dt: float, *, tau=None, mask=None, features_used=None, qdd_cutoff=10.0
) -> StateThresholds:
    """The rule's shape from contact-free data (module doc, 1): a :class:`StateThresholds`
    with ``base = c0``, ``qd_gain = c1``, ``qdd_gain = c2``, ``tau_gain = c3`` per joint
    (unscaled). ``features_used``: None for all that the data allow."""
    e, v, m, u = _check(estimates, qd, mask, tau)
    used = _features_used(features_used, tau)
    feats = _series(v, u, lambda x, t: features(x, dt, qdd_cutoff, t))
    y = np.abs(e[m])
    if y.shape[0] == 0:
        raise ValueError("the mask selects no contact-free samples to calibrate on")
    cols = [np.asarray(f, np.float64)[m] for f in feats]  # each (N, n)
    n = e.shape[2]
    coef = np.zeros((n, 4))
    for j in range(n):  # a handful of joints; each fit is vectorised over samples
        X = [np.ones(y.shape[0])] + [
            c[:, j] if name in used else np.zeros(y.shape[0])
            for name, c in zip(FEATURES, cols, strict=True)
        ]
        coef[j] = _nonnegative_fit(np.stack(X, axis=1), y[:, j])
    return state_thresholds(
        coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], qdd_cutoff=qdd_cutoff, n=n
    )


def scores(rule: StateThresholds, estimates, qd, dt: float, tau=None) -> np.ndarray:
    """``(R, T)`` scores ``max_j |tau_ext_j| / h_j`` (module doc, 2); ``> 1`` is an alarm of
    ``rule``."""
    e = _runs("estimates", estimates, 3)
    v = _runs("qd", qd, 3).astype(e.dtype)
    u = None if tau is None else _runs("tau", tau, 3).astype(e.dtype)
    h = np.asarray(_series(v, u, lambda x, t: threshold_series(rule, x, dt, t)), np.float64)
    return np.max(np.abs(e.astype(np.float64)) / h, axis=2)


def conformal_scale(s, mask, alpha: float, unit: str) -> float:
    """The conformal ``k`` (module doc) from ``(R, T)`` calibration scores ``s``."""
    m = np.asarray(mask, bool)
    counts = m.sum(axis=1)
    keep = counts > 0
    if unit == "sample":
        weights = np.ones_like(s)
        units = int(counts.sum())
    else:
        weights = np.where(m, 1.0 / np.maximum(counts, 1)[:, None], 0.0)
        units = int(keep.sum())
    budget = (units + 1) * alpha - 1.0  # the weight of calibration scores allowed above k
    if budget < 0:
        need = math.ceil(1.0 / alpha - 1.0)
        raise ValueError(
            f"alpha = {alpha:g} needs at least {need} calibration {unit}s, got {units}: "
            f"give more contact-free data{' or unit=sample' if unit == 'run' else ''}, "
            "or a larger alpha"
        )
    flat, w = s[m], weights[m]
    order = np.argsort(flat)[::-1]
    flat, cum = flat[order], np.cumsum(w[order])
    above = int(np.searchsorted(cum, budget * (1 + 1e-12), side="right"))  # scores left above
    return float(flat[min(above, flat.shape[0] - 1)])


def calibrate(
    estimates,
    qd,
    dt: float,
    *,
    tau=None,
    mask=None,
    alpha: float = 1e-3,
    unit: str = "sample",
    features_used=None,
    qdd_cutoff: float = 10.0,
    fit_fraction: float = 0.5,
) -> Calibration:
    """State-dependent thresholds for a false-alarm rate ``alpha`` per sample, by split
    conformal calibration on contact-free data (module doc).

    Args:
      estimates: ``(R, T, n)`` (or ``(T, n)``: one run) contact-free ``tau_ext`` estimates.
      qd: the measured velocities, the same shape.
      dt: the sample period (s).
      tau: the observer's torque input, the same shape (for the ``"tau"`` feature).
      mask: ``(T,)`` or ``(R, T)``: samples to use (e.g. after the observer settles).
      alpha: the target false-alarm rate per sample, in ``(0, 1)``.
      unit: ``"sample"`` (exchangeable samples) or ``"run"`` (exchangeable runs), module doc.
      features_used: the threshold's features, among ``("qd", "qdd", "tau")``; None: all
        the data allow (``"tau"`` where ``tau`` is given); ``()`` gives constant per-joint
        thresholds with the same guarantee.
      qdd_cutoff: the acceleration filter's cut-off (Hz).
      fit_fraction: the share of runs (of samples, for one run) that fits the shape; the
        rest calibrates ``k``.

    Returns:
      a :class:`Calibration`.
    """
    if not (isinstance(alpha, (int, float)) and 0 < alpha < 1):
        raise ValueError(f"alpha must be a false-alarm rate in (0, 1), got {alpha!r}")
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    if not (isinstance(fit_fraction, (int, float)) and 0 < fit_fraction < 1):
        raise ValueError(f"fit_fraction must be in (0, 1), got {fit_fraction!r}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a sample period > 0 (s), got {dt!r}")
    e, v, m, u = _check(estimates, qd, mask, tau)
    used = _features_used(features_used, u)
    R, T = m.shape
    fit = np.zeros((R, T), bool)  # the halves as masks over whole runs: the acceleration
    if R >= 2:  # filter runs over each series from its start, as it does when deployed
        fit[: min(max(1, int(round(fit_fraction * R))), R - 1)] = True
    elif unit == "run":
        raise ValueError("unit='run' needs several runs: (R, T, n) estimates with R >= 2")
    else:  # one log: its first part fits the shape, the rest calibrates
        fit[:, : max(1, min(T - 1, int(round(fit_fraction * T))))] = True
    mf, mc = m & fit, m & ~fit
    shape = fit_shape(e, v, dt, tau=u, mask=mf, features_used=used, qdd_cutoff=qdd_cutoff)
    s = scores(shape, e, v, dt, u)
    keep = mc.any(axis=1)  # the calibration runs (all runs, for one log)
    s, mc = s[keep], mc[keep]
    k = conformal_scale(s, mc, alpha, unit)
    if not k > 0:
        raise ValueError("the calibration scores are all zero: nothing to calibrate on")
    rule = state_thresholds(
        k * shape.base, k * shape.qd_gain, k * shape.qdd_gain, k * shape.tau_gain, qdd_cutoff
    )
    rate = float(np.mean(s[mc] > k))
    if unit == "sample":
        count, fitted = int(mc.sum()), int(mf.sum())
        text = (f"P(false alarm) <= {alpha:g} on a contact-free sample exchangeable with the "
                f"{count} calibration samples (split conformal; at least "
                f"{alpha - 1 / (count + 1):.3g} with continuous scores)")  # fmt: skip
    else:
        count, fitted = int(mc.any(axis=1).sum()), int(mf.any(axis=1).sum())
        text = (
            f"E[false-alarm fraction of a run] <= {alpha:g} for a contact-free run "
            f"exchangeable with the {count} calibration runs (conformal risk control)"
        )
    return Calibration(rule, float(alpha), unit, k, fitted, count, rate, text)


def false_alarm_rate(rule: StateThresholds, estimates, qd, dt: float, mask=None, tau=None):
    """The fraction of the masked samples where any joint alarms under ``rule``."""
    e, v, m, u = _check(estimates, qd, mask, tau)
    return float(np.mean(scores(rule, e, v, dt, u)[m] > 1.0))
