"""A state-dependent detection threshold: the rule a deployment evaluates every sample.

Per joint ``j`` and sample ``k`` (docs/detection.md):

    h_jk = base_j + qd_gain_j |qd_jk| + qdd_gain_j |a_jk|            (N·m or N)
    a_k  = a_{k-1} + lam (d_k - a_{k-1}),   d_k = (qd_k - qd_{k-1}) / dt,   a_0 = 0
    lam  = 1 - exp(-2 pi f_a dt)

``a`` is the measured velocity's backward difference through a first-order low-pass of
cut-off ``f_a`` (``qdd_cutoff``, Hz): a noisy sensor's acceleration, filtered just enough that
its noise is a small part of the threshold (white velocity noise of s.d. ``s`` gives ``a`` an
s.d. of ``sqrt(2) s / dt . sqrt(lam / (2 - lam))``). Joint ``j`` alarms where
``|tau_ext_jk| > h_jk``. A constant threshold is the rule with both gains 0.

The same arithmetic, in the same order, runs in the C runtime (``momobs_observer.h``,
``threshold_qd``/``threshold_qdd``/``qdd_cutoff``) and in
:class:`momobs_jax.export.OnlineObserver`: a double-precision run equals this one's float64.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class StateThresholds(NamedTuple):
    """Per-joint threshold ``base + qd_gain |qd| + qdd_gain |a|`` (each ``(n,)``: N·m,
    N·m·s/rad, N·m·s²/rad) and the acceleration filter's cut-off ``qdd_cutoff`` (Hz)."""

    base: np.ndarray
    qd_gain: np.ndarray
    qdd_gain: np.ndarray
    qdd_cutoff: float

    @property
    def n(self) -> int:
        return int(np.shape(self.base)[0])

    @property
    def constant(self) -> bool:
        """True if the rule is a constant threshold (both gains 0)."""
        return not (np.any(self.qd_gain) or np.any(self.qdd_gain))

    def as_json(self) -> dict:
        return {
            "base": [float(x) for x in self.base],
            "qd_gain": [float(x) for x in self.qd_gain],
            "qdd_gain": [float(x) for x in self.qdd_gain],
            "qdd_cutoff": float(self.qdd_cutoff),
        }


def state_thresholds(base, qd_gain=0.0, qdd_gain=0.0, qdd_cutoff: float = 10.0, n=None):
    """A checked :class:`StateThresholds` (scalars broadcast to ``n`` joints): ``base``
    finite and > 0, the gains finite and >= 0, ``qdd_cutoff`` finite and > 0 (Hz)."""
    arrays = {}
    for name, value in (("base", base), ("qd_gain", qd_gain), ("qdd_gain", qdd_gain)):
        a = np.asarray(value, np.float64)
        if a.ndim > 1:
            raise ValueError(f"thresholds: {name} must be a scalar or one value per joint")
        arrays[name] = a
    if n is None:
        n = max((a.shape[0] for a in arrays.values() if a.ndim == 1), default=1)
    for name, a in arrays.items():
        if a.ndim == 1 and a.shape[0] != n:
            raise ValueError(f"thresholds: {name} has {a.shape[0]} values for {n} joints")
        arrays[name] = np.broadcast_to(a, (n,)).copy()
        if not np.all(np.isfinite(arrays[name])):
            raise ValueError(f"thresholds: {name} must be finite, got {arrays[name].tolist()}")
    if not np.all(arrays["base"] > 0):
        raise ValueError(f"thresholds: base must be > 0, got {arrays['base'].tolist()}")
    for name in ("qd_gain", "qdd_gain"):
        if not np.all(arrays[name] >= 0):
            raise ValueError(f"thresholds: {name} must be >= 0, got {arrays[name].tolist()}")
    if not (isinstance(qdd_cutoff, (int, float)) and math.isfinite(qdd_cutoff) and qdd_cutoff > 0):
        raise ValueError(f"thresholds: qdd_cutoff must be a frequency > 0 (Hz), got {qdd_cutoff!r}")
    return StateThresholds(arrays["base"], arrays["qd_gain"], arrays["qdd_gain"], float(qdd_cutoff))


def filter_coefficient(cutoff: float, dt: float) -> float:
    """``lam = 1 - exp(-2 pi f_a dt)``: the acceleration low-pass's step (module doc)."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff * dt)


def acceleration(qd, dt: float, cutoff: float):
    """The rule's filtered acceleration ``a`` of a ``(T, n)`` velocity series (module doc),
    ``(T, n)`` in ``qd``'s dtype; ``a_0 = 0``. Pure and ``jit``/``vmap``-able over series."""
    qd = jnp.asarray(qd)
    lam = jnp.asarray(filter_coefficient(cutoff, dt), qd.dtype)
    step = jnp.asarray(dt, qd.dtype)

    def update(carry, x):
        a, prev = carry
        a = a + lam * ((x - prev) / step - a)
        return (a, x), a

    _, out = jax.lax.scan(update, (jnp.zeros_like(qd[0]), qd[0]), qd[1:])
    return jnp.concatenate([jnp.zeros_like(qd[:1]), out])


def features(qd, dt: float, cutoff: float):
    """``(|qd|, |a|)``, each ``(T, n)``: what the rule's gains multiply."""
    return jnp.abs(jnp.asarray(qd)), jnp.abs(acceleration(qd, dt, cutoff))


def threshold_series(rule: StateThresholds, qd, dt: float):
    """``(T, n)`` thresholds ``h`` of the rule along a velocity series (module doc), in
    ``qd``'s float type."""
    qd = jnp.asarray(qd)
    v, a = features(qd, dt, rule.qdd_cutoff)
    c = [jnp.asarray(x, qd.dtype) for x in (rule.base, rule.qd_gain, rule.qdd_gain)]
    return (c[0] + c[1] * v) + c[2] * a


def alarms(rule: StateThresholds, tau_ext, qd, dt: float):
    """``(T, n)`` booleans: joint ``j`` alarms at sample ``k`` where ``|tau_ext| > h``."""
    return jnp.abs(jnp.asarray(tau_ext)) > threshold_series(rule, qd, dt)
