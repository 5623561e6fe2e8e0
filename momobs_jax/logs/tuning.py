"""Tuning on a log: synthetic contacts injected into a real log, and thresholds for a target
false-alarm rate (docs/logs.md, "Tuning on a log").

**Injection is exact.** The observers' input is linear in the known torque: the momentum
balance ``p' = tau + tau_e + beta`` holds for the logged motion whatever we call known. Feeding
the observer ``tau - tau_inj`` instead of the logged ``tau`` leaves ``p`` and ``beta`` (functions
of the logged ``q``, ``qd``) unchanged, so the observer sees a true external torque of
``tau_e + tau_inj``: the contact the robot really felt plus the synthetic one. On a
contact-free stretch (after friction compensation, ``tau_e`` is noise and model error), the
tracking target is ``tau_inj``, known exactly. For the first-order observer, which is linear,
``observe(tau - tau_inj) - observe(tau)`` *is* the observer's response to ``tau_inj`` alone
(tested to 1e-9); the sliding-mode observers are not linear, so there the log's noise and the
injected contact interact as they would on the robot.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from momobs_jax.logs.friction import FrictionModel, compensate, uniform_dt
from momobs_jax.logs.joint_log import JointLog
from momobs_jax.observers.inputs import ObserverInput


def time_mask(t, ranges) -> np.ndarray:
    """``(T,)`` True where ``t`` lies in any ``[start, end)`` of ``ranges`` (seconds)."""
    t = np.asarray(t, np.float64)
    out = np.zeros(t.shape, bool)
    for r in ranges:
        if len(r) != 2 or not r[0] < r[1]:
            raise ValueError(f"a time range must be [start, end) with start < end, got {r!r}")
        out |= (t >= r[0]) & (t < r[1])
    return out


def inject(log: JointLog, tau_inj) -> JointLog:
    """The log with ``tau - tau_inj`` (``(T, n)``): the observer then sees ``tau_e + tau_inj``
    (module doc)."""
    tau_inj = np.asarray(tau_inj, np.float64)
    if tau_inj.shape != log.tau.shape:
        raise ValueError(f"tau_inj must be {log.tau.shape} (as the log's tau), got {tau_inj.shape}")
    return log._replace(tau=log.tau - tau_inj)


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


class LogProblem(NamedTuple):
    """A tuning problem made from a log (the fields of ``momobs_jax.tuning.problems.Problem``
    plus what was injected).

    Attributes:
      batch: ``momobs_jax.tuning.loss.Batch`` with ``(B, T, n)`` inputs and targets.
      dt: the log's sample period (s).
      delta: Theorem 1's bounds for the injected contacts' slope.
      n: joints.
      description: for gains.json.
      tau_inj: ``(B, T, n)`` the injected torques (= ``batch.tau_ext``).
    """

    batch: object
    dt: float
    delta: object
    n: int
    description: str
    tau_inj: np.ndarray


def synthetic_contacts(
    t,
    n: int,
    allowed,
    *,
    contacts: int = 8,
    bumps: int = 2,
    amplitude=(2.0, 10.0),
    width=(0.05, 0.3),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``contacts`` sets of smooth bumps ``A sin^2(pi (t - t0) / w)`` (each on one random
    joint, random sign, ``|A|`` and ``w`` uniform in the ranges) placed inside ``allowed``
    (``(T,)`` booleans: contact-free samples). Returns ``tau_inj`` ``(B, T, n)`` and the bump
    starts ``(B, bumps)`` (s; NaN where a bump did not fit)."""
    t = np.asarray(t, np.float64)
    rng = np.random.default_rng(seed)
    B = contacts
    tau = np.zeros((B, t.shape[0], n))
    starts = np.full((B, bumps), np.nan)
    for b in range(B):
        for i in range(bumps):
            w = rng.uniform(*width)
            # a start whose whole bump (and 0.1 s after) is contact-free
            ok = np.flatnonzero(allowed)
            ok = ok[t[ok] + w + 0.1 <= t[-1]]
            if ok.size == 0:
                continue
            k0 = int(rng.choice(ok))
            span = (t >= t[k0]) & (t <= t[k0] + w + 0.1)
            if not np.all(allowed[span]) or np.any(tau[b][span] != 0):
                continue
            a = rng.uniform(*amplitude) * rng.choice([-1.0, 1.0])
            j = int(rng.integers(n))
            s = np.clip((t - t[k0]) / w, 0.0, 1.0)
            tau[b, :, j] += np.where((s > 0) & (s < 1), a * np.sin(np.pi * s) ** 2, 0.0)
            starts[b, i] = t[k0]
    return tau, starts


