"""A state-dependent detection threshold: the rule a deployment evaluates every sample.

Per joint ``j`` and sample ``k`` (docs/detection.md):

    h_jk = base_j + qd_gain_j |qd_jk| + qdd_gain_j |a_jk| + tau_gain_j |tau_jk|   (N·m or N)
    a_k  = a_{k-1} + lam (d_k - a_{k-1}),   d_k = (qd_k - qd_{k-1}) / dt,   a_0 = 0
    lam  = 1 - exp(-2 pi f_a dt)

``a`` is the measured velocity's backward difference through a first-order low-pass of
cut-off ``f_a`` (``qdd_cutoff``, Hz): a noisy sensor's acceleration, filtered just enough that
its noise is a small part of the threshold (white velocity noise of s.d. ``s`` gives ``a`` an
s.d. of ``sqrt(2) s / dt . sqrt(lam / (2 - lam))``). ``tau`` is the observer's known torque
input (motor torque plus modelled passive torque, as given to the observer): with a relative
error ``eps`` in the model's inertia and gravity, the rigid-body torque the model gets wrong
is about ``eps |tau|`` on a contact-free robot, so ``tau_gain`` is a model-error bound.
Joint ``j`` alarms where ``|tau_ext_jk| > h_jk``. A constant threshold is the rule with every
gain 0.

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
    """Per-joint threshold ``base + qd_gain |qd| + qdd_gain |a| + tau_gain |tau|`` (each
    ``(n,)``: N·m, N·m·s/rad, N·m·s²/rad, 1) and the acceleration filter's cut-off
    ``qdd_cutoff`` (Hz). For a slide joint, N and m in place of N·m and rad."""

    base: np.ndarray
    qd_gain: np.ndarray
    qdd_gain: np.ndarray
    tau_gain: np.ndarray
    qdd_cutoff: float

    @property
    def n(self) -> int:
        return int(np.shape(self.base)[0])

    @property
    def constant(self) -> bool:
        """True if the rule is a constant threshold (every gain 0)."""
        return not (np.any(self.qd_gain) or np.any(self.qdd_gain) or np.any(self.tau_gain))

    def as_json(self) -> dict:
        return {
            "base": [float(x) for x in self.base],
            "qd_gain": [float(x) for x in self.qd_gain],
            "qdd_gain": [float(x) for x in self.qdd_gain],
            "tau_gain": [float(x) for x in self.tau_gain],
            "qdd_cutoff": float(self.qdd_cutoff),
        }


GAINS = ("qd_gain", "qdd_gain", "tau_gain")


def state_thresholds(
    base, qd_gain=0.0, qdd_gain=0.0, tau_gain=0.0, qdd_cutoff: float = 10.0, n=None
) -> StateThresholds:
    """A checked :class:`StateThresholds` (scalars broadcast to ``n`` joints): ``base``
    finite and > 0, the gains finite and >= 0, ``qdd_cutoff`` finite and > 0 (Hz)."""
    arrays = {}
    given = {"base": base, "qd_gain": qd_gain, "qdd_gain": qdd_gain, "tau_gain": tau_gain}
    for name, value in given.items():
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
    for name in GAINS:
        if not np.all(arrays[name] >= 0):
            raise ValueError(f"thresholds: {name} must be >= 0, got {arrays[name].tolist()}")
    if not (isinstance(qdd_cutoff, (int, float)) and math.isfinite(qdd_cutoff) and qdd_cutoff > 0):
        raise ValueError(f"thresholds: qdd_cutoff must be a frequency > 0 (Hz), got {qdd_cutoff!r}")
    return StateThresholds(**arrays, qdd_cutoff=float(qdd_cutoff))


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


def features(qd, dt: float, cutoff: float, tau=None):
    """``(|qd|, |a|, |tau|)``, each ``(T, n)``: what the rule's gains multiply (``|tau|``
    zeros where ``tau`` is None)."""
    qd = jnp.asarray(qd)
    t = jnp.zeros_like(qd) if tau is None else jnp.abs(jnp.asarray(tau, qd.dtype))
    return jnp.abs(qd), jnp.abs(acceleration(qd, dt, cutoff)), t


def threshold_series(rule: StateThresholds, qd, dt: float, tau=None):
    """``(T, n)`` thresholds ``h`` of the rule along a velocity series (and the observer's
    torque input ``tau``, needed where ``tau_gain`` is not 0), in ``qd``'s float type."""
    if tau is None and np.any(rule.tau_gain):
        raise ValueError("these thresholds grow with |tau| (tau_gain > 0): pass tau")
    qd = jnp.asarray(qd)
    v, a, t = features(qd, dt, rule.qdd_cutoff, tau)
    c = [jnp.asarray(x, qd.dtype) for x in (rule.base, *(getattr(rule, g) for g in GAINS))]
    return ((c[0] + c[1] * v) + c[2] * a) + c[3] * t


def alarms(rule: StateThresholds, tau_ext, qd, dt: float, tau=None):
    """``(T, n)`` booleans: joint ``j`` alarms at sample ``k`` where ``|tau_ext| > h``."""
    return jnp.abs(jnp.asarray(tau_ext)) > threshold_series(rule, qd, dt, tau)
