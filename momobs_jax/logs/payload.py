"""A rigid payload on a robot's body: the model with it attached, its torque on a log, and its
identification from contact-free motion, jointly with friction and offsets (docs/logs.md,
"Payload").

A payload rigidly fixed to body ``b`` adds ``L_P = 1/2 V^T I_P V - V_P(q)`` to the
Lagrangian, ``V = J_b(q) qd`` the body's twist. Its 10 inertial parameters,

    pi = (m, m c_x, m c_y, m c_z, I_xx, I_yy, I_zz, I_xy, I_xz, I_yz)

(``c`` the centre of mass and ``I`` the inertia about the body frame's origin, both in the
body's frame), enter the joint momentum ``p_P = M_P(q) qd`` and ``beta_P = C_P^T qd - g_P``
linearly: ``p_P = Y_p(q, qd) pi``, ``beta_P = Y_b(q, qd) pi``. A robot model without the
payload sees it as the external torque ``tau_P = beta_P - d/dt p_P``, so over a window of
``N`` samples the balance of :mod:`momobs_jax.logs.friction` becomes

    p[k+N] - p[k] - dt sum_j (tau_j + beta_j)
        = dt sum_j f(qd_j) + (dt sum_j Y_b[j] - (Y_p[k+N] - Y_p[k])) pi

linear in the friction, the offsets and ``pi`` at once, with no acceleration. ``Y_p`` and
``Y_b`` are exact: MuJoCo's ``M qd`` and ``C^T qd - g`` of the robot with payloads of 10
linearly independent parameter vectors, less those of the robot without, solved for the
linear map (:func:`payload_regressor`).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

from momobs_jax.logs.friction import (
    _PARTS,
    FrictionFit,
    FrictionModel,
    _design,
    _select,
    balance_windows,
    friction_torque,
    window_sums,
)
from momobs_jax.logs.joint_log import Fix, JointLog, LogError, LogWarning, check_robot_order

#: the 10 inertial parameters, in the order of ``Payload.parameters()``
PARAMETERS = ("mass", "mcx", "mcy", "mcz", "ixx", "iyy", "izz", "ixy", "ixz", "iyz")
_UPPER = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # the 6 inertia entries of pi


class Payload(NamedTuple):
    """A rigid payload on ``body``: ``mass`` (kg), ``com`` ``(3,)`` (m, in the body's frame)
    and ``inertia`` ``(3, 3)`` about the centre of mass, in the body's axes (kg m²)."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    body: str

    def parameters(self) -> np.ndarray:
        """``pi`` of the module doc: ``(m, m c, I about the body origin: xx yy zz xy xz yz)``."""
        m, c = float(self.mass), np.asarray(self.com, float)
        i_origin = np.asarray(self.inertia, float) + m * (c @ c * np.eye(3) - np.outer(c, c))
        return np.concatenate([[m], m * c, [i_origin[a, b] for a, b in _UPPER]])

    @staticmethod
    def from_parameters(pi, body: str) -> Payload:
        """The payload of parameters ``pi`` (:meth:`parameters`); ``mass`` must not be 0."""
        pi = np.asarray(pi, float)
        m = float(pi[0])
        c = pi[1:4] / m
        i_origin = np.zeros((3, 3))
        for v, (a, b) in zip(pi[4:], _UPPER, strict=True):
            i_origin[a, b] = i_origin[b, a] = v
        return Payload(m, c, i_origin - m * (c @ c * np.eye(3) - np.outer(c, c)), body)

    def torque(self, log: JointLog, robot) -> np.ndarray:
        """:func:`payload_torque` of this payload on ``log`` (what :func:`compensate` adds)."""
        return payload_torque(log, robot, self)

    def as_dict(self) -> dict:
        return {
            "body": self.body,
            "mass_kg": float(self.mass),
            "com_m": np.asarray(self.com, float).tolist(),
            "inertia_kgm2": np.asarray(self.inertia, float).tolist(),
        }


def _body_name(robot, body: str | None) -> str:
    if body is None:
        return robot.end_body
    if not isinstance(body, str):
        raise ValueError(f"payload body must be a body's name, got {body!r}")
    robot.body_id(body)  # ValueError listing the bodies
    return body


def _inertia_matrix(inertia) -> np.ndarray:
    a = np.zeros((3, 3)) if inertia is None else np.asarray(inertia, float)
    if a.shape == (3,):
        a = np.diag(a)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)) or not np.allclose(a, a.T, atol=1e-12):
        raise ValueError(
            f"payload inertia must be (3,) principal moments or a symmetric (3, 3) matrix about "
            f"the centre of mass in kg m², got {inertia!r}"
        )
    w = np.linalg.eigvalsh(a)
    if w[0] < -1e-9 * max(w[2], 1e-3) or w[2] > w[0] + w[1] + 1e-9:
        raise ValueError(
            f"payload inertia has principal moments {w.tolist()}: not a rigid body's (each >= "
            "0, none above the sum of the other two)"
        )
    return a


