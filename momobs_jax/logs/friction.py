"""Joint friction and torque offsets: a model, its identification from a log, compensation.

The model (per joint, docs/logs.md, "Friction") is the torque the rigid-body model misses on
a contact-free joint:

    f(qd) = -(b qd + (c + s exp(-(qd / v_s)^2)) tanh(qd / v_c)) + o

viscous ``b``, Coulomb ``c`` (a smoothed sign of width ``v_c``), optional Stribeck ``s`` (of
width ``v_s``), and a constant offset ``o`` (a torque-sensor bias, an unmodelled load or
spring). An observer fed ``tau`` sees ``tau_e = f(qd) + contacts``; fed the compensated
``tau + f(qd)`` (:func:`compensate`) it sees the contacts alone.

Identification (:func:`identify_friction`) is linear least squares on the momentum balance
integrated over short windows of contact-free motion, which is what the first-order observer
integrates (eq. 4): over samples ``k .. k+N``,

    p[k+N] - p[k] - dt sum_j (tau_j + beta_j) = dt sum_j f(qd_j)
                                              = theta . dt sum_j [-qd_j, -tanh(qd_j/v_c), 1, ...]

exact for an explicit-Euler plant, needing no acceleration and no filter. Windows do not share
end samples, so with white velocity noise their residuals are independent and the ordinary
least-squares standard errors ``sqrt(diag(sigma^2 (X^T X)^-1))`` hold.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from momobs_jax._atomic import write_json
from momobs_jax.logs.joint_log import Fix, JointLog, LogError, LogWarning, check_robot_order

PARAMETERS = ("viscous", "coulomb", "offset", "stribeck")


class FrictionModel(NamedTuple):
    """Per-joint friction and offset (each ``(n,)``; N·m·s/rad, N·m, N·m, N·m) and the
    widths ``v_c``, ``v_s`` (rad/s) of the smoothed sign and the Stribeck bump."""

    viscous: np.ndarray
    coulomb: np.ndarray
    offset: np.ndarray
    stribeck: np.ndarray
    v_c: float = 1e-2
    v_s: float = 5e-2

    @staticmethod
    def zeros(n: int, v_c: float = 1e-2, v_s: float = 5e-2) -> FrictionModel:
        z = np.zeros(n)
        return FrictionModel(z, z.copy(), z.copy(), z.copy(), v_c, v_s)

    def as_dict(self) -> dict:
        return {
            **{k: np.asarray(getattr(self, k), float).tolist() for k in PARAMETERS},
            "v_c": float(self.v_c),
            "v_s": float(self.v_s),
        }


def friction_torque(model: FrictionModel, qd):
    """``f(qd)`` of the module doc, ``(T, n)`` or ``(n,)``; works on numpy and JAX arrays."""
    xp = jnp if not isinstance(qd, np.ndarray) else np
    sign = xp.tanh(qd / model.v_c)
    bump = xp.exp(-((qd / model.v_s) ** 2))
    return -(model.viscous * qd + (model.coulomb + model.stribeck * bump) * sign) + model.offset


def compensate(log: JointLog, model: FrictionModel) -> JointLog:
    """The log with ``tau + f(qd)``: what the observers should see as known torque so that
    their estimate is the contact torque alone."""
    if log.qd is None:
        raise ValueError("compensate needs velocities; derive them first (with_velocities)")
    _check_size(model, log.n)
    return log._replace(tau=log.tau + friction_torque(model, log.qd))


def _check_size(model: FrictionModel, n: int) -> None:
    for k in PARAMETERS:
        if np.shape(getattr(model, k)) not in ((), (n,)):
            raise ValueError(
                f"friction {k} has shape {np.shape(getattr(model, k))}; the log has {n} joints"
            )


def to_simulation(model: FrictionModel, n_samples: int):
    """The same model for :func:`momobs_jax.simulate`: ``(Friction(viscous, coulomb, v_c),
    offset)``, where ``offset`` is a ``(T, n)`` joint torque for ``Disturbance.joint_torque``
    (simulate's ``Friction`` has no offset; an injected joint torque is the same unmodelled
    constant torque). ``simulate`` has no Stribeck term: a model with ``stribeck != 0`` is
    refused."""
    from momobs_jax.sim.simulate import Friction

    if np.any(np.asarray(model.stribeck) != 0):
        raise ValueError(
            "simulate's Friction is viscous + Coulomb (tanh) only; this model has a Stribeck "
            "term (stribeck != 0): identify with stribeck=False to simulate it"
        )
    n = np.size(model.viscous)
    offset = np.broadcast_to(np.asarray(model.offset, float), (n_samples, n))
    friction = Friction(
        viscous=jnp.asarray(model.viscous), coulomb=jnp.asarray(model.coulomb), v_c=model.v_c
    )
    return friction, jnp.asarray(offset)


class FrictionFit(NamedTuple):
    """:func:`identify_friction`'s result.

    Attributes:
      model: the identified :class:`FrictionModel`.
      stderr: the parameters' standard errors, as a FrictionModel (0 for parameters not fit).
      residual_std: ``(n,)`` std of the window residuals, as a torque (N·m): the unexplained
        part per sample, averaged over a window.
      r2: ``(n,)`` fraction of the windows' variance the model explains.
      windows: how many windows were used.
      window: samples per window.
      velocity: ``(W, n)`` each window's mean velocity (rad/s).
      torque: ``(W, n)`` each window's unexplained torque, the left side of the balance over
        ``dt N`` (N·m): the points the model was fitted to (plot them against ``velocity``).
    """

    model: FrictionModel
    stderr: FrictionModel
    residual_std: np.ndarray
    r2: np.ndarray
    windows: int
    window: int
    velocity: np.ndarray
    torque: np.ndarray

    def table(self, joints) -> str:
        """A markdown table of the parameters with their standard errors."""
        names = [k for k in PARAMETERS if np.any(getattr(self.stderr, k) != 0)]
        head = "| joint | " + " | ".join(names) + " | residual [N·m] | R² |"
        rows = [head, "|" + "---|" * (len(names) + 3)]
        for j, name in enumerate(joints):
            cells = [
                f"{getattr(self.model, k)[j]:.4g} ± {getattr(self.stderr, k)[j]:.2g}" for k in names
            ]
            rows.append(
                f"| {name} | " + " | ".join(cells) + f" | {self.residual_std[j]:.3g} | "
                f"{self.r2[j]:.3f} |"
            )
        return "\n".join(rows)


def uniform_dt(t, what: str = "log", rtol: float = 1e-6) -> float:
    """The period of uniform stamps ``t``; ``ValueError`` if they are not uniform."""
    t = np.asarray(t, np.float64)
    steps = np.diff(t)
    dt = float(np.mean(steps))
    # stamps in Unix time (1.7e9 s) carry ~2e-7 s of rounding per sample: allow a few ulps
    slack = rtol * abs(dt) + 8 * float(np.spacing(np.max(np.abs(t))))
    if not np.all(np.abs(steps - dt) <= slack):
        raise ValueError(
            f"{what}: time stamps are not uniform (steps {steps.min():.6g}..{steps.max():.6g} s); "
            "resample the log first (momobs_jax.logs.resample)"
        )
    return dt


def identify_friction(
    log: JointLog,
    robot,
    *,
    mask=None,
    window: int = 20,
    v_c: float = 1e-2,
    stribeck: bool = False,
    v_s: float = 5e-2,
) -> FrictionFit:
    """Identify per-joint viscous + Coulomb (+ Stribeck) friction and offset from contact-free
    motion, by least squares on the windowed momentum balance (module doc).

    Args:
      log: a uniform log with velocities, joints in ``robot``'s order (:func:`match_joints`).
      robot: the robot model (``observer_input``).
      mask: ``(T,)`` True on contact-free samples (default: all); windows lie inside it.
      window: samples per window (20 at 1 kHz: 20 ms).
      v_c, v_s: widths of the smoothed sign and of the Stribeck bump (rad/s), fixed.
      stribeck: also fit the Stribeck amplitude.

    Returns:
      a :class:`FrictionFit`. A joint whose velocities never change sign, or hardly move,
      cannot separate Coulomb from offset: its standard errors say so, and a warning too.
    """
    check_robot_order(log, robot, "identify_friction")
    if not (isinstance(window, int) and window >= 1):
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    dt = uniform_dt(log.t, log.source or "log")
    T = log.samples
    mask = np.ones(T, bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != (T,):
        raise ValueError(f"mask must be (T,) = ({T},) booleans, got shape {mask.shape}")
    from momobs_jax.logs.inputs import observer_inputs

    inputs = observer_inputs(log, robot)
    p = np.asarray(inputs.p, np.float64)
    drive = np.asarray(inputs.tau, np.float64) + np.asarray(inputs.beta, np.float64)
    qd = log.qd
    assert qd is not None  # check_robot_order above
    regressors = [-qd, -np.tanh(qd / v_c), np.ones_like(qd)]
    if stribeck:
        regressors.append(-np.exp(-((qd / v_s) ** 2)) * np.tanh(qd / v_c))
    R = np.stack(regressors, axis=-1)  # (T, n, m)

    def window_sums(x):  # sum over samples k .. k+N-1 for every start k
        c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
        return c[window:] - c[:-window]

    # a window [k, k+N] needs every sample contact-free; windows share no sample
    good = window_sums(mask[:, None].astype(float))[:-1, 0] == window
    good &= mask[window:]
    # windows on a fixed grid of starts k = i (N + 1): consecutive windows share no sample
    starts = np.arange(0, T - window, window + 1)
    starts = starts[good[starts]]
    m = R.shape[-1]
    if starts.size < 2 * m:
        raise LogError(
            f"{log.source or 'log'}: only {starts.size} contact-free windows of {window} "
            f"samples for the friction fit; need at least {2 * m}: give a longer contact-free "
            "stretch (",
            Fix("mask"),
            ") or a shorter window",
        )
    y = p[starts + window] - p[starts] - dt * window_sums(drive)[starts]  # (W, n)
    X = dt * window_sums(R)[starts]  # (W, n, m)
    n = log.n
    theta = np.zeros((n, m))
    se = np.zeros((n, m))
    resid_std = np.zeros(n)
    r2 = np.zeros(n)
    W = starts.size
    for j in range(n):  # joints are independent regressions (n <= ~10)
        Xj, yj = X[:, j, :], y[:, j]
        coef, *_ = np.linalg.lstsq(Xj, yj, rcond=None)
        e = yj - Xj @ coef
        sigma2 = float(e @ e) / max(W - m, 1)
        cov = sigma2 * np.linalg.pinv(Xj.T @ Xj)
        theta[j], se[j] = coef, np.sqrt(np.maximum(np.diag(cov), 0))
        resid_std[j] = np.sqrt(sigma2) / (dt * window)
        var = float(np.var(yj))
        r2[j] = 1 - float(np.mean(e**2)) / var if var > 0 else 0.0
    pad = np.zeros(n)
    model = FrictionModel(
        theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3] if stribeck else pad, v_c, v_s
    )
    stderr = FrictionModel(se[:, 0], se[:, 1], se[:, 2], se[:, 3] if stribeck else pad, v_c, v_s)
    weak = [
        log.joints[j]
        for j in range(n)
        if se[j, 1] > max(0.5 * abs(theta[j, 1]), 0.05) or se[j, 2] > 0.05 + 0.5 * abs(theta[j, 2])
    ]
    if weak:
        warnings.warn(
            f"friction of joint(s) {weak} is poorly determined (large standard errors): they "
            "barely move or never reverse in the contact-free stretch",
            LogWarning,
            stacklevel=2,
        )
    v_mean = window_sums(qd)[starts] / window
    return FrictionFit(model, stderr, resid_std, r2, int(W), window, v_mean, y / (dt * window))


def friction_data(model: FrictionModel, joints=None, extra: dict | None = None) -> dict:
    """The content of ``friction.json``: the model, the joint names, anything in ``extra``
    (:func:`save_friction` writes it; a writer of several files at once, e.g. ``momobs
    replay``'s, takes it as it is)."""
    data = {"format": "momobs-friction/1", "joints": list(joints or []), **model.as_dict()}
    data.update(extra or {})
    return data


def save_friction(model: FrictionModel, path, joints=None, extra: dict | None = None) -> Path:
    """Write ``friction.json`` (:func:`friction_data`) atomically, as strict JSON."""
    return write_json(path, friction_data(model, joints, extra))


def load_friction(path, n: int | None = None) -> FrictionModel:
    """Read a ``friction.json`` written by :func:`save_friction` (or by hand: ``viscous``,
    ``coulomb``, ``offset`` and optionally ``stribeck``, each a number or one per joint)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; expected a friction.json file (save_friction's)")
    if not path.is_file():
        raise FileNotFoundError(f"no friction model at '{path}'")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object with viscous, coulomb, offset")
    missing = [k for k in ("viscous", "coulomb", "offset") if k not in data]
    if missing:
        raise ValueError(f"{path}: friction model needs {missing}")
    vals = {}
    for k in PARAMETERS:
        a = np.atleast_1d(np.asarray(data.get(k, 0.0), dtype=np.float64))
        if n is not None and a.size not in (1, n):
            raise ValueError(f"{path}: {k} has {a.size} values; the robot has {n} joints")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: {k} must be finite numbers")
        vals[k] = np.broadcast_to(a, (n,)).copy() if n is not None else a
    for k in ("v_c", "v_s"):
        if k in data and not (isinstance(data[k], (int, float)) and data[k] > 0):
            raise ValueError(f"{path}: {k} must be a width in rad/s > 0, got {data[k]!r}")
    return FrictionModel(
        vals["viscous"], vals["coulomb"], vals["offset"], vals["stribeck"],
        float(data.get("v_c", 1e-2)), float(data.get("v_s", 5e-2)),
    )  # fmt: skip
