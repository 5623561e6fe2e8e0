"""What gets deployed: a checked record of gains, sample period, thresholds and friction.

Every exporter (ROS 2, libfranka, C header, JSON) and :class:`OnlineObserver` start from a
:class:`Deployment` built by :func:`load_deployment`, which reads the tuner's ``gains.json``
(or takes a gain pytree) and checks everything before anything is written:

- gains finite, > 0 and at most 1e9 (always; ``momobs_jax.gains_file.check_gain``: a NaN or
  absurd gain cannot be forced through), thresholds finite, > 0 and at most 1e6 N·m;
- the sample period: ``dt=``, the file's ``dt`` (the period it was tuned at) or the robot's
  timestep; the file's and the robot's disagreeing are refused (``dt=`` chooses), a ``dt=``
  other than the file's unless ``force=True``;
- a convergence guarantee for SOSM/SOSML at the file's ``delta`` (or the one given; ``delta
  = 0`` otherwise, said so in ``notes``): on every joint, Theorem 1 (``momobs_jax.theorem1``,
  the consistent form) or the SDP certificate (``momobs_jax.certify``; a file's stored
  certificate is re-checked when it is read), and explicit Euler's stability at ``dt``
  (``discrete_stability``): refused unless ``force=True``;
- the robot: a file tuned for another joint count is always refused; for another robot
  (the file's robot name or joint names against ``robot=``) unless ``force=True``;
- thresholds: never invented. They come from ``thresholds=`` (scalar or per joint, N·m or
  N), else a calibration file (``calibration=``: JSON with ``"thresholds"`` and optionally
  ``"wrench_thresholds"``), else the gains file's own ``"thresholds"``; with none, detection
  is off and the record says so (``thresholds is None``). State-dependent thresholds
  (``momobs_jax.detection``: ``base + qd_gain |qd| + qdd_gain |a| + tau_gain |tau|``) come
  from ``thresholds=`` a ``StateThresholds`` or ``Calibration``, or a calibration file with a
  ``"state_thresholds"`` table (:func:`calibration_record`); ``thresholds`` then holds their
  ``base`` and ``state_thresholds`` the rule, which every exporter carries (the C runtime
  evaluates it) or refuses by name (libfranka's collision thresholds are constant).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np

from momobs_jax.detection.conformal import Calibration
from momobs_jax.detection.rule import GAINS as RULE_GAINS
from momobs_jax.detection.rule import StateThresholds, state_thresholds
from momobs_jax.gains_file import GAIN_KINDS, check_gain, check_threshold
from momobs_jax.observers.gains import Gains, SOSMGains, SOSMLGains
from momobs_jax.observers.registry import c_runtime, observer_spec, spec_named

_KINDS = GAIN_KINDS  # observer name -> gain type (the observers' registry)


class ExportError(ValueError):
    """A gains file, an option or a value that cannot be exported (one line, naming it)."""


class ObserverFriction(NamedTuple):
    """Friction compensation of the deployed observer, per joint (scalars broadcast):
    ``tau_f = viscous qd + coulomb tanh(qd / v_c) + offset``, subtracted from the known
    torque (N·m s/rad, N·m, rad/s, N·m; or the slide-joint units)."""

    viscous: Any = 0.0
    coulomb: Any = 0.0
    v_c: Any = 1e-2
    offset: Any = 0.0


class Deployment(NamedTuple):
    """A checked gain set ready to export; arrays are float64 ``(n,)``."""

    observer: str  # "FO", "SOSM" or "SOSML"
    gains: Gains  # leaves float64 (n,)
    n: int
    dt: float | None  # s
    discretization: str  # "explicit" or "implicit"
    robot: str | None  # the robot it was tuned for / checked against
    joint_names: tuple[str, ...] | None
    thresholds: np.ndarray | None  # (n,) detection thresholds, N·m (N)
    threshold_source: str | None
    wrench_thresholds: np.ndarray | None  # (6,) Fx Fy Fz [N], Mx My Mz [N·m]
    state_thresholds: StateThresholds | None  # the state-dependent rule (base = thresholds)
    friction: ObserverFriction | None  # leaves (n,)
    delta: tuple | None  # (d1, d2, d3, d4), each (n,), as checked
    theorem1_ok: bool | None  # None for the FO (no such theorem)
    certified: bool | None  # every joint proven: Theorem 1 or momobs_jax.certify (None: FO)
    source: str  # the file, or "python"
    source_sha256: str | None
    notes: tuple[str, ...]


def _finite_list(where: str, value, n: int | None, *, positive: bool, allow_zero=False,
                 check=None):  # fmt: skip
    """A float64 ``(n,)`` from a scalar or list; ExportError naming ``where``. ``check``:
    ``check_gain`` or ``check_threshold`` (the bounds, ``momobs_jax.gains_file``) on each
    value."""
    if isinstance(value, bool) or value is None:
        raise ExportError(f"{where} must be a number or a list of numbers, got {value!r}")
    try:
        a = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise ExportError(f"{where} must be a number or a list of numbers, got {value!r}") from None
    if a.ndim != 1 or a.size == 0:
        raise ExportError(f"{where} must be a number or a flat list, got shape {a.shape}")
    if n is not None:
        if a.size == 1:
            a = np.full(n, a[0])
        elif a.size != n:
            raise ExportError(f"{where} has {a.size} entries for {n} joints; give {n} or one")
    if not np.all(np.isfinite(a)):
        raise ExportError(f"{where} holds NaN or inf ({a.tolist()}); every value must be finite")
    if positive and not np.all(a > 0 if not allow_zero else a >= 0):
        bound = ">= 0" if allow_zero else "> 0"
        raise ExportError(f"{where} must be {bound}, got {a.tolist()}")
    if check is not None:
        for x in a.tolist():
            check(where, x, ExportError)
    return a


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise ExportError(f"{what} '{path}' does not exist")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ExportError(f"{path}: not valid JSON ({err}); expected {what}") from None
    if not isinstance(data, dict):
        raise ExportError(f"{path}: expected a JSON object ({what})")
    return data


def _gains_from_file(path: Path, observer: str | None):
    """``(kind, values, data, sha256)`` from a ``momobs tune`` gains.json, read and checked
    by ``momobs_jax.load_gains`` (its errors re-raised as :class:`ExportError`)."""
    from momobs_jax.gains_file import GainsFileError, load_gains

    try:
        gains, meta = load_gains(path, observer=observer)
    except GainsFileError as err:
        raise ExportError(str(err)) from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return meta["observer"], gains._asdict(), meta, digest


def _file_robot(data: dict) -> str | None:
    robot = data.get("robot")
    if robot is None and isinstance(data.get("config"), dict):
        problem = data["config"].get("problem")
        if isinstance(problem, dict):
            robot = problem.get("robot")
    return robot if isinstance(robot, str) else None


def _theorem_and_euler(dep: dict, gains: Gains, kind: str, delta, dt, force: bool, notes: list):
    """``(delta, theorem1_ok, certified)``: the guarantee and Euler's stability checked."""
    from momobs_jax.observers.stability import discrete_stability
    from momobs_jax.theory.certify import certify
    from momobs_jax.theory.theorem1 import theorem1

    n = dep["n"]
    ok = certified = None
    if spec_named(kind).appendix is not None:  # Theorem 1 applies (the registry says)
        if delta is None:
            delta = tuple(np.zeros(n) for _ in range(4))
            notes.append("the guarantee checked at delta = 0 (no delta in the file or given)")
        sliding = cast("SOSMGains | SOSMLGains", gains)  # the types with Theorem 1's gains
        margins = theorem1(sliding, delta)
        ok_joint = np.broadcast_to(np.asarray(margins.ok), (n,))
        ok = bool(np.all(ok_joint))
        proven = ok_joint | np.broadcast_to(np.asarray(certify(sliding, delta).ok), (n,))
        certified = bool(np.all(proven))
        if not certified:
            bad = np.flatnonzero(~proven).tolist()
            fails = [
                f
                for f in margins._fields[:-1]
                if np.any(np.broadcast_to(np.asarray(getattr(margins, f)), (n,))[bad] <= 0)
            ]
            message = (
                f"the {kind} gains are neither certified (momobs_jax.certify) nor within Theorem "
                f"1 at joint(s) {bad} (Theorem 1: {', '.join(fails)} <= 0; delta = "
                f"{[np.asarray(d).tolist() for d in delta]})"
            )
            if not force:
                raise ExportError(f"{message}; retune, or pass --force (force=True) to export")
            notes.append(f"FORCED: {message}")
    if dt is not None and dep["discretization"] == "explicit":
        s = discrete_stability(gains, dt)
        stable = np.broadcast_to(np.asarray(s.ok), (n,))
        if not np.all(stable):
            message = (
                f"explicit Euler at dt = {dt:g} s is unstable for the {kind} gains at joint(s) "
                f"{np.flatnonzero(~stable).tolist()} (spectral radius >= 1)"
            )
            if not force:
                raise ExportError(f"{message}; sample faster or pass --force (force=True)")
            notes.append(f"FORCED: {message}")
    return delta, ok, certified