def with_payload(robot, mass, com=None, inertia=None, body: str | None = None,
                 name: str = "payload"):  # fmt: skip
    """The robot with a rigid payload fixed to ``body``: a child body ``name`` without joints
    at ``com``, of ``mass`` and ``inertia`` about its centre (MuJoCo's ``fullinertia``).

    Args:
      robot: a :class:`momobs_jax.Robot` (any, edited or not; it is not modified).
      mass: kg, > 0; or a :class:`Payload` (then ``com``, ``inertia`` and ``body`` are its).
      com: ``(3,)`` centre of mass in ``body``'s frame, m.
      inertia: about the centre of mass in ``body``'s axes: ``(3,)`` principal moments or
        ``(3, 3)``, kg m²; None: a point mass.
      body: the body it is fixed to; default :attr:`Robot.end_body`.
      name: the new body's name.

    Returns:
      a new :class:`momobs_jax.Robot` with the same joints.
    """
    from momobs_jax.robots.edit import _compile, spec_of
    from momobs_jax.robots.robot import Robot

    if isinstance(mass, Payload):
        mass, com, inertia, body = mass.mass, mass.com, mass.inertia, mass.body
    body = _body_name(robot, body)
    if not (isinstance(mass, (int, float, np.floating)) and np.isfinite(mass) and mass > 0):
        raise ValueError(f"payload mass must be a finite number of kg > 0, got {mass!r}")
    c = np.asarray(com, float) if com is not None else None
    if c is None or c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"payload com must be a finite (3,) position in m, got {com!r}")
    i_com = _inertia_matrix(inertia)
    spec = spec_of(robot)
    if any(b.name == name for b in spec.bodies):
        raise ValueError(f"{robot.name} already has a body named '{name}': pass another name=")
    child = spec.body(body).add_body(name=name, pos=c.tolist())
    child.explicitinertial = True
    child.mass = float(mass)
    child.ipos = [0.0, 0.0, 0.0]
    # MuJoCo refuses an inertia below mjMINVAL on a moving body: a point mass gets 1e-12 kg m²
    full = i_com + 1e-12 * np.eye(3) * (np.trace(i_com) == 0)
    child.fullinertia = [full[0, 0], full[1, 1], full[2, 2], full[0, 1], full[0, 2], full[1, 2]]
    out = _compile(spec, robot, f"with a payload on '{body}'")
    return Robot.from_mj_model(out.mj_model, f"{robot.name}+{name}", robot.source, spec)


def _momentum_terms(robot, q, qd) -> tuple[np.ndarray, np.ndarray]:
    """``(beta, p)`` at the samples ``q``, ``qd`` in float64: MuJoCo C where it runs, else
    the robot's observer inputs (its float type)."""
    from momobs_jax.sim import native

    zeros = np.zeros_like(q)
    if native.resolve_backend("auto", [robot]) == "mujoco":
        x = native.observer_inputs(robot, q, qd, zeros)
    else:
        from momobs_jax.logs.inputs import observer_inputs
        from momobs_jax.logs.joint_log import make_log

        t = np.arange(q.shape[0], dtype=float)
        x = observer_inputs(make_log(t, q, qd, zeros, None, robot.joint_names), robot)
    return np.asarray(x.beta, np.float64), np.asarray(x.p, np.float64)


