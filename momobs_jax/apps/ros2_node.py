"""``momobs ros2 GAINS.json --robot R``: the observer as a live ROS 2 node.

A subcommand of ``momobs`` (docs/export.md, "A live ROS 2 node"). It subscribes
``joint_states`` (``sensor_msgs/JointState``: the robot's joints matched by name, in any
order, other joints ignored) and, for every accepted message, publishes

- ``~/external_torque`` (``sensor_msgs/JointState``: the robot's joint names, ``effort`` =
  the estimated external torques in N·m (N), ``header.stamp`` = the input's);
- ``~/wrench`` (``geometry_msgs/WrenchStamped``: the wrench on the robot at a body or site,
  from the torque estimate as :func:`momobs_jax.sim.estimation.wrench` computes it,
  expressed in that body's or site's frame, torque about its origin; computed only while
  someone subscribes);
- ``~/collision`` (``std_msgs/Bool``: a joint is above its threshold) and
  ``~/collision_joints`` (``sensor_msgs/JointState``: the joints above it, with their
  estimates), where detection is on (thresholds given);
- ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``, every ``diagnostics.period`` s): a
  counter per kind of refused or repaired message, and the callback's time.

Everything but the ROS edge is plain Python and numpy: :func:`prepare` (every check,
before any node exists), :class:`LiveObserver` (one message in, one estimate out, with the
treatment of bad messages, :class:`InputCounters`) and :func:`diagnostic_values`. rclpy is
imported only by :func:`create_node` and :func:`run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np

#: what the default ``--node`` is (also ``momobs export --to ros2``'s default)
DEFAULT_NODE = "momobs_observer"
_INSTALL = "pip install 'momobs-jax[ros2]'"


# --- parameters ------------------------------------------------------------------------------
class NodeSettings(NamedTuple):
    """The node's own parameters (besides the deployment's), checked."""

    wrench_body: str | None  # the wrench at this body's centre of mass (frame: the body's) ...
    wrench_site: str | None  # ... or at this site's origin (frame: the site's)
    wrench_frame: str  # header.frame_id of ~/wrench (default: the body's or site's name)
    wrench_damping: float  # damped least squares on tau = J^T w (N·m scale)
    max_gap: int  # periods: a longer gap in the stamps resets the observer
    late_after: float  # s: older than this at reception (node clock) counts as late; 0: off
    restart_after: int  # consecutive stamps behind the last accepted one: the clock restarted
    queue_depth: int  # joint_states subscription depth
    reliability: str  # "best_effort" or "reliable"
    diagnostics_period: float  # s


#: the node's own parameters: name -> (default, what it must be)
NODE_PARAMETERS: dict[str, tuple[Any, str]] = {
    "wrench.body": ("", "a body of the robot ('' with no wrench.site: the end body)"),
    "wrench.site": ("", "a site of the robot ('': none)"),
    "wrench.frame_id": ("", "a TF frame name ('': the body's or site's name)"),
    "wrench.damping": (1e-3, "a number > 0"),
    "input.max_gap": (20, "an integer >= 1 (sample periods)"),
    "input.late_after": (0.05, "a number of seconds >= 0 (0: off)"),
    "input.restart_after": (10, "an integer >= 1 (messages)"),
    "input.queue_depth": (100, "an integer from 1 to 10000"),
    "input.reliability": ("best_effort", "'best_effort' or 'reliable'"),
    "diagnostics.period": (1.0, "a number of seconds > 0"),
}
#: the keys ``momobs export --to ros2`` writes (the deployment), besides ``gains.<field>``
EXPORT_PARAMETERS = (
    "observer", "discretization", "joints", "joint_names", "dt", "detection.enabled",
    "detection.thresholds", "detection.threshold_source", "detection.qd_gain",
    "detection.qdd_gain", "detection.tau_gain", "detection.qdd_cutoff", "friction.enabled",
    "friction.viscous", "friction.coulomb", "friction.v_c", "friction.offset",
)  # fmt: skip
#: ROS 2's own, passed through unchecked
_ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")


class Prepared(NamedTuple):
    """Everything checked, before rclpy starts: what :func:`create_node` needs."""

    deployment: Any  # momobs_jax.export.Deployment
    robot: Any  # momobs_jax.Robot (float64)
    settings: NodeSettings
    node: str  # the node's name
    namespace: str  # its namespace ("" for none)
    ros_args: list[str]  # for rclpy.init: --ros-args --params-file ... then the user's


def _flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _sections(doc: Any, where: str) -> dict[str, dict[str, Any]]:
    """``{fully qualified node name or pattern: flat parameters}`` of a ROS 2 params file
    (``/ns: node: ros__parameters:`` or ``/ns/node: ros__parameters:``, ``/**`` patterns)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: not a ROS 2 parameters file (a map of node names)")
    out: dict[str, dict[str, Any]] = {}

    def walk(tree: dict, path: list[str]) -> None:
        for key, value in tree.items():
            if not isinstance(value, dict):
                raise ValueError(
                    f"{where}: {'/'.join([*path, str(key)])!r} is not under a ros__parameters "
                    "key; expected /NAMESPACE/NODE: ros__parameters: {...}"
                )
            if key == "ros__parameters":
                name = "/" + "/".join(p.strip("/") for p in path if p.strip("/"))
                out[name] = _flatten(value)
            else:
                walk(value, [*path, str(key)])

    walk(doc, [])
    return out


def _matches(pattern: str, fqn: str) -> bool:
    """rcl's node-name patterns: ``*`` within one token, ``**`` any number of tokens."""
    pat = [t for t in pattern.split("/") if t]
    name = [t for t in fqn.split("/") if t]

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(name)
        if pat[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(name) + 1))
        return j < len(name) and fnmatch.fnmatchcase(name[j], pat[i]) and match(i + 1, j + 1)

    return match(0, 0)


def read_params_file(path: Path, fqn: str) -> dict[str, Any]:
    """The parameters a ROS 2 params file gives the node ``fqn`` (``/ns/node``), flat
    (``gains.S1``), as rcl would merge them (sections in the file's order; ``/**`` ones
    included). ``ValueError`` naming the file: not YAML, not a params file, or no section for
    this node (with the sections it has)."""
    import yaml

    if not path.is_file():
        raise FileNotFoundError(f"--params-file {path}: no such file")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        detail = " ".join(str(err).split())[:160]
        raise ValueError(f"{path}: not valid YAML ({detail})") from None
    sections = _sections(doc, str(path))
    mine = [name for name in sections if _matches(name, fqn)]
    if sections and not mine:
        names = ", ".join(sections)
        other = next(iter(sections)).rpartition("/")
        hint = f"--node {other[2]}" + (f" --namespace {other[0]}" if other[0] else "")
        raise ValueError(
            f"{path}: parameters for {names}, none for this node {fqn}; pass {hint} (or "
            f"--ros-args -r __node:=NAME -r __ns:=/NS), or write the file for {fqn}"
        )
    params: dict[str, Any] = {}
    for name in mine:
        params.update(sections[name])
    return params


def _ros_args(tokens: list[str]) -> tuple[dict[str, str], list[Path], dict[str, Any]]:
    """``(remaps, params files, -p overrides)`` of the tokens after ``--ros-args`` (rcl's
    syntax: ``-r``/``--remap FROM:=TO``, ``--params-file F``, ``-p``/``--param NAME:=VALUE``
    with a YAML value; ``--`` or another ``--ros-args`` ends or restarts the list)."""
    import yaml

    remaps: dict[str, str] = {}
    files: list[Path] = []
    params: dict[str, Any] = {}
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok == "--ros-args":
            i += 1
            continue
        if tok == "--":
            break
        value = tokens[i + 1] if i + 1 < len(tokens) else None
        if tok in ("-r", "--remap", "-p", "--param", "--params-file"):
            if value is None:
                raise ValueError(f"--ros-args: {tok} needs a value")
            if tok == "--params-file":
                files.append(Path(value))
            else:
                name, sep, right = value.partition(":=")
                if not sep:
                    raise ValueError(f"--ros-args: {tok} {value!r} is not NAME:=VALUE")
                if tok in ("-r", "--remap"):
                    remaps[name.rpartition(":")[2] if name.count(":") == 1 else name] = right
                else:
                    try:
                        params[name] = yaml.safe_load(right)
                    except yaml.YAMLError:
                        params[name] = right
            i += 2
            continue
        i += 1  # rcl's other arguments (--log-level, -e, ...): rcl's to check
    return remaps, files, params


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _reals(where: str, value, n: int, *, low: float | None, strict: bool) -> np.ndarray:
    """One per joint (or one for all), finite, above ``low``; ValueError naming ``where``."""
    values = value if isinstance(value, list) else [value]
    if not values or not all(_is_real(x) for x in values):
        raise ValueError(f"{where} must be a finite number or a list of them, got {value!r}")
    if len(values) not in (1, n):
        raise ValueError(f"{where} has {len(values)} values for {n} joints; give {n} or one")
    a = np.asarray(values * (n if len(values) == 1 else 1), np.float64)
    if low is not None and not np.all(a > low if strict else a >= low):
        raise ValueError(f"{where} must be {'>' if strict else '>='} {low:g}, got {values}")
    return a


def check_parameters(params: dict[str, Any], where: str, robot, n: int, *, whole: bool = True):
    """The node's settings and the deployment's keyword arguments from flat ROS parameters
    (a params file's, ``-p`` overrides'; ``whole``: all of them, else one source's, where a
    key may need another source's); ``ValueError`` naming ``where: key``.

    Returns ``(settings, deployment_kwargs, exported)``: ``exported`` holds the keys of
    ``momobs export --to ros2`` that must agree with the gains file (observer, joints, joint
    names, gains), checked by :func:`check_against`."""
    from momobs_jax.detection.rule import state_thresholds
    from momobs_jax.export import ObserverFriction
    from momobs_jax.observers.registry import observers

    known = set(NODE_PARAMETERS) | set(EXPORT_PARAMETERS) | set(_ROS_PARAMETERS)
    for key in params:
        ok = key in known or key.startswith(("gains.", "qos_overrides."))
        if not ok:
            raise ValueError(
                f"{where}: unknown parameter {key!r}; the node's: "
                f"{', '.join(NODE_PARAMETERS)}; the export's: "
                f"{', '.join(EXPORT_PARAMETERS)}, gains.<name>"
            )

    def bad(key: str, what: str):
        return ValueError(f"{where}: {key} must be {what}, got {params[key]!r}")

    got = {k: params.get(k, d) for k, (d, _) in NODE_PARAMETERS.items()}
    for key in ("wrench.body", "wrench.site", "wrench.frame_id", "input.reliability"):
        if not isinstance(got[key], str):
            raise bad(key, NODE_PARAMETERS[key][1])
    for key in ("input.max_gap", "input.restart_after", "input.queue_depth"):
        if not (_is_int(got[key]) and got[key] >= 1):
            raise bad(key, NODE_PARAMETERS[key][1])
    if got["input.queue_depth"] > 10000:
        raise bad("input.queue_depth", NODE_PARAMETERS["input.queue_depth"][1])
    for key, strict in (("wrench.damping", True), ("input.late_after", False),
                        ("diagnostics.period", True)):  # fmt: skip
        x = got[key]
        if not (_is_real(x) and (x > 0 if strict else x >= 0)):
            raise bad(key, NODE_PARAMETERS[key][1])
    if got["input.reliability"] not in ("best_effort", "reliable"):
        raise bad("input.reliability", NODE_PARAMETERS["input.reliability"][1])
    frame = got["wrench.frame_id"]
    if frame and not re.fullmatch(r"[A-Za-z0-9_/]+", frame):
        raise bad("wrench.frame_id", "a TF frame name (letters, digits, '_', '/')")
    body, site = got["wrench.body"] or None, got["wrench.site"] or None
    if body and site:
        raise ValueError(f"{where}: give wrench.body or wrench.site, not both ({body}, {site})")
    try:
        if site is not None:
            robot.site_id(site)
        else:
            body = body or robot.end_body
            robot.body_id(body)
    except ValueError as err:
        raise ValueError(f"{where}: {'wrench.site' if site else 'wrench.body'}: {err}") from None
    settings = NodeSettings(
        wrench_body=body, wrench_site=site, wrench_frame=frame or str(site or body),
        wrench_damping=float(got["wrench.damping"]), max_gap=got["input.max_gap"],
        late_after=float(got["input.late_after"]), restart_after=got["input.restart_after"],
        queue_depth=got["input.queue_depth"], reliability=got["input.reliability"],
        diagnostics_period=float(got["diagnostics.period"]),
    )  # fmt: skip

    kwargs: dict[str, Any] = {}
    if "dt" in params:
        if not (_is_real(params["dt"]) and params["dt"] > 0):
            raise bad("dt", "a number of seconds > 0")
        kwargs["dt"] = float(params["dt"])
    enabled = params.get("detection.enabled")
    if enabled is not None and not isinstance(enabled, bool):
        raise bad("detection.enabled", "true or false")
    if enabled is True and "detection.thresholds" not in params:
        raise ValueError(f"{where}: detection.enabled is true but detection.thresholds is missing")
    if enabled is False:
        kwargs["thresholds"] = False  # detection off, whatever the gains file holds
    elif "detection.thresholds" in params:
        kwargs["thresholds"] = _reals(
            f"{where}: detection.thresholds", params["detection.thresholds"], n, low=0,
            strict=True,
        )  # fmt: skip
    rule_keys = [k for k in ("qd_gain", "qdd_gain", "tau_gain") if f"detection.{k}" in params]
    if rule_keys or "detection.qdd_cutoff" in params:
        base = kwargs.get("thresholds")
        if base is False or (base is None and whole):
            raise ValueError(f"{where}: detection.{(rule_keys or ['qdd_cutoff'])[0]} needs "
                             "detection.enabled true and detection.thresholds")  # fmt: skip
        cutoff = params.get("detection.qdd_cutoff", 10.0)
        if not (_is_real(cutoff) and cutoff > 0):
            raise bad("detection.qdd_cutoff", "a frequency in Hz > 0")
        rule = {k: _reals(f"{where}: detection.{k}", params.get(f"detection.{k}", 0.0), n, low=0,
                          strict=False) for k in ("qd_gain", "qdd_gain", "tau_gain")}  # fmt: skip
        if base is not None:  # (a file of several may set the base, another the gains)
            kwargs["thresholds"] = state_thresholds(base, **rule, qdd_cutoff=float(cutoff), n=n)
    source = params.get("detection.threshold_source", "")
    if not isinstance(source, str):
        raise bad("detection.threshold_source", "a string")
    fr_keys = [k for k in params if k.startswith("friction.") and k != "friction.enabled"]
    fr_on = params.get("friction.enabled", bool(fr_keys))
    if not isinstance(fr_on, bool):
        raise bad("friction.enabled", "true or false")
    if fr_on:
        defaults = ObserverFriction()
        values = {}
        for field, low, strict in (("viscous", 0, False), ("coulomb", 0, False),
                                   ("v_c", 0, True), ("offset", None, False)):  # fmt: skip
            key = f"friction.{field}"
            raw = params.get(key, getattr(defaults, field))
            values[field] = _reals(f"{where}: {key}", raw, n, low=low, strict=strict)
        kwargs["friction"] = ObserverFriction(**values)

    exported: dict[str, Any] = {}
    if "observer" in params:
        if params["observer"] not in observers():
            raise bad("observer", f"one of {list(observers())}")
        exported["observer"] = params["observer"]
    if "discretization" in params:
        if params["discretization"] not in ("explicit", "implicit"):
            raise bad("discretization", "'explicit' or 'implicit'")
        exported["discretization"] = params["discretization"]
    if "joints" in params:
        if not (_is_int(params["joints"]) and params["joints"] >= 1):
            raise bad("joints", "an integer >= 1")
        exported["joints"] = params["joints"]
    if "joint_names" in params:
        names = params["joint_names"]
        if not (isinstance(names, list) and all(isinstance(s, str) for s in names)):
            raise bad("joint_names", "a list of strings")
        exported["joint_names"] = tuple(names)
    for key in params:
        if key.startswith("gains."):
            exported[key] = _reals(f"{where}: {key}", params[key], n, low=0, strict=True)
    return settings, kwargs, exported


def check_against(exported: dict[str, Any], dep, robot, where: str) -> None:
    """The params file's copy of the deployment (its observer, joints, joint names, gains)
    must be the gains file's: the node runs the gains file's (checked by load_deployment);
    ``ValueError`` naming the key otherwise."""
    fix = f"re-export it (momobs export {dep.source} --to ros2 --robot {robot.name})"
    mine = {"observer": dep.observer, "discretization": dep.discretization, "joints": dep.n,
            "joint_names": tuple(robot.joint_names)}  # fmt: skip
    for key, value in exported.items():
        if key.startswith("gains."):
            field = key[len("gains.") :]
            if field not in dep.gains._fields:
                raise ValueError(
                    f"{where}: {key}: the {dep.observer} gains of {dep.source} have no "
                    f"{field} (they are {', '.join(dep.gains._fields)}); {fix}"
                )
            if not np.array_equal(value, getattr(dep.gains, field)):
                raise ValueError(
                    f"{where}: {key} = {value.tolist()} differs from {dep.source}'s "
                    f"{getattr(dep.gains, field).tolist()}; the node runs the gains file's "
                    f"(checked): {fix}"
                )
        elif value != mine[key]:
            raise ValueError(
                f"{where}: {key} = {value!r} but {dep.source} on robot {robot.name} gives "
                f"{mine[key]!r}; {fix}"
            )


def prepare(args: argparse.Namespace) -> Prepared:
    """Every check of ``momobs ros2``'s arguments, parameters and gains, before rclpy starts:
    ``ValueError`` (or ``OSError``) of one line naming the argument, file or key."""
    import jax

    from momobs_jax.export import load_deployment
    from momobs_jax.export.deploy import require
    from momobs_jax.export.ros2 import _check_names
    from momobs_jax.robots.load import load_robot

    ros = list(args.ros_args or [])
    remaps, ros_files, overrides = _ros_args(ros)
    node = remaps.get("__node", remaps.get("__name", args.node))
    namespace = _check_names(node, remaps.get("__ns", args.namespace))
    fqn = f"{namespace}/{node}"
    if not Path(args.gains).is_file():
        raise FileNotFoundError(f"GAINS {args.gains}: no such file (a gains.json of momobs tune)")
    files = ([args.params_file] if args.params_file is not None else []) + ros_files
    params: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for f in files:
        got = read_params_file(Path(f), fqn)
        params.update(got)
        sources.update(dict.fromkeys(got, f"params file {f}"))
    params.update(overrides)
    sources.update(dict.fromkeys(overrides, "--ros-args -p"))
    with jax.enable_x64(True):  # float64 terms where the observer falls back on JAX's
        try:
            robot = load_robot(args.robot)
        except (ValueError, OSError) as err:
            raise ValueError(f"--robot {args.robot}: {err}") from None
    # each key is checked where it came from (the last file or -p that set it)
    for src in dict.fromkeys(sources.values()):
        subset = {k: v for k, v in params.items() if sources[k] == src}
        check_parameters(subset, src, robot, robot.nv, whole=False)
    settings, kwargs, exported = check_parameters(params, "parameters", robot, robot.nv)
    thresholds = kwargs.pop("thresholds", None)
    off = thresholds is False
    dep = load_deployment(
        str(args.gains), robot=robot, observer=args.observer, force=args.force,
        thresholds=None if off else thresholds, **kwargs,
    )  # fmt: skip
    if off:
        dep = dep._replace(thresholds=None, threshold_source=None, state_thresholds=None)
    require(dep, "dt", "momobs ros2")
    require(dep, "explicit", "momobs ros2")
    by_source: dict[str, dict[str, Any]] = {}
    for key, value in exported.items():
        by_source.setdefault(sources[key], {})[key] = value
    for src, subset in by_source.items():
        check_against(subset, dep, robot, src)
    own = [] if args.params_file is None else ["--params-file", str(args.params_file)]
    ros_args = ["momobs", "--ros-args", *own, *ros]
    return Prepared(dep, robot, settings, node, namespace, ros_args)


# --- one message in, one estimate out ---------------------------------------------------------
@dataclasses.dataclass(slots=True)
class InputCounters:
    """What happened to the ``joint_states`` messages (cumulative since the start)."""

    received: int = 0  # every message
    accepted: int = 0  # stepped and published
    nonfinite: int = 0  # dropped: NaN or inf in one of the robot's joints
    missing_joint: int = 0  # dropped: a robot joint not named
    malformed: int = 0  # dropped: arrays not one value per name, a name twice
    repeated: int = 0  # dropped: the stamp of the last accepted message
    out_of_order: int = 0  # dropped: a stamp before the last accepted one
    late: int = 0  # processed: older than input.late_after at reception
    held_periods: int = 0  # missing periods filled with the last accepted sample
    gap_resets: int = 0  # observer reset: a gap longer than input.max_gap periods
    clock_resets: int = 0  # observer reset: input.restart_after stamps behind in a row
    refused: int = 0  # dropped: the checked step refused it (its update would overflow)

    #: messages dropped (not stepped), by kind
    DROPPED: ClassVar[tuple[str, ...]] = ("nonfinite", "missing_joint", "malformed", "repeated",
                                          "out_of_order", "refused")  # fmt: skip

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


class Estimate(NamedTuple):
    """One accepted message's output."""

    stamp_ns: int  # the input's header stamp
    tau_ext: np.ndarray  # (n,) N·m (N), the robot's joint order
    flags: np.ndarray  # (n,) bool: above threshold (all False without thresholds)
    q: np.ndarray  # (n,) the positions it was computed at (for the wrench)


class LiveObserver:
    """The node's logic without ROS: ``JointState`` fields in, estimates out.

    Per message (docs/export.md, "Bad messages"):

    - the robot's joints are found by name (any order, other joints ignored); a message
      without one of them is dropped (``missing_joint``), one whose ``position``,
      ``velocity`` or ``effort`` is not one value per name (velocities empty included) or
      that names a joint twice is dropped (``malformed``);
    - a NaN or infinite value in the robot's joints: dropped (``nonfinite``);
    - a stamp equal to the last accepted one: dropped (``repeated``); before it: dropped
      (``out_of_order``), unless ``restart_after`` such messages come in a row: then the
      sender's clock restarted, the observer is reset and the message accepted
      (``clock_resets``);
    - older than ``late_after`` s at reception (by the caller's clock ``now_ns``): counted
      (``late``) and processed as usual (its estimate is stamped with its own time; dropping
      it would only make a gap);
    - a gap of ``k`` periods since the last accepted stamp (a lost or dropped message):
      ``k <= max_gap``: the last accepted sample is held over the ``k - 1`` missing periods
      (``held_periods``), so the observer integrates the real time at its tuned ``dt``;
      ``k > max_gap``: the observer is reset, its estimate restarts from 0 (``gap_resets``);
    - a sample the checked C step refuses (its update would overflow): dropped, state
      unchanged (``refused``). No NaN or infinite estimate is ever returned.
    """

    def __init__(self, prepared: Prepared, backend: str = "auto"):
        from momobs_jax.export import ExportError, OnlineObserver

        dep, robot, s = prepared.deployment, prepared.robot, prepared.settings
        self.deployment, self.robot, self.settings = dep, robot, s
        self.n = dep.n
        self.joint_names = list(robot.joint_names)
        self.observer = OnlineObserver(dep, robot=robot, backend=backend)
        self.dt_ns = int(round(dep.dt * 1e9))
        self.counters = InputCounters()
        self._index: dict[tuple, np.ndarray | str] = {}
        self._last: int | None = None  # the last accepted stamp, ns
        self._held: tuple | None = None  # its (q, qd, tau)
        self._behind = 0  # consecutive stamps behind the last accepted one
        self._wrench: tuple | None = None
        self._refusal = ExportError
        self.detection = dep.thresholds is not None

    def _match(self, names) -> np.ndarray | str:
        key = tuple(names)
        idx = self._index.get(key)
        if idx is None:
            where = {name: i for i, name in enumerate(key)}
            if len(where) != len(key):
                idx = "malformed"
            elif any(j not in where for j in self.joint_names):
                idx = "missing_joint"
            else:
                idx = np.array([where[j] for j in self.joint_names], np.intp)
            if len(self._index) > 64:  # a sender whose names keep changing
                self._index.clear()
            self._index[key] = idx
        return idx

    def reset(self) -> None:
        self.observer.reset()
        self._last = None
        self._held = None

    def process(self, stamp_ns: int, names: Sequence[str], position, velocity, effort,
                now_ns: int | None = None) -> Estimate | None:  # fmt: skip
        """One ``JointState``: its estimate, or None where it is dropped (counted)."""
        c = self.counters
        c.received += 1
        idx = self._match(names)
        if isinstance(idx, str):
            setattr(c, idx, getattr(c, idx) + 1)
            return None
        m = len(names)
        if len(position) != m or len(velocity) != m or len(effort) != m:
            c.malformed += 1
            return None
        q = np.asarray(position, np.float64)[idx]
        qd = np.asarray(velocity, np.float64)[idx]
        tau = np.asarray(effort, np.float64)[idx]
        if not (np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(tau).all()):
            c.nonfinite += 1
            return None
        last = self._last
        periods = 1
        if last is not None:
            if stamp_ns == last:
                c.repeated += 1
                return None
            if stamp_ns < last:
                self._behind += 1
                if self._behind < self.settings.restart_after:
                    c.out_of_order += 1
                    return None
                c.clock_resets += 1
                self.reset()
                last = None
            else:
                periods = int(round((stamp_ns - last) / self.dt_ns))
        self._behind = 0
        s = self.settings
        if now_ns is not None and s.late_after > 0 and now_ns - stamp_ns > s.late_after * 1e9:
            c.late += 1
        try:
            if last is not None and periods > s.max_gap:
                c.gap_resets += 1
                self.reset()
            elif last is not None and periods > 1:
                assert self._held is not None
                for _ in range(periods - 1):
                    self.observer.step(*self._held)
                c.held_periods += periods - 1
            est = self.observer.step(q, qd, tau)
        except self._refusal:  # the checked step refused it: the state is as it was
            c.refused += 1
            return None
        c.accepted += 1
        self._last = stamp_ns
        self._held = (q, qd, tau)
        return Estimate(stamp_ns, est.tau_ext, est.flags, q)

    def wrench(self, q: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
        """``(6,)`` force (N) and torque (N·m) on the robot at the chosen body or site, in
        its frame, the torque about its origin.

        The library's wrench (:func:`momobs_jax.sim.estimation.wrench`: damped least squares
        ``w = (J J^T + damping^2 I)^-1 J tau`` at the body's centre of mass or the site's
        origin, world axes) at one sample, with MuJoCo C's Jacobian (``mj_jac``, which
        ``mjx.jac`` mirrors), then moved to the frame: rotated into its axes and, for a body,
        the torque taken about its origin. On the observer's C backend all of it in C
        (:meth:`momobs_jax.export.OnlineObserver.wrench`: a few µs; the node's p99 with a
        wrench subscriber fell from 1.1-1.2 ms to 0.82 ms); otherwise here, with the
        library's step on numpy (:func:`momobs_jax.sim.estimation.damped_wrench`, 28 µs),
        where the jitted JAX function takes 0.14 ms a call alone and, inside the node, pushed
        its callback's p99 to 1.5 ms (the tests compare both with the library's)."""
        import mujoco

        from momobs_jax.sim.estimation import damped_wrench

        m = self.robot.mj_model
        if self._wrench is None:
            s = self.settings
            site = self.robot.site_id(s.wrench_site) if s.wrench_site else None
            if site is not None:
                body = int(m.site_bodyid[site])
            else:
                body = self.robot.body_id(str(s.wrench_body))
            self._wrench = (mujoco.MjData(m), site, body, np.zeros((3, m.nv)),
                            np.zeros((3, m.nv)), s.wrench_damping)  # fmt: skip
        data, site, body, jacp, jacr, damping = self._wrench
        if self.observer._mujoco and self.observer.backend == "c":
            # all of it in C (momobs_wrench_d): a few µs
            at = -1 if site is None else site
            return self.observer.wrench(q, tau_ext, body=body, site=at, damping=damping)
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        if site is not None:
            point, R = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
        else:
            point, R = data.xipos[body], data.xmat[body].reshape(3, 3)
        mujoco.mj_jac(m, data, jacp, jacr, point, body)
        w = damped_wrench(np.concatenate([jacp, jacr]), np.asarray(tau_ext), damping, xp=np)
        f, tq = w[:3], w[3:]
        if site is None:  # the torque about the body's origin: + (com - origin) x f
            r0, r1, r2 = (point - data.xpos[body]).tolist()
            f0, f1, f2 = f.tolist()
            tq = tq + np.array([r1 * f2 - r2 * f1, r2 * f0 - r0 * f2, r0 * f1 - r1 * f0])
        return (R.T @ np.stack([f, tq], axis=1)).T.reshape(6)


def diagnostic_values(live: LiveObserver, callback_us: np.ndarray) -> list[tuple[str, str]]:
    """The diagnostics' key/value pairs: every counter, the observer, and the callback's
    time (µs: p50, p99, max) over the messages since the last report."""
    dep = live.deployment
    out = [(k, str(v)) for k, v in live.counters.as_dict().items()]
    out += [("observer", dep.observer), ("robot", live.robot.name), ("dt_s", repr(dep.dt)),
            ("detection", "on" if live.detection else "off (no thresholds)")]  # fmt: skip
    if callback_us.size:
        p50, p99 = np.percentile(callback_us, [50, 99])
        out += [("callback_us_p50", f"{p50:.1f}"), ("callback_us_p99", f"{p99:.1f}"),
                ("callback_us_max", f"{callback_us.max():.1f}")]  # fmt: skip
    return out


def diagnostic_level(before: dict[str, int], now: dict[str, int]) -> tuple[int, str]:
    """``(level, message)`` of a report from the counters at the last report and now:
    STALE (3) nothing received, ERROR (2) nothing accepted, WARN (1) a message dropped,
    late, held or reset, OK (0) otherwise."""
    d = {k: now[k] - before.get(k, 0) for k in now}
    if d["received"] == 0:
        return 3, "no joint_states received since the last report"
    if d["accepted"] == 0:
        return 2, f"{d['received']} joint_states received, none accepted"
    trouble = [f"{k} {d[k]}" for k in (*InputCounters.DROPPED, "late", "held_periods",
                                        "gap_resets", "clock_resets") if d[k]]  # fmt: skip
    if trouble:
        return 1, f"{d['accepted']} of {d['received']} accepted; " + ", ".join(trouble)
    return 0, f"{d['accepted']} samples"


# --- the ROS edge ----------------------------------------------------------------------------
def _rclpy():
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    try:
        import rclpy  # noqa: F401
        from diagnostic_msgs.msg import DiagnosticArray  # noqa: F401
        from geometry_msgs.msg import WrenchStamped  # noqa: F401
        from sensor_msgs.msg import JointState  # noqa: F401
        from std_msgs.msg import Bool  # noqa: F401
    except ImportError as err:
        raise ValueError(f"momobs ros2 needs ROS 2's Python packages ({err}): {_INSTALL}") from None
    return rclpy


@dataclasses.dataclass
class _Window:
    """The diagnostics' report window: the counters at the last report, callbacks since."""

    before: dict[str, int]
    k: int = 0


def create_node(prepared: Prepared, context=None, backend: str = "auto"):
    """The rclpy node of ``prepared`` in ``context`` (rclpy's default: None), publishers,
    subscription and diagnostics timer made; spin it with an executor. Its parameters (the
    params files and ``-p`` overrides rcl read) are checked again as :func:`prepare` did."""
    import array
    import time

    _rclpy()
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import WrenchStamped
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool

    class ObserverNode(Node):
        live: LiveObserver  # the node's logic: its counters, the observer

    node = ObserverNode(
        prepared.node, namespace=prepared.namespace or None, context=context,
        automatically_declare_parameters_from_overrides=True,
    )  # fmt: skip
    try:
        params = {}
        for key, p in node.get_parameters_by_prefix("").items():
            v = p.value
            params[key] = v.tolist() if isinstance(v, array.array) else (
                list(v) if isinstance(v, (list, tuple)) else v)  # fmt: skip
        check_parameters(params, f"node {node.get_fully_qualified_name()} parameters",
                         prepared.robot, prepared.deployment.n)  # fmt: skip
    except BaseException:
        node.destroy_node()
        raise
    node.add_on_set_parameters_callback(
        lambda _: SetParametersResult(
            successful=False, reason="momobs ros2: parameters are read at start; restart the node"
        )
    )
    live = LiveObserver(prepared, backend=backend)
    s = prepared.settings
    qos = QoSProfile(
        depth=s.queue_depth, history=HistoryPolicy.KEEP_LAST,
        reliability=ReliabilityPolicy.BEST_EFFORT if s.reliability == "best_effort"
        else ReliabilityPolicy.RELIABLE,
    )  # fmt: skip
    pub_tau = node.create_publisher(JointState, "~/external_torque", 10)
    pub_wrench = node.create_publisher(WrenchStamped, "~/wrench", 10)
    pub_hit = pub_joints = None
    if live.detection:
        pub_hit = node.create_publisher(Bool, "~/collision", 10)
        pub_joints = node.create_publisher(JointState, "~/collision_joints", 10)
    else:
        node.get_logger().warning(
            "no thresholds (params file detection.thresholds, or the gains file's): detection "
            "off, ~/collision and ~/collision_joints not published"
        )
    pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
    names = live.joint_names
    n = live.n
    durations = np.zeros(8192, np.float64)  # callback times since the last report, µs
    window = _Window(live.counters.as_dict())
    clock = node.get_clock()
    perf = time.perf_counter_ns
    tau_msg = JointState()  # the messages are reused: publish() serialises them at once
    tau_msg.name = names
    hit, which, out = Bool(), JointState(), WrenchStamped()
    out.header.frame_id = s.wrench_frame
    thresholds = live.deployment.thresholds

    def on_joint_state(msg) -> None:
        t0 = perf()
        stamp = msg.header.stamp
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        now = clock.now().nanoseconds if s.late_after > 0 else None
        est = live.process(stamp_ns, msg.name, msg.position, msg.velocity, msg.effort, now)
        if est is None:
            return
        tau_msg.header.stamp = stamp
        tau_msg.effort = array.array("d", est.tau_ext.tobytes())
        pub_tau.publish(tau_msg)
        if pub_hit is not None and pub_joints is not None:
            hit.data = bool(est.flags.any())
            pub_hit.publish(hit)
            which.header.stamp = stamp
            which.name = [names[j] for j in range(n) if est.flags[j]]
            which.effort = array.array("d", est.tau_ext[est.flags].tobytes())
            pub_joints.publish(which)
        if pub_wrench.get_subscription_count() > 0:
            w = live.wrench(est.q, est.tau_ext)
            if np.isfinite(w).all():
                out.header.stamp = stamp
                f, m = out.wrench.force, out.wrench.torque
                f.x, f.y, f.z, m.x, m.y, m.z = (float(x) for x in w)
                pub_wrench.publish(out)
        k = window.k
        if k < durations.size:
            durations[k] = (perf() - t0) * 1e-3
            window.k = k + 1

    def report() -> None:
        now = live.counters.as_dict()
        level, message = diagnostic_level(window.before, now)
        status = DiagnosticStatus()
        status.level = bytes([level])
        status.name = f"{node.get_fully_qualified_name()}: joint_states"
        status.message = message
        status.hardware_id = live.robot.name
        values = diagnostic_values(live, durations[: window.k])
        if thresholds is not None:
            values.append(("thresholds_Nm", " ".join(f"{x:g}" for x in thresholds)))
        status.values = [KeyValue(key=k, value=v) for k, v in values]
        arr = DiagnosticArray()
        arr.header.stamp = clock.now().to_msg()
        arr.status = [status]
        pub_diag.publish(arr)
        window.before, window.k = now, 0

    node.create_subscription(JointState, "joint_states", on_joint_state, qos)
    node.create_timer(s.diagnostics_period, report)
    node.live = live
    dep = live.deployment
    node.get_logger().info(
        f"{dep.observer} on {live.robot.name} ({n} joints, dt {dep.dt:g} s, "
        f"{live.observer.backend} backend): {node.resolve_topic_name('joint_states')} -> "
        f"{node.resolve_topic_name('~/external_torque')}, wrench at "
        f"{s.wrench_site or s.wrench_body} (frame {s.wrench_frame}), detection "
        f"{'on' if live.detection else 'off'}"
    )
    return node


def run(args: argparse.Namespace) -> int:
    """``momobs ros2``: check everything, then spin the node until SIGINT/SIGTERM."""
    prepared = prepare(args)  # one line and exit 2 on anything wrong, before rclpy starts
    rclpy = _rclpy()
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=prepared.ros_args)
    node = None
    try:
        node = create_node(prepared)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if rclpy.ok():
                raise
            # a callback cut off by the shutdown (SIGINT/SIGTERM) mid-publish: done
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def register(subparsers) -> None:
    from momobs_jax.observers.registry import c_observers

    p = subparsers.add_parser(
        "ros2",
        help="run the observer as a live ROS 2 node (joint_states in, estimates out)",
        description="A ROS 2 node: subscribes joint_states (sensor_msgs/JointState), "
        "publishes ~/external_torque, ~/wrench, ~/collision, ~/collision_joints and "
        "/diagnostics (docs/export.md). Everything is checked before the node starts. "
        "ROS arguments go after --ros-args, as with ros2 run.",
    )
    p.add_argument("gains", type=Path, help="a gains.json of momobs tune")
    p.add_argument("--robot", required=True, help="'arm7' or a path to an MJCF/URDF file")
    p.add_argument("--params-file", type=Path, default=None,
                   help="a ROS 2 parameters file (momobs export GAINS --to ros2's, plus the "
                   "node's own keys)")  # fmt: skip
    p.add_argument("--node", default=DEFAULT_NODE, help=f"node name ({DEFAULT_NODE})")
    p.add_argument("--namespace", default="", help="node namespace (default: none)")
    p.add_argument("--observer", choices=c_observers(), default=None,
                   help="the tuned FO of a file that holds both (default: the file's)")  # fmt: skip
    p.add_argument("--force", action="store_true",
                   help="run gains that fail Theorem 1 or Euler stability, or of another "
                   "robot with the same joint count (as momobs export --force)")  # fmt: skip
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=None,
                   help="everything after it goes to rclpy: -r __node:=NAME, -r __ns:=/NS, "
                   "-p NAME:=VALUE, --params-file FILE, ...")  # fmt: skip
    p.set_defaults(handler=run)
