"""Tuning on a robot's log (a ``[log]`` table, docs/logs.md "Tuning on a log"): the log read
as ``momobs replay`` reads it (:func:`momobs_jax.logs.prepare_log`), synthetic contacts injected
into its quiet stretch for the tuner's loss, and thresholds for a target false-alarm rate.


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

from momobs_jax.logs import LogError, PreparedLog, prepare_log, thresholds_for_rate
from momobs_jax.logs.friction import FrictionModel, compensate, uniform_dt
from momobs_jax.logs.inputs import observer_inputs
from momobs_jax.logs.joint_log import JointLog, check_robot_order
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.observers.rollout import observe
from momobs_jax.robots.load import load_robot
from momobs_jax.theory.design import delta_from_lipschitz
from momobs_jax.tuning.config import ConfigError
from momobs_jax.tuning.loss import Batch


def inject(log: JointLog, tau_inj) -> JointLog:
    """The log with ``tau - tau_inj`` (``(T, n)``): the observer then sees ``tau_e + tau_inj``
    (module doc)."""
    tau_inj = np.asarray(tau_inj, np.float64)
    if tau_inj.shape != log.tau.shape:
        raise ValueError(f"tau_inj must be {log.tau.shape} (as the log's tau), got {tau_inj.shape}")
    return log._replace(tau=log.tau - tau_inj)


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
    """Observer inputs and targets for the tuner's loss (:mod:`momobs_jax.tuning.loss`) from a log.

    The log (uniform, joints in ``robot``'s order, with velocities) is friction-compensated
    if ``friction`` is given, then ``contacts`` copies get synthetic contacts injected
    (:func:`synthetic_contacts`, :func:`inject`) into its contact-free stretch ``quiet``.

    Returns a :class:`LogProblem` whose ``batch`` has, per copy: ``inputs`` (``tau -
    tau_inj``, and the log's own ``beta``, ``p``), ``tau_ext = tau_inj``, ``track`` = the
    contact-free samples after ``settle`` s, ``quiet`` = those without an injected bump (nor
    0.1 s after one), ``onset`` = the first ``onset_window`` s of each bump.
    """
    check_robot_order(log, robot, "tuning_batch")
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


def _key(fix) -> str:
    """A fix of :func:`~momobs_jax.logs.prepare_log` as the ``[log]`` key that makes it (the
    table's keys are its keywords)."""
    return f"[log] {fix.name}" if fix.value is None else f"[log] {fix.name} = {fix.value!r}"


def read_config_log(cfg) -> PreparedLog:
    """Read ``cfg.log`` as ``momobs replay`` reads a log (:func:`~momobs_jax.logs.prepare_log`:
    joints matched by name, units checked against the robot's ranges, resampled, velocities
    derived, the quiet ranges checked against the log, friction); every error is a
    :class:`ConfigError` naming the ``[log]`` key, and the fixes it suggests are ``[log]``
    keys. No JAX compute."""
    c = cfg.log
    robot = load_robot(c.robot)
    try:
        return prepare_log(
            c.path, robot, mapping=c.mapping,
            preset=c.format if c.format in ("franka", "kuka_fri") else None, topic=c.topic,
            nan=c.nan, stamp=c.stamp, dt=c.dt, gaps=c.gaps, velocity=c.velocity,
            quiet=c.quiet, friction=c.friction, v_c=c.v_c, settle=c.settle,
        )  # fmt: skip
    except LogError as err:
        text = err.spelled(_key)
        if err.argument == "path":  # the file is named once, not twice
            where = "[log] path" if text.startswith(str(c.path)) else f"[log] path {c.path}"
        elif err.argument == "friction":
            where = "[log] friction" + (" = 'identify'" if c.friction == "identify" else "")
        else:  # the quiet ranges: the message names the key
            raise ConfigError(text) from None
        raise ConfigError(f"{where}: {text}") from None


def log_problem(cfg, data: PreparedLog) -> LogProblem:
    """The tuner's problem from a read log: its quiet stretch with synthetic contacts
    (:func:`tuning_batch`)."""
    c = cfg.log
    try:
        return tuning_batch(
            data.log, data.robot, quiet=data.quiet, friction=data.friction,
            contacts=c.contacts, bumps=c.bumps, amplitude=c.amplitude, width=c.width,
            settle=c.settle, onset_window=c.onset_window, seed=c.seed,
        )  # fmt: skip
    except ValueError as err:
        raise ConfigError(f"[log] quiet {data.ranges}: {err}") from None


def log_thresholds(cfg, data: PreparedLog, gains, form: str) -> dict:
    """Per-joint thresholds for ``[log] false_alarm_rate`` on the quiet stretch after
    ``settle`` (the log without injected contacts, friction compensated), for gains.json."""
    c = cfg.log
    log = data.log if data.friction is None else compensate(data.log, data.friction)
    est = observe(gains, observer_inputs(log, data.robot), data.dt, discretization=form)
    tau_hat = np.asarray(est.tau_ext)  # its own float type: the margin is in its ulps
    calib = data.quiet & (data.t >= c.settle)
    thr = thresholds_for_rate(tau_hat, calib, c.false_alarm_rate)
    rate = np.mean(np.abs(tau_hat[calib]) > thr, axis=0)
    return {
        "thresholds": thr.tolist(),
        "thresholds_definition": f"per joint, at most a fraction {c.false_alarm_rate:g} of the "
        f"log's quiet samples after settling ({int(calib.sum())} samples, {c.settle:g} s "
        "settle) have |estimate| above it (the tuned gains on the log without injected "
        "contacts" + (", friction compensated)" if data.friction is not None else ")"),
        "false_alarm_rate": c.false_alarm_rate,
        "false_alarm_rate_measured": rate.tolist(),
        "quiet_ranges_s": [list(r) for r in data.ranges],
        "noise_std_Nm": np.std(tau_hat[calib], axis=0).tolist(),
    }