def _seconds(where: str, value) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (math.isfinite(value) and value > 0)
    ):
        raise ExportError(f"{where} must be a number of seconds > 0, got {value!r}")
    return float(value)


def _sample_period(dt, data, robot, source: str, force: bool, notes: list) -> float | None:
    """The sample period, from ``dt=`` (``--dt``), the file's ``dt`` (the period the gains
    were tuned at) and the robot's timestep: one of them alone is used; the file's and the
    robot's disagreeing are refused (``--dt`` chooses); a ``dt=`` other than the file's is
    refused unless ``force`` (the gains were tuned at the file's)."""
    given = None if dt is None else _seconds("dt", dt)
    tuned = None
    if data is not None and data.get("dt") is not None:
        tuned = _seconds(f"{source}: dt", data["dt"])
    timestep = None if robot is None else float(robot.dt)
    if given is not None:
        if tuned is not None and not math.isclose(given, tuned, rel_tol=1e-9):
            message = f"dt = {given!r} s, but {source} was tuned at dt = {tuned!r} s"
            if not force:
                raise ExportError(
                    f"{message}; pass --dt {tuned!r} (dt=), retune at {given!r} s, or pass "
                    f"--force (force=True) to deploy these gains at {given!r} s"
                )
            notes.append(f"FORCED: {message}")
        return given
    if tuned is not None:
        if timestep is not None and not math.isclose(tuned, timestep, rel_tol=1e-9):
            raise ExportError(
                f"{source}: tuned at dt = {tuned!r} s, but robot {robot.name!r} has timestep "
                f"{timestep!r} s; choose: --dt {tuned!r} (dt=, the tuned period) or --dt "
                f"{timestep!r} --force (the robot's)"
            )
        notes.append("dt from the gains file")
        return tuned
    if timestep is not None:
        notes.append(f"dt = the timestep of robot {robot.name!r}")
    return timestep