#: the payloads whose terms give the regressor: pi_0 + delta_i e_i, each a rigid body
_BASIS = np.array([1.0, 0, 0, 0, 0.1, 0.1, 0.1, 0, 0, 0])[:, None] + np.diag(
    [1.0, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.02, 0.02, 0.02]
)


def payload_regressor(robot, q, qd, body: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(Y_b, Y_p)``, each ``(T, n, 10)``: ``beta_P = Y_b pi`` and ``p_P = Y_p pi`` at the
    samples ``q``, ``qd`` ``(T, n)`` for a payload of parameters ``pi`` on ``body`` (module
    doc). Exact: the terms of 10 models with payloads ``Pi = [pi_1 .. pi_10]`` less the
    robot's, times ``Pi^-1``."""
    return _regressors(robot, _body_name(robot, body), [(q, qd)])[0]


def _basis_robots(robot, body: str):
    """The robot with each payload of ``_BASIS``'s columns: one spec, edited and compiled 10
    times. On MuJoCo C's path only the compiled model is read, so each shares the first
    one's MJX model (putting 10 models on the device would cost more than the fit)."""
    import dataclasses

    from momobs_jax.sim import native

    first = with_payload(robot, Payload.from_parameters(_BASIS[:, 0], body), name="_payload")
    c_path = native.resolve_backend("auto", [robot]) == "mujoco"
    out = [first]
    spec = first.spec
    assert spec is not None
    child = spec.body("_payload")
    for k in range(1, 10):
        p = Payload.from_parameters(_BASIS[:, k], body)
        child.pos = np.asarray(p.com, float).tolist()
        i = p.inertia
        child.fullinertia = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
        child.mass = p.mass
        m = spec.compile()
        out.append(dataclasses.replace(first, mj_model=m) if c_path
                   else type(robot).from_mj_model(m, first.name))  # fmt: skip
    return out


def _regressors(robot, body: str, samples):
    """:func:`payload_regressor`'s ``(Y_b, Y_p)`` at each ``(q, qd)`` of ``samples``."""
    basis = _basis_robots(robot, body)
    inv = np.linalg.inv(_BASIS)
    out = []
    for q, qd in samples:
        q, qd = np.asarray(q, np.float64), np.asarray(qd, np.float64)
        beta0, p0 = _momentum_terms(robot, q, qd)
        terms = [_momentum_terms(r, q, qd) for r in basis]
        d_beta = np.stack([b - beta0 for b, _ in terms], -1)
        d_p = np.stack([p - p0 for _, p in terms], -1)
        out.append((d_beta @ inv, d_p @ inv))
    return out


def payload_torque(log: JointLog, robot, payload: Payload) -> np.ndarray:
    """``(T, n)`` ``tau_P[k] = beta_P[k] - (p_P[k+1] - p_P[k]) / dt``: the payload's torque
    as a model without it sees it (module doc), the momentum's forward difference at the
    last sample repeated, by :func:`payload_regressor` (any parameters, a rigid body's or
    not). Added to the logged torque (:func:`compensate`), the first-order observer on
    ``robot`` gives exactly its estimate on ``with_payload(robot, payload)``: the differences
    telescope in its integral (tested to round-off)."""
    from momobs_jax.logs.friction import uniform_dt

    check_robot_order(log, robot, "payload_torque")
    dt = uniform_dt(log.t, log.source or "log")
    assert log.qd is not None
    # by the regressor, linear in pi: an identified inertia need not be a rigid body's
    ((y_b, y_p),) = _regressors(robot, _body_name(robot, payload.body), [(log.q, log.qd)])
    pi = payload.parameters()
    beta, p = y_b @ pi, y_p @ pi
    dp = np.diff(p, axis=0) / dt
    return beta - np.concatenate([dp, dp[-1:]], axis=0)


class PayloadFit(NamedTuple):
    """:func:`identify_payload`'s result.

    Attributes:
      payload: the identified :class:`Payload` (inertia 0 with ``inertia=False``).
      stderr: standard errors as a Payload: of the mass, each coordinate of the centre of
        mass, each entry of the inertia (by the delta method from ``cov``).
      parameters: ``(10,)`` ``pi`` (module doc).
      cov: ``(10, 10)`` its covariance (0 where not fit).
      friction: the friction and offsets fit beside it (:class:`~momobs_jax.logs.FrictionFit`,
        its ``torque`` without the payload's part), or None when neither was fit.
      residual_std: ``(n,)`` the windows' residual std as a torque (N·m).
      windows: how many windows; window: samples per window.
    """

    payload: Payload
    stderr: Payload
    parameters: np.ndarray
    cov: np.ndarray
    friction: FrictionFit | None
    residual_std: np.ndarray
    windows: int
    window: int

    def table(self) -> str:
        """A markdown table of the payload with standard errors."""
        p, s = self.payload, self.stderr
        rows = ["| parameter | value | stderr |", "|---|---|---|",
                f"| mass [kg] | {p.mass:.4g} | {s.mass:.2g} |"]  # fmt: skip
        for i, ax in enumerate("xyz"):
            rows.append(f"| com {ax} [m] | {p.com[i]:.4g} | {s.com[i]:.2g} |")
        if np.any(s.inertia != 0):
            for a, b in _UPPER:
                rows.append(
                    f"| I{'xyz'[a]}{'xyz'[b]} [kg m²] | {p.inertia[a, b]:.4g} | "
                    f"{s.inertia[a, b]:.2g} |"
                )
        return "\n".join(rows)


def identify_payload(
    log: JointLog,
    robot,
    *,
    mask=None,
    body: str | None = None,
    inertia: bool = True,
    friction: bool | FrictionModel = True,
    offsets: bool = True,
    window: int = 20,
    v_c: float | str = "identify",
    iterations: int = 6,
) -> PayloadFit:
    """Identify a rigid payload on ``body`` from contact-free motion, with the joints' friction
    and offsets in the same least squares (module doc).

    The windows' residuals are correlated across joints (the velocity noise enters through
    ``M(q) qd``), so the fit is generalised least squares: ordinary least squares first, the
    joints' residual covariance ``S`` from it, then the windows whitened by ``S^-1/2``; the
    covariance of the parameters is ``s² (A^T A)^-1`` of the whitened problem.

    Args:
      log: a uniform log with velocities, joints in ``robot``'s order; ``robot``: the model
        without the payload.
      mask: ``(T,)`` True on contact-free samples (default: all).
      body: the body the payload is fixed to (default :attr:`Robot.end_body`).
      inertia: fit the payload's inertia too (default: all 10 parameters, exact for a rigid
        body); False: a point mass, the inertia about its centre 0 (4 parameters, the point
        mass's inertia about the body origin by fixed-point iteration on ``m c``): fewer
        unknowns for a short log, a model error for a payload that has inertia
        (benchmarks/identify.py: centre of mass off by 2.4 mm and friction by 14 % for a
        1.5 kg box on arm7, against 0.09 mm and 4.7 % with its inertia).
      friction: True: identify viscous + Coulomb per joint (width ``v_c``: fixed, or
        ``"identify"`` (default): per joint by variable projection with the payload's part removed,
        alternated with the joint fit ``iterations`` times at most, the model per joint by
        BIC, as :func:`~momobs_jax.logs.identify_friction`); a :class:`FrictionModel`:
        known, compensated, not fit (its offsets too unless ``offsets``); False: none.
      offsets: fit a constant offset per joint.
      window: samples per window.

    Returns:
      a :class:`PayloadFit`.

    Raises:
      LogError: too few windows, or too little motion to identify the payload (its mass or
        centre of mass not determined by the data: the arm must move through poses that turn
        the body relative to gravity), naming ``mask``.
    """
    check_robot_order(log, robot, "identify_payload")
    body = _body_name(robot, body)
    identify = isinstance(v_c, str)
    if identify and v_c != "identify":
        raise ValueError(f"v_c must be a width in rad/s or 'identify', got {v_c!r}")
    if not identify and not (isinstance(v_c, (int, float)) and v_c > 0):
        raise ValueError(f"v_c must be a width in rad/s > 0 or 'identify', got {v_c!r}")
    if not (isinstance(friction, (bool, FrictionModel))):
        raise ValueError(f"friction must be True, False or a FrictionModel, got {friction!r}")
    n_pi = 10 if inertia else 4
    fit_friction = friction is True
    known = friction if isinstance(friction, FrictionModel) else None
    n = log.n
    n_free = n_pi + n * (2 * fit_friction + offsets)
    bal = balance_windows(log, robot, mask, window, max(2 * n_free // n + 2, 8),
                          "the payload fit")  # fmt: skip
    dt, starts, y, qd, idx = bal.dt, bal.starts, bal.y, bal.qd, bal.idx
    W = starts.size
    if known is not None:
        k = known if offsets is False else known._replace(offset=np.zeros(n))
        y = y - dt * window_sums(friction_torque(k, qd), window)[starts]
    # the regressor at the windows' samples only
    need = np.unique(np.concatenate([idx.ravel(), starts + window]))
    (y_b, y_p), (g_b, _) = _regressors(
        robot, body, [(log.q[need], qd[need]), (log.q[starts], np.zeros((W, n)))]
    )
    excitation = _excitation(-g_b[:, :, :4], offsets or fit_friction)
    if excitation < MIN_EXCITATION:  # before any fit: holding still, or nearly
        _too_little(log, body, excitation, f"below {MIN_EXCITATION:g}")
    at = np.searchsorted(need, idx)  # (W, N) rows of need
    g = dt * y_b[at].sum(axis=1) - (y_p[np.searchsorted(need, starts + window)]
                                   - y_p[np.searchsorted(need, starts)])  # fmt: skip
    # g: (W, n, 10) the payload's columns of every window and joint

    fam = ["coulomb" if fit_friction else ("offset" if offsets else "none")] * n
    widths = np.full(n, 1e-2 if identify else float(v_c))
    se_widths = np.zeros(n)
    i_origin = np.zeros(6)  # the point mass's inertia about the origin (inertia=False)
    for _ in range(max(1, iterations if (identify and fit_friction) or not inertia else 1)):
        cols = [_cols(f, offsets) for f in fam]
        a, names = _assemble(qd[idx], g, cols, widths, dt, n_pi)
        rhs = y - (g[:, :, 4:] @ i_origin if not inertia else 0.0)
        theta, cov, resid, rank = _gls(a, rhs)
        pi = theta[:n_pi]
        if not inertia:
            i_origin = _point_inertia(pi)
        if identify and fit_friction:
            y_f = y - g @ np.r_[pi, i_origin] if not inertia else y - g @ pi
            new = []
            for j in range(n):
                f, _, _, _, wj, sej, _, _ = _select(qd[idx, j], y_f[:, j], dt, 5e-2, False)
                new.append((f, wj, sej))
            changed = any(f != fam[j] or abs(np.log(w / widths[j])) > 1e-4
                          for j, (f, w, _) in enumerate(new))  # fmt: skip
            fam = [f for f, _, _ in new]
            widths = np.array([w if f != "viscous" else 1e-2 for f, w, _ in new])
            se_widths = np.array([s if f != "viscous" else 0.0 for f, _, s in new])
            if not changed:
                break
    # the final fit at the final widths and families
    cols = [_cols(f, offsets) for f in fam]
    a, names = _assemble(qd[idx], g, cols, widths, dt, n_pi)
    rhs = y - (g[:, :, 4:] @ i_origin if not inertia else 0.0)
    theta, cov, resid, rank = _gls(a, rhs)
    if rank < a.shape[-1]:
        _too_little(log, body, excitation, f"the regressor has rank {rank} of {a.shape[-1]}")
    pi = np.r_[theta[:n_pi], i_origin] if not inertia else theta[:n_pi]
    cov_pi = np.zeros((10, 10))
    cov_pi[:n_pi, :n_pi] = cov[:n_pi, :n_pi]
    payload, stderr = _payload_stats(pi, cov_pi, body, inertia)
    if not inertia:  # a point mass: exactly none about its centre (not round-off's)
        payload = payload._replace(inertia=np.zeros((3, 3)))
    m_ref = max(abs(payload.mass), 0.1)
    if stderr.mass > 0.05 * m_ref or np.max(stderr.com) > 0.01:
        warnings.warn(
            f"payload on '{body}' poorly determined: mass {payload.mass:.3g} ± "
            f"{stderr.mass:.2g} kg, centre of mass ± {1e3 * np.max(stderr.com):.2g} mm; a "
            "longer or livelier contact-free stretch narrows it",
            LogWarning,
            stacklevel=2,
        )
    resid_std = np.sqrt(np.sum(resid**2, 0) / max(W - a.shape[-1] / n, 1)) / (dt * window)
    ffit = None
    if fit_friction or offsets:
        ffit = _friction_fit(theta, cov, names, fam, widths, se_widths, identify, known, n,
                             resid, y - g @ pi, bal, dt, window, resid_std)  # fmt: skip
    return PayloadFit(payload, stderr, pi, cov_pi, ffit, resid_std, int(W), window)


#: a length that puts the centre of mass's columns on the mass's scale (m)
_LENGTH = 0.1
#: :func:`_excitation` below this: too little motion to identify a payload
MIN_EXCITATION = 0.01


def _excitation(grav, centred: bool) -> float:
    """How well the poses of the windows determine a payload's mass and centre of mass from
    its gravity torque ``grav`` ``(W, n, 4)`` (the regressor of ``(m, m c)`` at rest): the
    smallest singular value of the columns of ``(m, m c / L)`` (``L`` = 0.1 m), each joint's
    mean over the windows removed where offsets are fit (a constant torque is theirs), over
    the largest singular value of the columns as they are. 0 holding still; on arm7, about 0.2
    x the amplitude in rad of a swing of every joint (0.15 for 0.6 rad)."""
    a = grav * np.r_[1.0, _LENGTH, _LENGTH, _LENGTH]
    top = np.linalg.svd(a.reshape(-1, 4), compute_uv=False)[0]
    if centred:
        a = a - a.mean(axis=0)
    low = np.linalg.svd(a.reshape(-1, 4), compute_uv=False)[-1]
    return float(low / top) if top > 0 else 0.0


def _too_little(log, body: str, excitation: float, why: str) -> None:
    raise LogError(
        f"{log.source or 'log'}: too little motion to identify a payload on '{body}' (its "
        f"poses' excitation {excitation:.2g}, {why}): give a contact-free stretch (",
        Fix("mask"),
        ") where the arm moves through poses that turn the body relative to gravity",
    )


def _point_inertia(pi4) -> np.ndarray:
    """The 6 inertia entries about the body origin of a point mass of ``(m, m c)``:
    ``m (|c|² 1 - c c^T) = (|h|² 1 - h h^T) / m``, ``h = m c`` (0 for a mass near 0)."""
    m, h = float(pi4[0]), np.asarray(pi4[1:4], float)
    if abs(m) < 1e-9:
        return np.zeros(6)
    i_origin = (h @ h * np.eye(3) - np.outer(h, h)) / m
    return np.array([i_origin[a, b] for a, b in _UPPER])


def _cols(family: str, offsets: bool) -> tuple[int, ...]:
    """A joint's friction columns (friction.py's: 0 viscous, 1 Coulomb, 2 offset)."""
    if family in ("offset", "none"):
        return (2,) if offsets else ()
    return tuple(c for c in _PARTS[family] if c != 2 or offsets)


def _assemble(qw, g, cols, widths, dt, n_pi):
    """``(W, n, P)`` the joint problem's columns: the payload's ``n_pi`` shared columns,
    then each joint's friction columns (zero on the other joints); and their names."""
    W, n = g.shape[:2]
    blocks = [g[:, :, :n_pi]]
    names = [(-1, i) for i in range(n_pi)]
    for j in range(n):
        if not cols[j]:
            continue
        x = _design(qw[:, :, j], float(widths[j]), 5e-2, cols[j], dt)  # (W, k)
        b = np.zeros((W, n, len(cols[j])))
        b[:, j, :] = x
        blocks.append(b)
        names += [(j, c) for c in cols[j]]
    return np.concatenate(blocks, axis=-1), names


def _gls(a, y):
    """Feasible generalised least squares of ``y (W, n) = a (W, n, P) theta`` with residuals
    correlated across joints (the class doc of :func:`identify_payload`): ``(theta, cov,
    residuals (W, n), rank)``."""
    W, n, P = a.shape
    theta, *_ = np.linalg.lstsq(a.reshape(W * n, P), y.reshape(-1), rcond=None)
    e = y - a @ theta
    s = e.T @ e / W + 1e-300 * np.eye(n)
    chol = np.linalg.cholesky(s)
    li = np.linalg.inv(chol)  # whiten: e_w = L^-1 e per window
    aw = np.einsum("kj,wjp->wkp", li, a).reshape(W * n, P)
    yw = (y @ li.T).reshape(-1)
    theta, _, rank, sv = np.linalg.lstsq(aw, yw, rcond=None)
    ew = yw - aw @ theta
    s2 = float(ew @ ew) / max(W * n - P, 1)
    cov = s2 * np.linalg.pinv(aw.T @ aw)
    return theta, cov, y - a @ theta, int(rank)


def _payload_stats(pi, cov, body, inertia):
    """The payload of ``pi`` and its standard errors by the delta method (a numerical
    Jacobian of ``pi -> (m, c, I_com)``, central differences)."""
    payload = Payload.from_parameters(pi, body)

    def flat(x):
        p = Payload.from_parameters(x, body)
        return np.r_[p.mass, p.com, np.asarray(p.inertia).ravel()]

    h = 1e-6 * np.maximum(np.abs(pi), 1e-3)
    jac = np.stack([(flat(pi + h[i] * e) - flat(pi - h[i] * e)) / (2 * h[i])
                    for i, e in enumerate(np.eye(10))], axis=1)  # fmt: skip
    se = np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0))
    inertia_se = se[4:].reshape(3, 3) if inertia else np.zeros((3, 3))
    return payload, Payload(float(se[0]), se[1:4], inertia_se, body)


