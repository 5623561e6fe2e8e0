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

With ``v_c="identify"`` the width is found per joint by variable projection: the residual sum
of squares of that linear fit, as a function of ``u = log v_c`` alone, is searched on a log
grid and its minimum refined by golden section; the width's standard error is Gauss-Newton's
over all the parameters at once (the residual's curvature in ``u`` with the linear parameters
free, the Jacobian column ``d X/du . theta``). Each joint's model, viscous / + Coulomb
(/ + Stribeck), is the one of least BIC ``W log(RSS/W) + k log W`` (the widths counted in
``k``). The Stribeck family's two widths ``v_c`` and ``v_s`` are searched together (a coarse
log grid over both, then golden sections on each in turn, the bracket halved three times),
and both standard errors come from the same Gauss-Newton covariance (a column per width).
After any fit, the residuals binned by velocity are tested against their noise (a
chi-square over the bins' means, the noise from neighbouring residuals in velocity order):
a :class:`FrictionMisfitWarning` names the joints whose friction has a shape the model lacks.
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
#: The models ``identify_friction(v_c="identify")`` chooses among, per joint (by BIC).
FAMILIES = ("viscous", "coulomb", "stribeck")


class FrictionMisfitWarning(LogWarning):
    """The friction fit's residual varies with the velocity beyond its noise: the friction
    has a shape the model family lacks (a width, a Stribeck bump, a law other than these)."""


class FrictionModel(NamedTuple):
    """Per-joint friction and offset (each ``(n,)``; N·m·s/rad, N·m, N·m, N·m) and the
    widths ``v_c``, ``v_s`` (rad/s) of the smoothed sign and the Stribeck bump."""

    viscous: np.ndarray
    coulomb: np.ndarray
    offset: np.ndarray
    stribeck: np.ndarray
    v_c: float | np.ndarray = 1e-2  # one width, or one per joint (identified)
    v_s: float | np.ndarray = 5e-2  # one width, or one per joint (identified with Stribeck)

    @staticmethod
    def zeros(n: int, v_c: float = 1e-2, v_s: float = 5e-2) -> FrictionModel:
        z = np.zeros(n)
        return FrictionModel(z, z.copy(), z.copy(), z.copy(), v_c, v_s)

    def as_dict(self) -> dict:
        return {
            **{k: np.asarray(getattr(self, k), float).tolist() for k in PARAMETERS},
            "v_c": float(self.v_c) if np.ndim(self.v_c) == 0 else np.asarray(self.v_c).tolist(),
            "v_s": float(self.v_s) if np.ndim(self.v_s) == 0 else np.asarray(self.v_s).tolist(),
        }


def friction_torque(model: FrictionModel, qd):
    """``f(qd)`` of the module doc, ``(T, n)`` or ``(n,)``; works on numpy and JAX arrays."""
    xp = jnp if not isinstance(qd, np.ndarray) else np
    sign = xp.tanh(qd / model.v_c)
    bump = xp.exp(-((qd / model.v_s) ** 2))
    return -(model.viscous * qd + (model.coulomb + model.stribeck * bump) * sign) + model.offset


def compensate(
    log: JointLog, model: FrictionModel | None = None, *, payload=None, robot=None
) -> JointLog:
    """The log with ``tau + f(qd)`` (and ``+ tau_P``, the payload's torque): what the observers
    should see as known torque so that their estimate is the contact torque alone.

    Args:
      log: a log with velocities.
      model: the friction and offsets (:class:`FrictionModel`), or None.
      payload: a :class:`~momobs_jax.logs.payload.Payload` the robot model lacks, or None; it
        needs ``robot``. Its torque is :func:`~momobs_jax.logs.payload.payload_torque`: with
        it, the first-order observer's estimate on ``robot`` is the one on
        ``with_payload(robot, payload)``, exactly (docs/logs.md, "Payload").
      robot: the robot model (joints in the log's order), for ``payload``.
    """
    if log.qd is None:
        raise ValueError("compensate needs velocities; derive them first (with_velocities)")
    tau = log.tau
    if model is not None:
        _check_size(model, log.n)
        tau = tau + friction_torque(model, log.qd)
    if payload is not None:
        if robot is None:
            raise ValueError("compensate: payload= needs robot= (the model without the payload)")
        tau = tau + payload.torque(log, robot)  # payload.py's payload_torque
    return log._replace(tau=tau)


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
    refused, and it has one sign width: identified widths that differ between joints are
    refused too."""
    from momobs_jax.sim.simulate import Friction

    if np.any(np.asarray(model.stribeck) != 0):
        raise ValueError(
            "simulate's Friction is viscous + Coulomb (tanh) only; this model has a Stribeck "
            "term (stribeck != 0): identify with stribeck=False to simulate it"
        )
    widths = np.unique(np.asarray(model.v_c, float))
    if widths.size != 1:
        raise ValueError(
            f"simulate's Friction has one sign width v_c; this model has one per joint "
            f"({np.asarray(model.v_c).tolist()}, identified): give it one width to simulate it"
        )
    n = np.size(model.viscous)
    offset = np.broadcast_to(np.asarray(model.offset, float), (n_samples, n))
    friction = Friction(
        viscous=jnp.asarray(model.viscous),
        coulomb=jnp.asarray(model.coulomb),
        v_c=float(widths[0]),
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
      family: each joint's model, ``"viscous"``, ``"coulomb"`` or ``"stribeck"`` (chosen by
        BIC with ``v_c="identify"``; else the one asked for).
    """

    model: FrictionModel
    stderr: FrictionModel
    residual_std: np.ndarray
    r2: np.ndarray
    windows: int
    window: int
    velocity: np.ndarray
    torque: np.ndarray
    family: tuple[str, ...] = ()

    def table(self, joints) -> str:
        """A markdown table of the parameters with their standard errors."""
        names = [k for k in PARAMETERS if np.any(getattr(self.stderr, k) != 0)]
        if np.ndim(self.stderr.v_c):  # identified widths
            names.append("v_c")
        if np.ndim(self.stderr.v_s):
            names.append("v_s")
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


class Windows(NamedTuple):
    """The momentum balance over windows of contact-free samples (module doc), shared by the
    friction, payload and offset fits: window ``i`` spans samples ``starts[i] .. starts[i] +
    window``; no two windows share a sample.

    Attributes:
      dt: the log's period (s).
      starts: ``(W,)`` first sample of each window.
      idx: ``(W, N)`` the samples ``k .. k+N-1`` whose terms each window sums.
      y: ``(W, n)`` ``p[k+N] - p[k] - dt sum_j (tau_j + beta_j)`` (N·m·s).
      qd: ``(T, n)`` the log's velocities.
      v_mean: ``(W, n)`` each window's mean velocity.
      inputs: the log's :class:`~momobs_jax.observers.inputs.ObserverInput` (float64 numpy).
    """

    dt: float
    starts: np.ndarray
    idx: np.ndarray
    y: np.ndarray
    qd: np.ndarray
    v_mean: np.ndarray
    inputs: tuple


def window_sums(x: np.ndarray, window: int) -> np.ndarray:
    """``sum_{j=k}^{k+N-1} x[j]`` for every start ``k`` (axis 0), by a cumulative sum."""
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    return c[window:] - c[:-window]


def balance_windows(log: JointLog, robot, mask, window: int, need: int, what: str) -> Windows:
    """The :class:`Windows` of ``log`` inside ``mask`` (default: all samples); fewer than
    ``need`` windows is a :class:`LogError` naming ``mask`` (``what`` says which fit)."""
    if not (isinstance(window, int) and not isinstance(window, bool) and window >= 1):
        raise ValueError(f"window must be an integer >= 1 (samples), got {window!r}")
    dt = uniform_dt(log.t, log.source or "log")
    T = log.samples
    mask = np.ones(T, bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != (T,):
        raise ValueError(f"mask must be (T,) = ({T},) booleans, got shape {mask.shape}")
    from momobs_jax.logs.inputs import observer_inputs

    x = observer_inputs(log, robot)
    inputs = tuple(np.asarray(a, np.float64) for a in x)
    tau, beta, p = inputs
    drive = tau + beta
    qd = log.qd
    assert qd is not None  # check_robot_order
    # a window [k, k+N] needs every sample contact-free; windows share no sample
    good = window_sums(mask[:, None].astype(float), window)[:-1, 0] == window
    good &= mask[window:]
    # windows on a fixed grid of starts k = i (N + 1): consecutive windows share no sample
    starts = np.arange(0, T - window, window + 1)
    starts = starts[good[starts]]
    if starts.size < need:
        raise LogError(
            f"{log.source or 'log'}: only {starts.size} contact-free windows of {window} "
            f"samples for {what}; need at least {need}: give a longer contact-free stretch (",
            Fix("mask"),
            ") or a shorter window",
        )
    y = p[starts + window] - p[starts] - dt * window_sums(drive, window)[starts]
    idx = starts[:, None] + np.arange(window)
    v_mean = window_sums(qd, window)[starts] / window
    return Windows(dt, starts, idx, y, qd, v_mean, inputs)


def identify_friction(
    log: JointLog,
    robot,
    *,
    mask=None,
    window: int = 20,
    v_c: float | str = 1e-2,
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
      v_c: the smoothed sign's width (rad/s), fixed; or ``"identify"``: per joint, by variable
        projection (module doc), with its standard error in ``fit.stderr.v_c``, and each
        joint's model chosen by BIC among viscous, + Coulomb and, with ``stribeck``,
        + Stribeck (``fit.family``), whose width ``v_s`` is then identified too (a 2-D
        variable projection: a log grid over both widths, refined coordinate-wise;
        ``fit.stderr.v_s``).
      v_s: the Stribeck bump's width (rad/s), fixed (with ``v_c="identify"``: identified).
      stribeck: fit the Stribeck amplitude (with ``v_c="identify"``: allow it).

    Returns:
      a :class:`FrictionFit`. A joint whose velocities never change sign, or hardly move,
      cannot separate Coulomb from offset: its standard errors say so, and a warning too. A
      residual that varies with the velocity beyond its noise warns
      (:class:`FrictionMisfitWarning`).
    """
    check_robot_order(log, robot, "identify_friction")
    identify = isinstance(v_c, str)
    if identify and v_c != "identify":
        raise ValueError(f"v_c must be a width in rad/s or 'identify', got {v_c!r}")
    if not identify and not (isinstance(v_c, (int, float)) and v_c > 0):
        raise ValueError(f"v_c must be a width in rad/s > 0 or 'identify', got {v_c!r}")
    m = 4 if stribeck else 3
    bal = balance_windows(log, robot, mask, window, 2 * (m + identify), "the friction fit")
    dt, starts, y, qd = bal.dt, bal.starts, bal.y, bal.qd
    idx = bal.idx
    n = log.n
    W = starts.size
    theta = np.zeros((n, 4))
    se = np.zeros((n, 4))
    widths = np.full(n, 1e-2 if identify else float(v_c))
    se_widths = np.zeros(n)
    widths_s, se_widths_s = np.full(n, float(v_s)), np.zeros(n)
    family = []
    resid = np.zeros((W, n))
    for j in range(n):  # joints are independent regressions (n <= ~10)
        qw, yj = qd[idx, j], y[:, j]
        if identify:
            fam, cols, coef, cov, width, se_width, width_s, se_width_s = _select(
                qw, yj, dt, v_s, stribeck
            )
            widths_s[j], se_widths_s[j] = width_s, se_width_s
        else:
            fam = "stribeck" if stribeck else "coulomb"
            cols = _PARTS[fam]
            Xj = _design(qw, float(v_c), v_s, cols, dt)
            coef, *_ = np.linalg.lstsq(Xj, yj, rcond=None)
            e = yj - Xj @ coef
            cov = float(e @ e) / max(W - len(cols), 1) * np.linalg.pinv(Xj.T @ Xj)
            width, se_width = float(v_c), 0.0
        Xj = _design(qw, width, widths_s[j], cols, dt)
        resid[:, j] = yj - Xj @ coef
        family.append(fam)
        for c, k in enumerate(cols):
            theta[j, k], se[j, k] = coef[c], np.sqrt(max(cov[c, c], 0.0))
        if fam != "viscous":
            widths[j], se_widths[j] = width, se_width
    k_used = np.array(
        [len(_PARTS[f]) + identify * ((f != "viscous") + (f == "stribeck")) for f in family]
    )
    sigma2 = np.sum(resid**2, axis=0) / np.maximum(W - k_used, 1)
    resid_std = np.sqrt(sigma2) / (dt * window)
    var = np.var(y, axis=0)
    r2 = np.where(var > 0, 1 - np.mean(resid**2, axis=0) / np.where(var > 0, var, 1), 0.0)
    pad = np.zeros(n)
    wid: float | np.ndarray = widths if identify else float(v_c)
    se_wid: float | np.ndarray = se_widths if identify else float(v_c)
    # the Stribeck width per joint where it was identified (one was: stribeck + identify)
    wid_s: float | np.ndarray = widths_s if identify and stribeck else float(v_s)
    se_wid_s: float | np.ndarray = se_widths_s if identify and stribeck else 0.0
    model = FrictionModel(
        theta[:, 0], theta[:, 1], theta[:, 2], theta[:, 3] if stribeck else pad, wid, wid_s
    )
    stderr = FrictionModel(
        se[:, 0], se[:, 1], se[:, 2], se[:, 3] if stribeck else pad, se_wid, se_wid_s
    )
    weak = [
        log.joints[j]
        for j in range(n)
        if family[j] != "viscous"
        and (
            se[j, 1] > max(0.5 * abs(theta[j, 1]), 0.05) or se[j, 2] > 0.05 + 0.5 * abs(theta[j, 2])
        )
    ]
    if weak:
        warnings.warn(
            f"friction of joint(s) {weak} is poorly determined (large standard errors): they "
            "barely move or never reverse in the contact-free stretch",
            LogWarning,
            stacklevel=2,
        )
    v_mean = bal.v_mean
    misfit = [log.joints[j] for j in range(n) if _structured(resid[:, j], v_mean[:, j])]
    if misfit:
        hint = "" if identify else f'; the width is fixed at v_c={v_c:g} rad/s: try v_c="identify"'
        warnings.warn(
            f"the friction fit's residual of joint(s) {misfit} varies with the velocity beyond "
            f"its noise (p < {_MISFIT_P:g}): the friction has a shape the model lacks{hint}; "
            "plot fit.torque against fit.velocity",
            FrictionMisfitWarning,
            stacklevel=2,
        )
    return FrictionFit(
        model, stderr, resid_std, r2, int(W), window, v_mean, y / (dt * window), tuple(family)
    )


#: Each family's columns of the regressor: 0 viscous, 1 Coulomb, 2 offset, 3 Stribeck.
_PARTS = {"viscous": (0, 2), "coulomb": (0, 1, 2), "stribeck": (0, 1, 2, 3)}
_MISFIT_P = 1e-3
_GRID = 48  # log-spaced widths searched before the golden section


def _design(qw, v_c: float, v_s: float, cols, dt: float) -> np.ndarray:
    """``(W, len(cols))``: the windows' sums of the regressors ``[-qd, -tanh(qd/v_c), 1,
    -exp(-(qd/v_s)^2) tanh(qd/v_c)]`` (``qw``: ``(W, N)`` the windows' velocities) times dt."""
    sign = np.tanh(qw / v_c)
    columns = {
        0: lambda: -qw,
        1: lambda: -sign,
        2: lambda: np.ones_like(qw),
        3: lambda: -np.exp(-((qw / v_s) ** 2)) * sign,
    }
    return dt * np.stack([columns[c]().sum(axis=1) for c in cols], axis=-1)


def _select(qw, y, dt: float, v_s: float, stribeck: bool):
    """One joint's model of least BIC, with the widths by variable projection (module doc):
    ``(family, columns, coef, cov, v_c, se(v_c), v_s, se(v_s))`` (``v_s`` as given, its
    error 0, unless the Stribeck family is chosen: then identified too)."""
    W = y.size

    def fit(cols, v_c, width_s=v_s):
        X = _design(qw, v_c, width_s, cols, dt)
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        e = y - X @ coef
        return float(e @ e), coef, X

    best = None
    for fam in FAMILIES[: 3 if stribeck else 2]:
        cols = _PARTS[fam]
        width_s, se_vs = v_s, 0.0
        if fam == "viscous":
            rss, coef, X = fit(cols, 1e-2)
            sigma2 = rss / max(W - len(cols), 1)
            cov, v_c, se_vc = sigma2 * np.linalg.pinv(X.T @ X), 1e-2, 0.0
            k = len(cols)
        else:
            hi = max(float(np.max(np.abs(qw))), 2e-4)
            grid = np.linspace(np.log(1e-4), np.log(hi), _GRID)
            if fam == "stribeck":  # both widths: a log grid, then coordinate-wise refinement
                coarse = grid[::4]
                cost2 = np.array([[fit(cols, np.exp(a), np.exp(b))[0] for b in coarse]
                                  for a in coarse])  # fmt: skip
                ia, ib = np.unravel_index(int(np.argmin(cost2)), cost2.shape)
                u, us = float(coarse[ia]), float(coarse[ib])
                step = float(coarse[1] - coarse[0])
                for _ in range(3):
                    u = _golden(lambda a, us=us, c=cols: fit(c, np.exp(a), np.exp(us))[0],
                                u - step, u + step)  # fmt: skip
                    us = _golden(lambda b, u=u, c=cols: fit(c, np.exp(u), np.exp(b))[0],
                                 us - step, us + step)  # fmt: skip
                    step /= 2
                width_s = float(np.exp(us))
            else:
                cost = [fit(cols, np.exp(u))[0] for u in grid]
                i = int(np.argmin(cost))
                u = _golden(lambda u, cols=cols: fit(cols, np.exp(u))[0], grid[max(i - 1, 0)],
                            grid[min(i + 1, _GRID - 1)])  # fmt: skip
            v_c = float(np.exp(u))
            rss, coef, X = fit(cols, v_c, width_s)
            k = len(cols) + 1 + (fam == "stribeck")
            # Gauss-Newton over (theta, u): the column d(X theta)/du; sech^2 x . x per sample
            x = qw / v_c
            with np.errstate(over="ignore"):  # cosh overflows far out, where sech^2 is 0
                dsign = x / np.cosh(x) ** 2  # d tanh(qd e^-u) / du = -x sech^2 x, times -1
            ju = coef[1] * dt * dsign.sum(axis=1)
            extra = []
            if fam == "stribeck":
                xs = qw / width_s
                bump = np.exp(-(xs**2))
                ju = ju + coef[3] * dt * (bump * dsign).sum(axis=1)
                # d(-exp(-(qd e^-us)^2) tanh(qd / v_c)) / dus = -2 xs^2 bump tanh
                extra.append(coef[3] * dt * (-2 * xs**2 * bump * np.tanh(x)).sum(axis=1))
            extra.insert(0, ju)
            J = np.concatenate([X, np.stack(extra, axis=1)], axis=1)
            sigma2 = rss / max(W - k, 1)
            full = sigma2 * np.linalg.pinv(J.T @ J)
            m = X.shape[1]
            cov, se_vc = full[:m, :m], v_c * float(np.sqrt(max(full[m, m], 0.0)))
            if fam == "stribeck":
                se_vs = width_s * float(np.sqrt(max(full[m + 1, m + 1], 0.0)))
        bic = W * np.log(max(rss, 1e-300) / W) + k * np.log(W)
        if best is None or bic < best[0]:
            best = (bic, fam, cols, coef, cov, v_c, se_vc, width_s, se_vs)
    assert best is not None
    return best[1:]


def _golden(f, a: float, b: float, tol: float = 1e-5) -> float:
    """The minimiser of a unimodal ``f`` on ``[a, b]`` by golden-section search."""
    g = (np.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return (a + b) / 2


def _structured(e, v, bins: int = 10) -> bool:
    """Whether the residuals ``e`` of windows of mean velocity ``v`` vary with ``v`` beyond
    their noise: the bins' (equal counts, in velocity order) means against a chi-square of
    ``bins`` degrees of freedom at ``_MISFIT_P``, the noise from neighbours in velocity order
    (a smooth misfit hardly moves it). Quantile by Wilson-Hilferty (no SciPy)."""
    bins = min(bins, e.size // 5)
    if bins < 2:
        return False
    es = e[np.argsort(v, kind="stable")]
    noise2 = float(np.mean(np.diff(es) ** 2)) / 2
    if not noise2 > 0:
        return False
    stat = sum(g.size * float(g.mean()) ** 2 for g in np.array_split(es, bins)) / noise2
    z = 3.090232306167813  # the normal's 1 - 1e-3 quantile (_MISFIT_P)
    k = bins
    return stat > k * (1 - 2 / (9 * k) + z * np.sqrt(2 / (9 * k))) ** 3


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
        x = data.get(k, 1.0)
        ok = isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0
        if isinstance(x, list):  # one per joint (identified)
            ok = (
                bool(x)
                and all(
                    isinstance(a, (int, float)) and not isinstance(a, bool) and a > 0 for a in x
                )
                and (n is None or len(x) in (1, n))
            )
        if not ok:
            raise ValueError(
                f"{path}: {k} must be a width in rad/s > 0" + " (or one per joint)" + f", got {x!r}"
            )
    v_c, v_s = data.get("v_c", 1e-2), data.get("v_s", 5e-2)
    return FrictionModel(
        vals["viscous"], vals["coulomb"], vals["offset"], vals["stribeck"],
        np.asarray(v_c, np.float64) if isinstance(v_c, list) else float(v_c),
        np.asarray(v_s, np.float64) if isinstance(v_s, list) else float(v_s),
    )  # fmt: skip
