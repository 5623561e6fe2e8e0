"""A linear observer's poles, and the region a tuner keeps them in (docs/observers.md).

Every linear observer here (FO, FFO, MO2, ESO, DOB, KF, KFSS) is an error map
``x_{k+1} = A x_k`` stepped once per sample; its poles are the eigenvalues ``z`` of ``A``
(``ObserverSpec.poles``, defined beside each step). A region is stated in continuous terms,
through ``s = ln(z) / dt`` (the pole of the continuous law that explicit Euler's ``z``
samples exactly), so that it means the same at every sample rate:

- ``decay`` (1/s): every error mode decays at least this fast, ``-Re s >= decay``, i.e.
  ``|z| <= exp(-decay dt)`` (0: plain stability, ``|z| < 1``);
- ``damping``: ``-Re s / |s| >= damping`` (the damping ratio of a complex pair; a real pole
  in ``(0, 1)`` has 1, a negative real pole, explicit Euler's ringing at half the sample
  rate, has ``-ln|z| / sqrt(ln^2|z| + pi^2)``, close to 0);
- ``bandwidth`` (rad/s): ``|s| <= bandwidth``, the modes no faster than this (a cap on the
  noise an observer passes and on what it excites in unmodelled dynamics); ``inf``: none.

This is the log-spiral region of discrete-time pole placement (Franklin, Powell and Workman,
"Digital control of dynamic systems", 3rd ed., 1998, sect. 7.2): a disc for ``decay``, a
cardioid for ``damping``, both mapped from the s-plane's half-plane and sector.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax._checks import as_numbers
from momobs_jax.observers.registry import KINDS, observer_spec, spec_named


class PoleRegion(NamedTuple):
    """Where a linear observer's poles must lie, in the continuous ``s = ln(z) / dt``.

    Attributes:
      decay: the least decay rate ``-Re s`` (1/s), >= 0.
      damping: the least damping ratio ``-Re s / |s|``, in [0, 1).
      bandwidth: the largest ``|s|`` (rad/s), > 0 (``inf``: no cap).
    """

    decay: float = 0.0
    damping: float = 0.0
    bandwidth: float = float("inf")


def check_region(region: PoleRegion, where: str = "pole_region") -> PoleRegion:
    """``region`` as floats; ``ValueError`` naming the field out of range, or a region no
    pole is in (``-Re s <= |s|``: ``decay`` above ``bandwidth``)."""
    decay, damping, bandwidth = (float(x) for x in region)
    if not (np.isfinite(decay) and decay >= 0):
        raise ValueError(f"{where}: decay must be a finite number >= 0 (1/s), got {decay!r}")
    if not (np.isfinite(damping) and 0 <= damping < 1):
        raise ValueError(f"{where}: damping must be in [0, 1), got {damping!r}")
    if not (bandwidth > 0 and not np.isnan(bandwidth)):
        raise ValueError(f"{where}: bandwidth must be > 0 (rad/s), got {bandwidth!r}")
    if decay > bandwidth:
        raise ValueError(
            f"{where}: decay {decay:g} 1/s exceeds bandwidth {bandwidth:g} rad/s: no pole "
            "has both (-Re s <= |s|); lower decay or raise bandwidth"
        )
    return PoleRegion(decay, damping, bandwidth)


def discrete_poles(gains, dt) -> np.ndarray:
    """The poles of a linear observer's explicit-Euler error map, ``(..., m)`` complex.

    Args:
      gains: gains of a linear observer (FO, FFO, MO2, ESO, DOB, KF, KFSS, or a plug-in
        registered with ``poles``), leaves of any shape that broadcasts.
      dt: the sample period (s), > 0.

    Raises:
      ValueError: gains of an observer with no poles (the sliding-mode observers: their
        switching terms are not linear; :func:`momobs_jax.certify` bounds them).

    Example:
      >>> import momobs_jax as mo
      >>> complex(discrete_poles(mo.FirstOrderGains(K=25.0), 1e-3)[0])
      (0.975+0j)
    """
    spec = observer_spec(gains)
    if spec.poles is None:
        raise ValueError(
            f"the {spec.name} observer has no poles (it is not linear); the linear "
            f"observers are {', '.join(linear_kinds())}"
        )
    dt = float(as_numbers("dt", dt))
    leaves = [np.asarray(as_numbers(f"{type(gains).__name__}.{f}", g), float)
              for f, g in zip(gains._fields, gains, strict=True)]  # fmt: skip
    return np.asarray(spec.poles(type(gains)(*leaves), dt), complex)


def continuous_poles(poles, dt: float) -> np.ndarray:
    """``s = ln(z) / dt`` (complex; ``z = 0``, a deadbeat mode, gives ``-inf``)."""
    z = np.asarray(poles, complex)
    s = np.log(np.where(z == 0, 1.0, z)) / dt
    return np.where(z == 0, complex(-np.inf, 0.0), s)


def pole_margins(poles, dt: float, region: PoleRegion) -> dict[str, np.ndarray]:
    """Per pole set (the last axis reduced), how far inside ``region`` the worst pole is, for
    each of its limits (> 0 inside, <= 0 outside): ``decay`` ``min(-Re s) - decay`` (1/s),
    ``damping`` ``min(-Re s / |s|) - damping``, ``bandwidth`` ``bandwidth - max |s|``
    (rad/s)."""
    s = continuous_poles(poles, dt)
    re = np.real(s)
    mag = np.abs(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(np.isinf(re), 1.0, -re / np.where(mag > 0, mag, 1.0))
    zeta = np.where(mag > 0, zeta, 0.0)  # z = 1: not decaying at all
    return {
        "decay": np.asarray(np.min(-re, axis=-1) - region.decay),
        "damping": np.asarray(np.min(zeta, axis=-1) - region.damping),
        "bandwidth": np.asarray(region.bandwidth - np.max(mag, axis=-1)),
    }


def in_region(gains, dt, region: PoleRegion) -> np.ndarray:
    """True per joint (the gains' broadcast shape) where every pole lies in ``region``
    (strictly inside its decay and damping limits, within its bandwidth): the tuner's
    constraint on a linear observer (:mod:`momobs_jax.tuning.feasible`)."""
    poles = discrete_poles(gains, dt)
    m = pole_margins(poles, dt, region)
    stable = np.max(np.abs(poles), axis=-1) < 1.0
    return np.asarray(stable & (m["decay"] >= 0) & (m["damping"] >= 0) & (m["bandwidth"] >= 0))


def linear_kinds() -> tuple[str, ...]:
    """The registered observers that have poles (the pole region applies to them)."""
    return tuple(k for k in KINDS if spec_named(k).poles is not None)


__all__ = ["PoleRegion", "check_region", "continuous_poles", "discrete_poles", "in_region",
           "linear_kinds", "pole_margins"]  # fmt: skip
