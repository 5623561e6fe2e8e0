"""``momobs tune`` configuration files (TOML) -> a frozen, typed :class:`TuningConfig`,
checked before any compute by the loader studies use (:mod:`momobs_jax._toml`).

Sections: ``[problem]`` (the robot and the batch), ``[[scenarios]]`` (robots other than the
point mass: the named scenarios of :mod:`momobs_jax.sim.scenarios`, as in a study; default:
one ``impact_contact`` from the ``impact_*`` and ``contact_move_start`` keys),
``[observer]``, ``[loss]``, ``[optimizer]`` and ``[delta]``. Instead of ``[problem]`` and
``[[scenarios]]``, a ``[log]`` table tunes on a robot's log (docs/logs.md, "Tuning on a log"):
its contact-free stretches with synthetic contacts injected, and per-joint thresholds for a
target false-alarm rate.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Any

from momobs_jax._toml import (
    MAX_FORCE,
    MAX_LIPSCHITZ,
    MAX_NOISE_POWER,
    ConfigError,
    Key,
    Keyed,
    check_value,
    config_path,
    read_table,
    read_toml,
)
from momobs_jax.observers.implicit import DISCRETIZATIONS
from momobs_jax.observers.poles import PoleRegion, linear_kinds
from momobs_jax.observers.registry import KINDS, spec_named, two_forms
from momobs_jax.tuning.parametrize import CONSTRAINTS

_POS: dict[str, Any] = {"low": 0, "low_open": True}

#: section -> key -> its kind, default and range
SCHEMA: dict[str, dict[str, Key]] = {
    "problem": {
        "robot": Key("string", "point_mass"),
        "mass": Key("number", 1.0, **_POS),
        "duration": Key("number", None, **_POS),
        "lipschitz": Key("number", None, **_POS, high=MAX_LIPSCHITZ),
        "noise_power": Key("number", 50e-9, low=0, high=MAX_NOISE_POWER),
        "seeds": Key("integer", 8, low=1),
        "scenarios": Key("integer", 4, low=1),
        "settle": Key("number", 0.2, time=True),
        "bumps": Key("integer", 3, low=1),
        "impact_time": Key("number", 0.45, time=True),
        "impact_peak": Key("number", 30.0, low=-MAX_FORCE, high=MAX_FORCE),
        "impact_duration": Key("number", 0.02, **_POS),
        "contact_move_start": Key("number", 0.7, time=True),
        "inertia_error": Key("number", 0.0, low=0, high=0.5, high_open=True),
        "seed": Key("integer", 0, low=0),
        # the batch's simulator, as in studies: MuJoCo C, MJX, or "auto" (C without an
        # accelerator or with >= 8 CPU threads)
        "simulator": Key("choice", "auto", choices=("auto", "mujoco", "mjx")),
    },
    "observer": {
        "kind": Key("choice", "SOSML", choices=KINDS),  # the registry's, read live
        "safety": Key("numbers", [1.05, 1.3, 2.0], low=1, low_open=True),
        "compare_fo": Key("bool", True),
        "discretization": Key("choice", "explicit", choices=tuple(DISCRETIZATIONS)),
        # what every tuned gain set must satisfy (momobs_jax.tuning.feasible): the SDP
        # certificate at the problem's delta (and Euler stability), the corrected Theorem 1
        # (by parametrisation), or nothing but Euler stability
        "constraint": Key("choice", "certificate", choices=CONSTRAINTS),
        # the price of the guarantee: the best certified loss at these fractions of the
        # problem's d2 (1 is the run itself), and the best unconstrained loss; [] skips it
        "price_levels": Key("numbers", [0.5, 0.2, 0.0], low=0, high=1, high_open=True,
                            empty=True),
        # optimiser steps of each price level (default: a third of [optimizer] steps)
        "price_steps": Key("integer", None, low=1),
        # a linear observer's pole region (momobs_jax.observers.poles), in s = ln(z) / dt:
        # the least decay rate -Re s (1/s), the least damping ratio, the largest |s| (rad/s)
        "pole_decay": Key("number", 0.0, low=0),
        "pole_damping": Key("number", 0.0, low=0, high=1, high_open=True),
        "pole_bandwidth": Key("number", None, **_POS),
    },
    "loss": {
        "noise_weight": Key("number", 1.0, low=0),
        "delay_weight": Key("number", 0.0, low=0),
        "threshold": Key("number", 3.0, **_POS),
    },
    "optimizer": {
        "steps": Key("integer", 200, low=1),
        "learning_rate": Key("number", 0.05, **_POS),
        "patience": Key("integer", 50, low=1),
        "smoothing": Key("number", 1e-3, **_POS),
    },
    "delta": {"d1": Key("number", 0.0, low=0), "d3": Key("number", 0.0, low=0),
              "d4": Key("number", 0.0, low=0)},
}  # fmt: skip

#: log formats of ``[log] format``: "auto" = a rosbag2 by its suffix (.db3, .mcap, a bag
#: folder), else a CSV read with ``mapping``
LOG_FORMATS = ("auto", "franka", "kuka_fri", "csv", "rosbag")

#: the ``[log]`` table (tuning on a robot's log; exclusive with ``[problem]``, ``[[scenarios]]``)
LOG_SCHEMA: dict[str, Key] = {
    "path": Key("string"),
    "robot": Key("string"),
    "format": Key("choice", "auto", choices=LOG_FORMATS),
    "mapping": Key("string", None),
    "topic": Key("string", None),
    "stamp": Key("choice", "header", choices=("header", "receive")),
    "nan": Key("choice", "refuse", choices=("refuse", "skip")),
    "gaps": Key("choice", "refuse", choices=("refuse", "longest", "interpolate")),
    "dt": Key("number", None, **_POS),
    "velocity": Key("choice", "savgol", choices=("savgol", "central", "first_order")),
    "quiet": Key("numbers", None),  # checked by _quiet_ranges: [[t0, t1], ...]
    "friction": Key("string", None),
    "v_c": Key("number", 1e-2, **_POS),
    "contacts": Key("integer", 8, low=1),
    "bumps": Key("integer", 2, low=1),
    "amplitude": Key("numbers", [2.0, 10.0], **_POS, high=MAX_FORCE),
    "width": Key("numbers", [0.05, 0.3], **_POS),
    "settle": Key("number", 0.2, low=0),
    "onset_window": Key("number", 0.05, **_POS),
    "seed": Key("integer", 0, low=0),
    "false_alarm_rate": Key("number", 1e-3, low=0, low_open=True, high=1, high_open=True),
}

_ARM_KEYS = {"duration", "lipschitz", "noise_power", "seeds", "settle", "impact_time",
             "impact_peak", "impact_duration", "contact_move_start", "inertia_error",
             "seed", "simulator"}  # fmt: skip
#: the [problem] keys each kind of robot takes ("arm7": also any model file)
ROBOT_KEYS = {
    "point_mass": {"mass", "duration", "lipschitz", "noise_power", "seeds", "scenarios",
                   "settle", "bumps", "seed", "simulator"},
    "arm7": _ARM_KEYS,
}  # fmt: skip


def robot_keys(robot: str) -> set:
    """The ``[problem]`` keys a robot takes (a model file: those of ``arm7``)."""
    return ROBOT_KEYS["point_mass" if robot == "point_mass" else "arm7"]


@dataclasses.dataclass(frozen=True)
class ProblemConfig(Keyed):
    robot: str
    mass: float
    duration: float | None
    lipschitz: float | None
    noise_power: float
    seeds: int
    scenarios: int
    settle: float
    bumps: int
    impact_time: float
    impact_peak: float
    impact_duration: float
    contact_move_start: float
    inertia_error: float
    seed: int
    simulator: str = "auto"


@dataclasses.dataclass(frozen=True)
class ObserverConfig(Keyed):
    kind: str
    safety: tuple
    compare_fo: bool
    discretization: str
    constraint: str = "certificate"
    price_levels: tuple = (0.5, 0.2, 0.0)
    price_steps: int | None = None
    pole_decay: float = 0.0
    pole_damping: float = 0.0
    pole_bandwidth: float | None = None

    @property
    def pole_region(self) -> PoleRegion | None:
        """The pole region the ``pole_*`` keys give (None: none set, only stability)."""
        if self.pole_decay == 0 and self.pole_damping == 0 and self.pole_bandwidth is None:
            return None
        bandwidth = float("inf") if self.pole_bandwidth is None else self.pole_bandwidth
        return PoleRegion(self.pole_decay, self.pole_damping, bandwidth)


@dataclasses.dataclass(frozen=True)
class LossConfig(Keyed):
    noise_weight: float
    delay_weight: float
    threshold: float


@dataclasses.dataclass(frozen=True)
class OptimizerConfig(Keyed):
    steps: int
    learning_rate: float
    patience: int
    smoothing: float


@dataclasses.dataclass(frozen=True)
class DeltaConfig(Keyed):
    d1: float
    d3: float
    d4: float


@dataclasses.dataclass(frozen=True)
class LogConfig(Keyed):
    """``[log]``: a robot log to tune on. ``path``, ``mapping``, ``friction`` (a file) and
    ``robot`` (a model file) are absolute (given relative to the config's folder);
    ``friction``: None, ``"identify"`` (on the quiet stretch) or a ``friction.json``;
    ``quiet``: ``((t0, t1), ...)`` seconds from the log's start, or None (replay's default:
    the first 20 % of the log, at most 2 s)."""

    path: str
    robot: str
    format: str
    mapping: str | None
    topic: str | None
    stamp: str
    nan: str
    gaps: str
    dt: float | None
    velocity: str
    quiet: tuple | None
    friction: str | None
    v_c: float
    contacts: int
    bumps: int
    amplitude: tuple
    width: tuple
    settle: float
    onset_window: float
    seed: int
    false_alarm_rate: float


@dataclasses.dataclass(frozen=True)
class TuningConfig(Keyed):
    """A checked tuning config; ``scenarios``: the robot problem's named scenarios
    (:class:`momobs_jax.sim.scenarios.ScenarioConfig`; empty for the point mass);
    ``log``: the ``[log]`` table when tuning on a log (then ``problem`` holds only the
    defaults and the log's robot)."""

    problem: ProblemConfig
    observer: ObserverConfig
    loss: LossConfig
    optimizer: OptimizerConfig
    delta: DeltaConfig
    scenarios: tuple = ()
    log: LogConfig | None = None

    def as_dict(self) -> dict:
        out = super().as_dict()
        out["scenarios"] = [sc.as_json() for sc in self.scenarios]
        if not out["scenarios"]:
            del out["scenarios"]  # a point-mass run keeps the identity it had
        if self.log is None:
            del out["log"]  # as do the simulated problems
        else:
            del out["problem"]  # the log is the problem
        return out


_RECORDS = {"problem": ProblemConfig, "observer": ObserverConfig, "loss": LossConfig,
            "optimizer": OptimizerConfig, "delta": DeltaConfig}  # fmt: skip


def _default_duration(robot: str) -> float:
    """The problem builder's own default (read from its signature, not repeated here)."""
    from momobs_jax.tuning.problems import point_mass_problem, robot_problem

    builder = point_mass_problem if robot == "point_mass" else robot_problem
    return inspect.signature(builder).parameters["duration"].default


def load_config(path: str | Path) -> TuningConfig:
    """Read and validate a tuning config; a robot file is relative to the config's folder.

    Raises:
      FileNotFoundError: no such file.
      ConfigError: not TOML, an unknown section or key, a wrong type, a bad value.
    """
    raw = read_toml(path, "tuning config", "see tuning/configs/ for examples", ConfigError)
    return validate(raw, str(path), base=Path(path).parent)


def validate(raw: dict, where: str = "config", base=None) -> TuningConfig:
    """Check a parsed tuning config (not modified) and fill in defaults."""
    from momobs_jax.robots.resolve import robot_name

    allowed = [*SCHEMA, "scenarios", "log"]
    for section in raw:
        if section not in allowed:
            raise ConfigError(
                f"{where}: unknown section [{section}]; allowed: "
                + ", ".join(f"[{s}]" for s in SCHEMA)
                + ", [[scenarios]], [log]"
            )
    if "log" in raw:
        return _log_config(raw, where, base)
    problem = raw.get("problem", {})
    robot = problem.get("robot", "point_mass") if isinstance(problem, dict) else None
    duration = problem.get("duration") if isinstance(problem, dict) else None
    if not isinstance(duration, (int, float)) or isinstance(duration, bool) or duration <= 0:
        duration = _default_duration(robot) if isinstance(robot, str) else None
    values = {
        section: read_table(raw.get(section, {}), keys, where, f"[{section}]", ConfigError,
                            duration=duration)
        for section, keys in SCHEMA.items()
    }  # fmt: skip
    p = values["problem"]
    p["robot"] = robot_name(p["robot"], where, "[problem] robot", base, ConfigError)
    extra = set(raw.get("problem", {})) - robot_keys(p["robot"]) - {"robot"}
    if extra:
        raise ConfigError(
            f"{where}: [problem] key(s) {sorted(extra)} do not apply to robot '{robot}'"
        )
    o = values["observer"]
    _check_form(o["kind"], o["discretization"], f"{where}: [observer] discretization = ")
    _check_pole_region(o, where)
    cfg = TuningConfig(**{s: _RECORDS[s](**v) for s, v in values.items()})
    scenarios = raw.get("scenarios")
    if p["robot"] == "point_mass":
        if scenarios is not None:
            raise ConfigError(
                f"{where}: [[scenarios]] apply to robots other than the point mass (its "
                "problem draws random bumps: [problem] scenarios, bumps, lipschitz)"
            )
        return cfg
    return dataclasses.replace(cfg, scenarios=_robot_scenarios(cfg, scenarios, where))


def _robot_scenarios(cfg: TuningConfig, scenarios, where: str) -> tuple:
    """The robot problem's scenarios, checked for its robot as a study checks them."""
    from momobs_jax.robots.resolve import cached_robot
    from momobs_jax.sim.scenarios import check_scenario

    p = cfg.problem
    duration = p.duration if p.duration is not None else _default_duration(p.robot)
    if scenarios is None:
        if p.impact_time + p.impact_duration >= duration:
            raise ConfigError(
                f"{where}: [problem] impact_time + impact_duration must end before duration "
                f"= {duration:g} s"
            )
        scenarios = [{"name": "impact_contact", "type": "impact_contact", "t0": p.impact_time,
                      "peak": p.impact_peak, "duration": p.impact_duration,
                      "contact_t0": p.contact_move_start}]  # fmt: skip
    if not isinstance(scenarios, list) or not scenarios:
        raise ConfigError(f"{where}: [[scenarios]] must be one or more tables")
    robot = cached_robot(p.robot, p.mass)
    return tuple(
        check_scenario(sc, i, robot, duration, where, ConfigError) for i, sc in enumerate(scenarios)
    )


def _quiet_ranges(value, where: str) -> tuple | None:
    """``[log] quiet``: a non-empty list of ``[start, end]`` pairs, ``0 <= start < end``."""
    if value is None:
        return None
    label = f"{where}: [log] quiet"
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{label} must be a list of [start, end] pairs (s), got {value!r}")
    out = []
    for i, r in enumerate(value):
        if not (isinstance(r, list) and len(r) == 2):
            raise ConfigError(f"{label}[{i}] must be a [start, end] pair (s), got {r!r}")
        a, b = (check_value(f"{label}[{i}]", x, Key("number", low=0), ConfigError) for x in r)
        if not a < b:
            raise ConfigError(f"{label}[{i}] = {r!r} needs start < end")
        out.append((a, b))
    return tuple(out)


def _file(value, key: str, where: str, base) -> str:
    """A ``[log]`` file key, relative to the config's folder, that must exist."""
    path = config_path(value, base)
    if not path.exists():
        raise ConfigError(
            f"{where}: [log] {key} = {value!r}: no such file ({path}); paths are relative to "
            "the config's folder"
        )
    return str(path.resolve())


def _log_config(raw: dict, where: str, base) -> TuningConfig:
    """A config with ``[log]``: the log's table checked, the other sections as usual."""
    from momobs_jax.robots.resolve import robot_name

    if "scenarios" in raw:
        raise ConfigError(
            f"{where}: [log] and [[scenarios]] exclude each other (a log is tuned on its own "
            "motion with injected contacts); remove one"
        )
    if "problem" in raw:
        raise ConfigError(
            f"{where}: [problem] does not apply with [log] (the log is the problem); put robot, "
            "settle and seed in [log]"
        )
    given = raw["log"]
    v = read_table(given, LOG_SCHEMA, where, "[log]", ConfigError, skip=("quiet",))
    v["quiet"] = _quiet_ranges(v["quiet"], where)
    for key in ("amplitude", "width"):
        x = v[key]
        if len(x) != 2 or not x[0] <= x[1]:
            raise ConfigError(
                f"{where}: [log] {key} must be [low, high] with low <= high, got {list(x)}"
            )
    v["amplitude"], v["width"] = tuple(v["amplitude"]), tuple(v["width"])
    v["robot"] = robot_name(v["robot"], where, "[log] robot", base, ConfigError)
    v["path"] = _file(v["path"], "path", where, base)
    if v["mapping"] is not None:
        v["mapping"] = _file(v["mapping"], "mapping", where, base)
    if v["friction"] not in (None, "identify"):
        v["friction"] = _file(v["friction"], "friction", where, base)
    fmt, path = v["format"], Path(v["path"])
    bag = path.suffix in (".db3", ".mcap") or (path / "metadata.yaml").is_file()
    if path.is_dir() and not bag:
        raise ConfigError(
            f"{where}: [log] path {path} is a folder without metadata.yaml; expected a CSV "
            "file, or a rosbag2 (a folder with metadata.yaml, a .db3 or a .mcap file)"
        )
    if fmt == "auto":
        fmt = "rosbag" if bag else "csv"
    if fmt == "rosbag" and not bag:
        raise ConfigError(
            f"{where}: [log] format = 'rosbag' but {path} is not a rosbag2 (.db3, .mcap or a "
            "folder with metadata.yaml)"
        )
    if fmt == "csv" and v["mapping"] is None:
        raise ConfigError(
            f"{where}: [log] path {path.name} is a CSV: give mapping = 'columns.toml' or "
            "format = 'franka' / 'kuka_fri' (a preset)"
        )
    if fmt != "rosbag" and v["topic"] is not None:
        raise ConfigError(f"{where}: [log] topic applies to rosbag2 logs only")
    if fmt == "rosbag" and v["mapping"] is not None:
        raise ConfigError(f"{where}: [log] mapping applies to CSV logs only")
    v["format"] = fmt
    values = {
        section: read_table(raw.get(section, {}), keys, where, f"[{section}]", ConfigError)
        for section, keys in SCHEMA.items()
        if section != "problem"
    }
    values["problem"] = read_table({}, SCHEMA["problem"], where, "[problem]", ConfigError)
    values["problem"]["robot"] = v["robot"]
    o = values["observer"]
    _check_form(o["kind"], o["discretization"], f"{where}: [observer] discretization = ")
    _check_pole_region(o, where)
    records = {s: _RECORDS[s](**x) for s, x in values.items()}
    return TuningConfig(**records, log=LogConfig(**v))  # type: ignore[arg-type]


def _check_form(kind: str, form: str, what: str) -> None:
    """A discretisation other than explicit Euler only for an observer that has one."""
    if form != "explicit" and spec_named(kind).implicit is None:
        two = " and ".join(two_forms())
        raise ConfigError(f"{what}{form!r} applies to {two} only ({kind} has one form)")


def _check_pole_region(o: dict, where: str) -> None:
    """``pole_*`` keys only for a linear observer, and a region some pole can be in."""
    region = ObserverConfig(**o).pole_region
    if region is None:
        return
    set_keys = [k for k in ("pole_decay", "pole_damping", "pole_bandwidth")
                if o[k] not in (0.0, None)]  # fmt: skip
    if o["kind"] not in linear_kinds():
        raise ConfigError(
            f"{where}: [observer] {', '.join(set_keys)} apply to the linear observers "
            f"({', '.join(linear_kinds())}), not {o['kind']} (its constraint is the "
            "certificate); remove them"
        )
    if region.decay > region.bandwidth:  # (each key's range is checked by the schema)
        raise ConfigError(
            f"{where}: [observer] pole_decay = {region.decay:g} 1/s exceeds pole_bandwidth = "
            f"{region.bandwidth:g} rad/s: no pole has both (-Re s <= |s|); lower pole_decay "
            "or raise pole_bandwidth"
        )


def with_observer(cfg: TuningConfig, kind: str, where: str) -> TuningConfig:
    """``cfg`` with ``[observer] kind = kind`` (``momobs tune --observer``: the same problem
    for another observer), checked as the config's own key is (a registered observer, its
    discretisation, its pole region)."""
    if kind not in KINDS:
        raise ConfigError(f"{where}: --observer must be one of {', '.join(KINDS)}, got {kind!r}")
    o = dataclasses.replace(cfg.observer, kind=kind)
    _check_form(kind, o.discretization, f"{where}: --observer {kind} with [observer] "
                "discretization = ")  # fmt: skip
    _check_pole_region(dataclasses.asdict(o), f"{where}: --observer {kind}")
    return dataclasses.replace(cfg, observer=o)


def with_discretization(cfg: TuningConfig, form: str, where: str) -> TuningConfig:
    """``cfg`` with ``[observer] discretization = form`` (``momobs tune --discretization``),
    checked as the config's own key is."""
    _check_form(cfg.observer.kind, form, f"{where}: --discretization ")
    return dataclasses.replace(cfg, observer=dataclasses.replace(cfg.observer, discretization=form))