def tuning_batch(
    log: JointLog,
    robot,
    *,
    quiet=None,
    friction: FrictionModel | None = None,
    contacts: int = 8,
    bumps: int = 2,
    amplitude=(2.0, 10.0),
    width=(0.05, 0.3),
    settle: float = 0.2,
    onset_window: float = 0.05,
    seed: int = 0,
) -> LogProblem:
    """Observer inputs and targets for the tuner's loss (``momobs_jax.tuning.loss``) from a log.

    The log (uniform, joints in ``robot``'s order, with velocities) is friction-compensated
    if ``friction`` is given, then ``contacts`` copies get synthetic contacts injected
    (:func:`synthetic_contacts`, :func:`inject`) into its contact-free stretch ``quiet``.

    Returns a :class:`LogProblem` whose ``batch`` has, per copy: ``inputs`` (``tau -
    tau_inj``, and the log's own ``beta``, ``p``), ``tau_ext = tau_inj``, ``track`` = the
    contact-free samples after ``settle`` s, ``quiet`` = those without an injected bump (nor
    0.1 s after one), ``onset`` = the first ``onset_window`` s of each bump.
    """
    from momobs_jax.theory.design import delta_from_lipschitz
    from momobs_jax.tuning.loss import Batch

    if log.qd is None:
        raise ValueError("tuning_batch needs velocities; derive them first (with_velocities)")
    if tuple(log.joints) != tuple(robot.joint_names):
        raise ValueError(
            f"the log's joints {list(log.joints)} are not the robot's {list(robot.joint_names)}"
            " in order; match them first (match_joints)"
        )
    dt = uniform_dt(log.t, log.source or "log")
    T, n = log.q.shape
    t = log.t - log.t[0]
    quiet_mask = np.ones(T, bool) if quiet is None else np.asarray(quiet, bool)
    if quiet_mask.shape != (T,):
        raise ValueError(f"quiet must be (T,) = ({T},) booleans, got shape {quiet_mask.shape}")
    allowed = quiet_mask & (t > settle)
    if allowed.sum() * dt < 2 * width[1] + 0.2:
        raise ValueError(
            f"only {allowed.sum() * dt:.3g} s of contact-free log after settling; need at least "
            f"{2 * width[1] + 0.2:.3g} s to inject a contact"
        )
    if friction is not None:
        log = compensate(log, friction)
    from momobs_jax.logs.inputs import observer_inputs

    dtype = robot.model.body_mass.dtype
    base = observer_inputs(log, robot)
    tau_inj, starts = synthetic_contacts(
        t, n, allowed, contacts=contacts, bumps=bumps, amplitude=amplitude, width=width, seed=seed
    )
    inj = jnp.asarray(tau_inj, dtype)
    inputs = ObserverInput(
        tau=base.tau[None] - inj,
        beta=jnp.broadcast_to(base.beta, inj.shape),
        p=jnp.broadcast_to(base.p, inj.shape),
    )
    busy = np.zeros((contacts, T), bool)
    onset = np.zeros((contacts, T), bool)
    active = np.any(tau_inj != 0, axis=2)
    for b in range(contacts):
        for s in starts[b][np.isfinite(starts[b])]:
            onset[b] |= (t >= s) & (t < s + onset_window)
        # busy: the bump and 0.1 s after it
        idx = np.flatnonzero(active[b])
        if idx.size:
            grow = np.zeros(T, bool)
            grow[idx] = True
            k = int(round(0.1 / dt))
            c = np.concatenate([[0], np.cumsum(grow)])
            lo = np.clip(np.arange(T) - k, 0, T)
            busy[b] = (c[np.arange(T) + 1] - c[lo]) > 0
    track = np.broadcast_to(quiet_mask & (t > settle), (contacts, T))
    f = lambda m: jnp.asarray(m, dtype)  # noqa: E731
    batch = Batch(inputs, inj, f(track), f(track & ~busy), f(onset))
    slope = np.pi * amplitude[1] / width[0]
    desc = (
        f"log {log.source or '?'}: {T} samples at {1 / dt:g} Hz, {contacts} copies with "
        f"{bumps} synthetic contacts each ({amplitude[0]:g}-{amplitude[1]:g} N·m, "
        f"{width[0]:g}-{width[1]:g} s)" + (", friction compensated" if friction else "")
    )
    return LogProblem(batch, dt, delta_from_lipschitz(slope), n, desc, tau_inj)