def observer_friction(friction) -> ObserverFriction:
    """The deployed compensation of a friction model: an :class:`ObserverFriction` (as is),
    an identified ``momobs_jax.logs.FrictionModel``, or a ``friction.json`` path (``momobs
    replay``'s, :func:`momobs_jax.logs.save_friction`'s).

    The identified model is the torque the rigid-body model misses, ``f = -(b qd + c
    tanh(qd / v_c)) + o``, which the observers compensate by taking ``tau + f`` as known
    torque; the runtime subtracts ``tau_f = viscous qd + coulomb tanh(qd / v_c) + offset``:
    the same torque with ``offset = -o``. A Stribeck term, which the runtime lacks, is
    refused."""
    from momobs_jax.logs.friction import FrictionModel, load_friction

    if isinstance(friction, (str, os.PathLike)):
        try:
            friction = load_friction(friction)
        except (ValueError, FileNotFoundError) as err:
            raise ExportError(f"friction: {err}") from None
    if not isinstance(friction, FrictionModel):
        return friction
    if np.any(np.asarray(friction.stribeck) != 0):
        raise ExportError(
            "friction: the model has a Stribeck term, which the C runtime and OnlineObserver "
            "do not compensate; identify it without (stribeck=False) to deploy it"
        )
    return ObserverFriction(
        viscous=friction.viscous, coulomb=friction.coulomb, v_c=friction.v_c,
        offset=-np.asarray(friction.offset, np.float64),
    )  # fmt: skip


def calibration_record(cal: Calibration) -> dict:
    """A calibration file's content (for ``calibration=`` / ``momobs export --calibration``)
    from :func:`momobs_jax.detection.calibrate`'s result: strict-JSON ready."""
    rule = cal.rule.as_json()
    how = {k: v for k, v in cal.as_json().items() if k not in rule}
    return {
        "thresholds": rule.pop("base"),
        "state_thresholds": rule,
        "how": {"method": "split conformal (momobs_jax.detection.calibrate)", **how},
    }