def _friction_fit(theta, cov, names, fam, widths, se_widths, identify, known, n, resid,
                  y_f, bal, dt, window, resid_std) -> FrictionFit:  # fmt: skip
    """The friction and offsets of the joint fit as a :class:`FrictionFit` (``torque`` the
    windows' balance less the payload's part)."""
    vals = np.zeros((4, n))
    ses = np.zeros((4, n))
    for i, (j, c) in enumerate(names):
        if j >= 0:
            vals[c, j], ses[c, j] = theta[i], np.sqrt(max(cov[i, i], 0.0))
    base = known if known is not None else FrictionModel.zeros(n)
    wid = widths if identify else float(widths[0])
    model = FrictionModel(
        vals[0] if known is None else np.asarray(base.viscous, float),
        vals[1] if known is None else np.asarray(base.coulomb, float),
        vals[2] if any(c == 2 for _, c in names) else np.asarray(base.offset, float) * 1.0,
        np.zeros(n) if known is None else np.asarray(base.stribeck, float),
        wid if known is None else base.v_c,
        5e-2 if known is None else base.v_s,
    )
    stderr = FrictionModel(ses[0], ses[1], ses[2], np.zeros(n),
                           se_widths if identify else float(widths[0]), model.v_s)  # fmt: skip
    var = np.var(y_f, axis=0)
    r2 = np.where(var > 0, 1 - np.mean(resid**2, axis=0) / np.where(var > 0, var, 1), 0.0)
    family = tuple("viscous" if f in ("offset", "none") else f for f in fam)
    return FrictionFit(model, stderr, resid_std, r2, int(bal.starts.size), window,
                       bal.v_mean, y_f / (dt * window), family)  # fmt: skip
