"""One robot log in memory: time, joint positions, velocities, torques (docs/logs.md).

Every reader (:mod:`momobs_jax.logs.csv`, :mod:`momobs_jax.logs.rosbag`) returns a
:class:`JointLog` with its columns in the *log's* joint order; :func:`match_joints` reorders
them to a robot's joints by name. The checks here run on the host, on numpy arrays, before any
compute: NaN rows (counted, refused or skipped), time going backwards (refused, with the first
place it happens), and units that look wrong (degrees for radians, velocities that do not
match the positions) warned about.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np


class LogWarning(UserWarning):
    """Something in a log looks wrong but the log can still be used (units, jitter)."""


class Fix(NamedTuple):
    """An argument of a reader that gets past a :class:`LogError`: ``name`` (a keyword of
    :func:`make_log`, :func:`momobs_jax.logs.resample`, ...) and the ``value`` to give it
    (None: a value of the user's choosing)."""

    name: str
    value: Any = None

    def python(self) -> str:
        return f"{self.name}=" if self.value is None else f"{self.name}={self.value!r}"


class LogError(ValueError):
    """A log that cannot be used as given: one line naming the file.

    The message is built of text and :class:`Fix` parts; ``str(err)`` spells each fix as a
    Python keyword (``nan='skip'``) and :meth:`spelled` as a front end does (``momobs
    replay``'s ``--nan skip``, ``momobs tune``'s ``[log] nan = 'skip'``), so that nobody is
    told to pass a flag of another command. ``argument``: the input of
    :func:`momobs_jax.logs.prepare_log` the error is about (``"path"``: the file and its
    content, ``"quiet"``, ``"friction"``), for a front end that names its own key for each;
    None elsewhere."""

    def __init__(self, *parts: str | Fix, argument: str | None = None):
        self.parts = parts
        self.argument = argument
        super().__init__(self.spelled(Fix.python))

    @property
    def fixes(self) -> tuple[Fix, ...]:
        return tuple(p for p in self.parts if isinstance(p, Fix))

    def spelled(self, spell: Callable[[Fix], str]) -> str:
        """The message with each fix written by ``spell``."""
        return "".join(spell(p) if isinstance(p, Fix) else p for p in self.parts)


class JointLog(NamedTuple):
    """A log of joint signals; arrays are numpy float64 (host data, not traced).

    Attributes:
      t: ``(T,)`` time stamps in seconds (not necessarily uniform: see
        :func:`momobs_jax.logs.resample`).
      q: ``(T, n)`` joint positions (rad or m).
      qd: ``(T, n)`` joint velocities, or ``None`` when the log has none
        (:func:`momobs_jax.logs.with_velocities` derives them).
      tau: ``(T, n)`` joint torques the observer treats as known (N·m or N): the measured
        joint torque (libfranka ``tau_J``, FRI ``measuredTorque``, ``JointState.effort``).
      tau_ext_ref: ``(T, n)`` the log's own external-torque estimate (libfranka
        ``tau_ext_hat_filtered``, FRI ``externalTorque``), or ``None``.
      joints: the ``n`` joint names, in column order.
      source: where the log came from (a path, a preset, a topic), for reports.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray | None
    tau: np.ndarray
    tau_ext_ref: np.ndarray | None
    joints: tuple[str, ...]
    source: str = ""

    @property
    def n(self) -> int:
        return self.q.shape[1]

    @property
    def samples(self) -> int:
        return self.t.shape[0]

    def select(self, rows) -> JointLog:
        """The log restricted to ``rows`` (a boolean mask or an index array)."""
        return JointLog(
            self.t[rows],
            self.q[rows],
            None if self.qd is None else self.qd[rows],
            self.tau[rows],
            None if self.tau_ext_ref is None else self.tau_ext_ref[rows],
            self.joints,
            self.source,
        )


SIGNALS = ("q", "qd", "tau", "tau_ext_ref")


def make_log(t, q, qd, tau, tau_ext_ref=None, joints=None, source="", *, nan="refuse") -> JointLog:
    """Build a checked :class:`JointLog` from arrays.

    Args:
      t: ``(T,)`` seconds; q, tau: ``(T, n)``; qd, tau_ext_ref: ``(T, n)`` or ``None``.
      joints: ``n`` names (default the positional labels ``#0 .. #{n-1}``, which
        :func:`match_joints` refuses to guess from).
      source: a label.
      nan: ``"refuse"`` (default) raises on rows with NaN/inf, saying how many and where;
        ``"skip"`` drops those rows (a warning says how many).

    Raises:
      ValueError: shapes that disagree, fewer than 2 samples, NaN rows with ``nan="refuse"``,
        time going backwards (see :func:`check_time`).
    """
    if nan not in ("refuse", "skip"):
        raise ValueError(f"nan must be 'refuse' or 'skip', got {nan!r}")
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t must be (T,) time stamps in seconds, got shape {t.shape}")
    arrays: dict[str, Any] = {}  # None for an absent optional signal
    for name, x in (("q", q), ("qd", qd), ("tau", tau), ("tau_ext_ref", tau_ext_ref)):
        if x is None:
            if name in ("q", "tau"):
                raise ValueError(f"{name} is required (T, n)")
            arrays[name] = None
            continue
        a = np.asarray(x, dtype=np.float64)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[0] != t.shape[0]:
            raise ValueError(
                f"{name} must be (T, n) with T = {t.shape[0]} samples (as t), got shape {a.shape}"
            )
        arrays[name] = a
    n = arrays["q"].shape[1]
    for name, a in arrays.items():
        if a is not None and a.shape[1] != n:
            raise ValueError(f"{name} has {a.shape[1]} joints but q has {n}")
    # unnamed columns get positional labels no robot joint is called, so that matching them
    # by name fails loudly instead of shifting columns onto look-alike names
    names = tuple(f"#{i}" for i in range(n)) if joints is None else tuple(map(str, joints))
    if len(names) != n:
        raise ValueError(f"joints has {len(names)} names but the signals have {n} columns")
    if len(set(names)) != n:
        dup = sorted({j for j in names if names.count(j) > 1})
        raise ValueError(f"joint names repeat: {dup}; every column needs its own joint")
    bad = ~np.isfinite(t)
    for a in arrays.values():
        if a is not None:
            bad |= ~np.all(np.isfinite(a), axis=1)
    if bad.any():
        where = np.flatnonzero(bad)
        msg = (
            f"{source or 'log'}: {bad.sum()} of {t.shape[0]} rows hold NaN or inf (first at row "
            f"{where[0]}, t = {t[where[0]]:.6g} s)"
        )
        if nan == "refuse":
            raise LogError(msg + "; pass ", Fix("nan", "skip"), " to drop them, or clean the log")
        warnings.warn(msg + "; skipped", LogWarning, stacklevel=2)
        keep = ~bad
        t = t[keep]
        arrays = {k: None if a is None else a[keep] for k, a in arrays.items()}
    if t.shape[0] < 2:
        raise ValueError(f"{source or 'log'}: needs at least 2 samples, got {t.shape[0]}")
    check_time(t, source)
    return JointLog(
        t, arrays["q"], arrays["qd"], arrays["tau"], arrays["tau_ext_ref"], names, source
    )


def check_time(t: np.ndarray, source: str = "") -> None:
    """Refuse time going backwards: ``ValueError`` naming the first sample where
    ``t[k+1] < t[k]`` and how many such places there are. Repeated stamps (``t[k+1] ==
    t[k]``) pass here; :func:`momobs_jax.logs.timing_report` counts them and
    :func:`momobs_jax.logs.resample` drops them."""
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = back[0]
        raise ValueError(
            f"{source or 'log'}: time goes backwards at row {k + 1} ({t[k]:.9g} s -> "
            f"{t[k + 1]:.9g} s; {back.size} place(s) in all); sort the log by time or fix its "
            "clock before using it"
        )


def joint_ranges(robot) -> tuple[np.ndarray, np.ndarray]:
    """A robot's joints as :func:`check_units` takes them: ``(n,)`` True for hinges, and
    ``(n, 2)`` position ranges (rad or m; NaN for a joint without limits), in
    ``robot.joint_names`` order (MuJoCo's ``jnt_type``, ``jnt_limited``, ``jnt_range``)."""
    m = robot.mj_model
    hinge = np.asarray(m.jnt_type) == 3  # mjJNT_HINGE
    ranges = np.asarray(m.jnt_range, np.float64).reshape(-1, 2).copy()
    ranges[~np.asarray(m.jnt_limited, bool)] = np.nan
    return hinge, ranges


def check_robot_order(log: JointLog, robot, what: str, *, velocities: bool = True) -> None:
    """``ValueError`` naming ``what`` unless ``log`` holds ``robot``'s joints in the robot's
    order (:func:`match_joints` puts them there) and, with ``velocities``, has velocities."""
    if velocities and log.qd is None:
        raise ValueError(f"{what} needs velocities; derive them first (with_velocities)")
    if tuple(log.joints) != tuple(robot.joint_names):
        raise ValueError(
            f"{what}: the log's joints {list(log.joints)} are not the robot's "
            f"{list(robot.joint_names)} in order; match them first (match_joints)"
        )


def check_units(
    log: JointLog,
    robot=None,
    *,
    revolute=None,
    ranges=None,
    max_turns: float = 2.0,
    margin: float = 0.1,
) -> list[str]:
    """Warn (:class:`LogWarning`) about units that look wrong; returns the messages.

    - positions outside a joint's range (``robot``'s limits, or ``ranges``) by more than
      ``margin`` of its width: in degrees when ``q * pi / 180`` lies within the range (a
      motion of a few degrees is enough to tell), otherwise of another unit, offset or joint;
    - positions in degrees on a joint without limits: a hinge with ``|q| > max_turns * 2 pi``
      (no arm joint turns that far; degrees of an ordinary pose do);
    - velocities not in the positions' units: the logged ``qd`` and the central difference
      of ``q`` disagree by a factor far from 1 (a least-squares scale outside [0.5, 2], as
      degrees/s against rad would give 57).

    Args:
      log: the log, its columns in ``robot``'s joint order (:func:`match_joints`) when a
        robot is given.
      robot: the robot whose joints the log holds (:func:`joint_ranges`); or give
      revolute: ``(n,)`` booleans, True for hinge joints (default: every joint), and
      ranges: ``(n, 2)`` ``[low, high]`` positions (rad or m), NaN where a joint has no
        limits (default: none).
      max_turns: the position bound of a hinge without limits, in turns.
      margin: how far outside its range a joint's positions must go, as a fraction of the
        range's width, to be warned about (real joints stop at their limits).
    """
    if robot is not None:
        check_robot_order(log, robot, "check_units", velocities=False)
        revolute, ranges = joint_ranges(robot)
    msgs = []
    rev = np.ones(log.n, bool) if revolute is None else np.asarray(revolute, bool)
    lim = np.full((log.n, 2), np.nan) if ranges is None else np.asarray(ranges, np.float64)
    if rev.shape != (log.n,) or lim.shape != (log.n, 2):
        raise ValueError(
            f"check_units: revolute must be ({log.n},) and ranges ({log.n}, 2) for the log's "
            f"{log.n} joints, got {rev.shape} and {lim.shape}"
        )
    lo, hi = np.min(log.q, axis=0), np.max(log.q, axis=0)
    for i in range(log.n):
        name, (a, b) = log.joints[i], lim[i]
        unit = "rad" if rev[i] else "m"
        if np.isfinite(a) and np.isfinite(b):
            slack = margin * (b - a)
            if lo[i] >= a - slack and hi[i] <= b + slack:
                continue
            seen = (
                f"q spans [{lo[i]:.4g}, {hi[i]:.4g}], outside its range [{a:.4g}, {b:.4g}] {unit}"
            )
            d_lo, d_hi = np.radians([lo[i], hi[i]])
            if rev[i] and d_lo >= a - slack and d_hi <= b + slack:
                msgs.append(
                    f"joint '{name}': {seen} but within it in degrees ({d_lo:.4g} to "
                    f"{d_hi:.4g} rad); are the positions in degrees? convert them to rad "
                    f"(x pi/180; in a CSV mapping: q_scale = {np.pi / 180!r})"
                )
            else:
                msgs.append(
                    f"joint '{name}': {seen} by more than {margin:.0%} of its width; are "
                    f"the positions in another unit (degrees, mm), offset, or another "
                    "joint's column? (a CSV mapping scales them with q_scale)"
                )
        elif rev[i] and max(-lo[i], hi[i]) > max_turns * 2 * np.pi:
            msgs.append(
                f"joint '{name}': |q| reaches {max(-lo[i], hi[i]):.4g}, more than "
                f"{max_turns:g} turns; are the positions in degrees? convert them to rad "
                f"(x pi/180; in a CSV mapping: q_scale = {np.pi / 180!r})"
            )
    if log.qd is not None and log.samples >= 5:
        dt = np.diff(log.t)
        ok = dt > 0
        if int(ok.sum()) >= 3:
            dq = np.diff(log.q, axis=0)[ok] / dt[ok, None]
            v = 0.5 * (log.qd[1:] + log.qd[:-1])[ok]
            for j in range(log.n):
                num, den = float(v[:, j] @ dq[:, j]), float(dq[:, j] @ dq[:, j])
                moving = np.sqrt(den / dq.shape[0]) > 1e-3  # rad/s RMS: the joint moves
                if not moving:
                    continue
                scale = num / den
                if not 0.5 <= scale <= 2.0:
                    msgs.append(
                        f"joint '{log.joints[j]}': logged velocities are {scale:.3g} x the "
                        "derivative of the positions; different units (deg/s vs rad?) or "
                        "another joint's column?"
                    )
    for m in msgs:
        warnings.warn(f"{log.source or 'log'}: {m}", LogWarning, stacklevel=2)
    return msgs


def match_joints(log: JointLog, robot_joints, *, source: str | None = None) -> JointLog:
    """Reorder the log's columns to ``robot_joints`` (a robot's ``joint_names``), by name.

    The log may hold its joints in any order and may carry extra joints (a gripper's
    fingers), which are dropped. Every robot joint must be in the log.

    Raises:
      ValueError: listing the robot joints the log lacks, beside the log's own names and
        the robot's, so a renaming map is easy to write.
    """
    robot_joints = tuple(robot_joints)
    missing = [j for j in robot_joints if j not in log.joints]
    if missing and all(j.startswith("#") for j in log.joints):
        raise ValueError(
            f"{source or log.source or 'log'}: the log's {log.n} joint columns carry no names "
            f"({log.joints[0]}..{log.joints[-1]}); give them in column order (joints=[...] or "
            f"'joints' in the CSV mapping), e.g. the robot's {list(robot_joints)}"
        )
    if missing:
        unknown = [j for j in log.joints if j not in robot_joints]
        raise ValueError(
            f"{source or log.source or 'log'}: robot joint(s) {missing} are not in the log; "
            f"the log has {list(log.joints)} (unknown to the robot: {unknown}), the robot has "
            f"{list(robot_joints)}; rename the log's joints (mapping 'joints = [...]' or "
            "rename=) to the robot's"
        )
    idx = np.array([log.joints.index(j) for j in robot_joints])

    def take(a):
        return None if a is None else a[:, idx]

    return JointLog(
        log.t, take(log.q), take(log.qd), take(log.tau), take(log.tau_ext_ref), robot_joints,
        log.source,
    )  # fmt: skip


def unnamed(log: JointLog) -> bool:
    """True when the log's columns carry no joint names (the positional ``#0..`` labels of
    :func:`make_log`: a preset's CSV columns, libfranka's or FRI's, name no joints)."""
    return all(j == f"#{i}" for i, j in enumerate(log.joints))


def name_joints(log: JointLog, names, *, source: str | None = None) -> JointLog:
    """The log with columns that carry no names (:func:`unnamed`) named ``names``, in column
    order (a preset's columns are the joints 1..n in order); a log whose columns carry names
    (a mapping's ``joints``, a rosbag's ``JointState.name``) is returned as it is, for
    :func:`match_joints` to match by name, never by position.

    Raises:
      ValueError: unnamed columns of another count than ``names``.
    """
    names = tuple(names)
    if not unnamed(log):
        return log
    if len(names) != log.n:
        raise ValueError(
            f"{source or log.source or 'log'}: the log's {log.n} joint columns carry no names "
            f"and the robot has {len(names)} joints {list(names)}; name the columns in the "
            "CSV mapping (joints = [...], in column order)"
        )
    return log._replace(joints=names)


def rename_joints(log: JointLog, mapping: dict[str, str]) -> JointLog:
    """The log with joints renamed by ``mapping`` (``{log name: robot name}``); names not in
    the mapping stay. ``ValueError`` for a mapping key the log does not have."""
    unknown = [k for k in mapping if k not in log.joints]
    if unknown:
        raise ValueError(f"rename: {unknown} are not joints of the log; it has {list(log.joints)}")
    return log._replace(joints=tuple(mapping.get(j, j) for j in log.joints))