def _rule_from(where: str, table, base: np.ndarray, n: int) -> StateThresholds:
    """A calibration file's ``"state_thresholds"`` table, checked (ExportError naming it)."""
    if not isinstance(table, dict):
        raise ExportError(f"{where} must be a table of {', '.join(RULE_GAINS)}, qdd_cutoff")
    unknown = set(table) - {*RULE_GAINS, "qdd_cutoff"}
    if unknown:
        raise ExportError(f"{where}: unknown key(s) {sorted(unknown)}")
    gains = {
        k: _finite_list(f"{where}.{k}", table.get(k, 0.0), n, positive=True, allow_zero=True)
        for k in RULE_GAINS
    }
    cutoff = table.get("qdd_cutoff", 10.0)
    if isinstance(cutoff, bool) or not isinstance(cutoff, (int, float)):
        raise ExportError(f"{where}.qdd_cutoff must be a frequency in Hz, got {cutoff!r}")
    try:
        return state_thresholds(base, **gains, qdd_cutoff=float(cutoff), n=n)
    except ValueError as err:
        raise ExportError(f"{where}: {err}") from None


def _state_rule(thresholds, n: int) -> StateThresholds:
    rule = thresholds.rule if isinstance(thresholds, Calibration) else thresholds
    if rule.n != n:
        raise ExportError(f"thresholds: a rule for {rule.n} joints, the gains have {n}")
    for name, value in rule._asdict().items():
        if name == "qdd_cutoff":
            continue
        _finite_list(f"thresholds.{name}", value, n, positive=True, allow_zero=name != "base",
                     check=check_threshold if name == "base" else None)  # fmt: skip
    return rule


def _thresholds_from(thresholds, calibration, data, n, notes):
    """``(thresholds, source, wrench, state rule)``."""
    t, source, wrench, rule = _constant_from(thresholds, calibration, data, n, notes)
    if isinstance(thresholds, (StateThresholds, Calibration)):
        rule = _state_rule(thresholds, n)
        t, source = np.asarray(rule.base, np.float64), "given (state-dependent)"
    return t, source, wrench, rule


def _constant_from(thresholds, calibration, data, n, notes):
    wrench = None
    if isinstance(calibration, dict):  # a record of calibrate_from_noise
        how = calibration.get("how", {})
        label = "calibrated from noise" + (
            f" ({', '.join(f'{k}={how[k]}' for k in ('velocity_power', 'seeds', 'margin'))})"
            if isinstance(how, dict) and {"velocity_power", "seeds", "margin"} <= set(how)
            else ""
        )
        cal, path = calibration, label
    elif calibration is not None:
        path = Path(calibration)
        cal = _read_json(path, "a calibration file")
    if calibration is not None:
        if "thresholds" not in cal:
            raise ExportError(f"{path}: no 'thresholds' key (one value per joint, N·m)")
        cal_t = _finite_list(f"{path}: thresholds", cal["thresholds"], n, positive=True,
                             check=check_threshold)  # fmt: skip
        if cal.get("wrench_thresholds") is not None:
            wrench = _finite_list(f"{path}: wrench_thresholds", cal["wrench_thresholds"], 6,
                                  positive=True, check=check_threshold)  # fmt: skip
        rule = None
        if cal.get("state_thresholds") is not None:
            rule = _rule_from(f"{path}: state_thresholds", cal["state_thresholds"], cal_t, n)
        if thresholds is None:
            label = path if isinstance(path, str) else f"calibration file {path}"
            return cal_t, label, wrench, rule
        notes.append(f"thresholds given explicitly; {path}'s joint thresholds not used")
    if isinstance(thresholds, (StateThresholds, Calibration)):
        return None, None, wrench, None  # _thresholds_from takes it
    if thresholds is not None:
        t = _finite_list("thresholds", thresholds, n, positive=True, check=check_threshold)
        return t, "given", wrench, None
    if data is not None and data.get("thresholds") is not None:
        t = _finite_list("gains file: thresholds", data["thresholds"], n, positive=True,
                         check=check_threshold)  # fmt: skip
        if data.get("wrench_thresholds") is not None:
            wrench = _finite_list("gains file: wrench_thresholds", data["wrench_thresholds"],
                                  6, positive=True, check=check_threshold)  # fmt: skip
        return t, "gains file", wrench, None
    notes.append(
        "no thresholds: detection off (pass thresholds=/--thresholds or a calibration file)"
    )
    return None, None, wrench, None


def load_deployment(
    gains,
    *,
    observer: str | None = None,
    robot=None,
    dt: float | None = None,
    thresholds=None,
    calibration=None,
    wrench_thresholds=None,
    friction: ObserverFriction | None = None,
    delta=None,
    joints: int | None = None,
    force: bool = False,
) -> Deployment:
    """Read and check what is to be deployed (see the module docstring).

    Args:
      gains: a ``gains.json`` path (``momobs tune``'s), a gain pytree
        (``FirstOrderGains``/``SOSMGains``/``SOSMLGains``), or a :class:`Deployment`
        (returned as is).
      observer: pick ``"FO"`` from a tuner file that also holds the tuned FO.
      robot: a ``Robot``, or a name or path for ``load_robot``: the joint count must match,
        and the file's robot (or joint names) too unless ``force``; gives joint names and,
        without ``dt``, the sample period (the robot's timestep).
      dt: sample period (s); default: the file's ``dt`` (the period it was tuned at), else
        the robot's timestep. A file's ``dt`` and the robot's timestep that differ are
        refused (``dt=`` chooses), and so is a ``dt`` other than the file's unless
        ``force``.
      thresholds: detection thresholds, a scalar or one per joint (N·m or N), > 0; or a
        state-dependent rule (``momobs_jax.detection.StateThresholds`` or ``Calibration``).
      calibration: a JSON file with ``"thresholds"`` (and optionally ``"wrench_thresholds"``:
        Fx, Fy, Fz in N, Mx, My, Mz in N·m), or the record of
        :func:`momobs_jax.export.calibrate_from_noise`; with a ``"state_thresholds"``
        table (:func:`calibration_record`), state-dependent thresholds.
      wrench_thresholds: 6 Cartesian thresholds (as above), e.g. for libfranka.
      friction: :class:`ObserverFriction` (or ``momobs_jax.Friction``) to compensate, or an
        identified ``momobs_jax.logs.FrictionModel`` or its ``friction.json``
        (:func:`observer_friction`: the offset's sign is the runtime's).
      delta: ``(d1, d2, d3, d4)`` for Theorem 1; default the file's.
      joints: the joint count when neither the gains (all scalars) nor a robot give it.
      force: export gains that fail Theorem 1 or Euler stability, or a file of another robot
        with the same joint count (recorded in ``notes``). NaN/inf/<= 0 gains never pass.

    Raises:
      ExportError: with one line naming the file, key or argument and what to do.
    """
    if isinstance(gains, Deployment):
        return gains
    notes: list[str] = []
    data = None
    digest = None
    if isinstance(gains, (str, os.PathLike)):
        path = Path(gains)
        kind, values, data, digest = _gains_from_file(path, observer)
        source = str(path)
    else:
        try:
            kind = observer_spec(gains).name
        except TypeError:
            raise ExportError(
                f"gains must be a gains.json path, a gain pytree or a Deployment, got "
                f"{type(gains).__name__}"
            ) from None
        values = gains._asdict()
        source = "python"
    try:
        c_runtime(kind)
    except ValueError as err:
        raise ExportError(f"{source}: {err}") from None
    fields = _KINDS[kind]._fields
    sizes = {np.size(values[f]) for f in fields if np.ndim(values[f]) > 0}
    file_n = data.get("joints") if data is not None else None
    if file_n is not None and (isinstance(file_n, bool) or not isinstance(file_n, int)):
        raise ExportError(f"{source}: 'joints' must be an integer, got {file_n!r}")
    n_candidates = sizes - {1} or ({file_n} if file_n else set())
    if len(n_candidates) > 1:
        raise ExportError(f"{source}: gains of different lengths {sorted(sizes)}; one per joint")
    n = n_candidates.pop() if n_candidates else None

    robot_obj = None
    if robot is not None:
        from momobs_jax.robots.load import load_robot
        from momobs_jax.robots.robot import Robot

        robot_obj = robot if isinstance(robot, Robot) else load_robot(robot)
        if n is None:
            n = robot_obj.nv
        if n != robot_obj.nv or (file_n is not None and file_n != robot_obj.nv):
            raise ExportError(
                f"{source}: gains for {file_n or n} joints, but robot {robot_obj.name} has "
                f"{robot_obj.nv}; tune for this robot"
            )
    if joints is not None:
        if isinstance(joints, bool) or not isinstance(joints, int) or joints < 1:
            raise ExportError(f"joints must be an integer >= 1, got {joints!r}")
        if n is not None and n != joints:
            raise ExportError(f"joints = {joints}, but the gains (or the robot) have {n}")
        n = joints
    if n is None:
        n = 1
    if file_n is not None and file_n != n:
        raise ExportError(f"{source}: 'joints' is {file_n} but the gains have {n} entries")
    leaves = [
        _finite_list(f"{source}: {kind}.{f}", values[f], n, positive=True, check=check_gain)
        for f in fields
    ]
    gains_np = _KINDS[kind](*leaves)

    file_robot = _file_robot(data) if data is not None else None
    file_names = None
    if data is not None and data.get("joint_names") is not None:
        names = data["joint_names"]
        if not (isinstance(names, list) and all(isinstance(s, str) for s in names)):
            raise ExportError(f"{source}: joint_names must be a list of strings")
        if len(names) != n:
            raise ExportError(f"{source}: {len(names)} joint_names for {n} joints")
        file_names = tuple(names)
    joint_names = file_names
    robot_name = file_robot
    if robot_obj is not None:
        mismatch = None
        if file_names is not None and tuple(robot_obj.joint_names) != file_names:
            mismatch = f"joints {list(file_names)} vs the robot's {list(robot_obj.joint_names)}"
        elif file_robot is not None and file_robot != robot_obj.name:
            mismatch = f"tuned for robot {file_robot!r}, not {robot_obj.name!r}"
        if mismatch:
            if not force:
                raise ExportError(
                    f"{source}: {mismatch}; tune for this robot, or pass --force (force=True)"
                )
            notes.append(f"FORCED: {mismatch}")
        joint_names = tuple(robot_obj.joint_names)
        robot_name = robot_obj.name

    discretization = "explicit"
    if data is not None and data.get("discretization") is not None:
        discretization = data["discretization"]
        if discretization not in ("explicit", "implicit"):
            raise ExportError(f"{source}: discretization must be 'explicit' or 'implicit'")
    dt = _sample_period(dt, data, robot_obj, source, force, notes)

    if delta is None and data is not None and isinstance(data.get("delta"), dict):
        d = data["delta"]
        keys = ("d1", "d2", "d3", "d4")
        if set(keys) - set(d):
            raise ExportError(f"{source}: delta needs d1, d2, d3, d4")
        delta = tuple(
            _finite_list(f"{source}: delta.{k}", d[k], n, positive=True, allow_zero=True)
            for k in keys
        )
    elif delta is not None:
        if len(delta) != 4:
            raise ExportError("delta must be (d1, d2, d3, d4)")
        delta = tuple(
            _finite_list(f"delta.d{i + 1}", x, n, positive=True, allow_zero=True)
            for i, x in enumerate(delta)
        )
    record = {"n": n, "discretization": discretization}
    delta, theorem_ok, certified = _theorem_and_euler(record, gains_np, kind, delta, dt, force,
                                                      notes)  # fmt: skip

    t, t_source, wrench, rule = _thresholds_from(thresholds, calibration, data, n, notes)
    if wrench_thresholds is not None:
        wrench = _finite_list("wrench_thresholds", wrench_thresholds, 6, positive=True,
                              check=check_threshold)  # fmt: skip

    fr = None
    if friction is not None:
        friction = observer_friction(friction)
        fr = ObserverFriction(
            viscous=_finite_list(
                "friction.viscous", friction.viscous, n, positive=True, allow_zero=True
            ),  # fmt: skip
            coulomb=_finite_list(
                "friction.coulomb", friction.coulomb, n, positive=True, allow_zero=True
            ),  # fmt: skip
            v_c=_finite_list("friction.v_c", friction.v_c, n, positive=True),
            offset=_finite_list(
                "friction.offset", getattr(friction, "offset", 0.0), n, positive=False
            ),  # fmt: skip
        )
    return Deployment(
        observer=kind,
        gains=gains_np,
        n=n,
        dt=dt,
        discretization=discretization,
        robot=robot_name,
        joint_names=joint_names,
        thresholds=t,
        threshold_source=t_source,
        wrench_thresholds=wrench,
        state_thresholds=rule,
        friction=fr,
        delta=delta,
        theorem1_ok=theorem_ok,
        certified=certified,
        source=source,
        source_sha256=digest,
        notes=tuple(notes),
    )


def require(dep: Deployment, what: str, target: str) -> None:
    """ExportError if ``dep`` lacks ``what`` (``"dt"``) for ``target`` (``"the C header"``)."""
    if what == "dt" and dep.dt is None:
        raise ExportError(
            f"{target} needs the sample period: pass --dt SECONDS (dt=) or --robot R "
            "(its timestep); the gains file has no dt"
        )
    if what == "explicit" and dep.discretization != "explicit":
        raise ExportError(
            f"{target}: the C runtime runs explicit Euler only, and these gains were tuned for "
            f"the {dep.discretization} form; tune with discretization = 'explicit'"
        )
