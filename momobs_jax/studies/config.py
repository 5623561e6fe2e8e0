"""Study configs: TOML -> a frozen, typed :class:`StudyConfig`, checked before any compute.

A config has ``[study]`` (the robot, the duration, seeds, metric settings, the axes of
thresholds and model perturbations), ``[[scenarios]]`` (:mod:`momobs_jax.sim.scenarios`),
and gain sets ``[gains.NAME]`` (numbers, or ``file = "gains.json"`` as ``momobs tune``
wrote it) and/or ``[random_gains]``. Every value is checked here (types, finiteness,
ranges, times within the duration, joints and bodies of the robot, gains per joint, gain
files), with the style of :mod:`momobs_jax._toml`, so that a study that starts runs to the
end with defined metrics.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from momobs_jax._toml import (
    MAX_FORCE,
    MAX_NOISE_POWER,
    ConfigError,
    Key,
    Keyed,
    check_value,
    config_path,
    read_table,
    read_toml,
)
from momobs_jax.gains_file import GAIN_KINDS, gains_from_values, read_gains_file
from momobs_jax.observers.implicit import DISCRETIZATIONS
from momobs_jax.observers.registry import observer_spec, two_forms
from momobs_jax.robots.resolve import cached_robot, robot_file_digest, robot_name
from momobs_jax.sim import scenarios as _scenarios


class StudyConfigError(ConfigError):
    """A study config that cannot run; the message says what to fix."""


_POSITIVE: dict[str, Any] = {"low": 0, "low_open": True}
#: [study]: every key, its kind, default and range
STUDY_KEYS = {
    "robot": Key("string", "arm7"),
    "mass": Key("number", 1.0, **_POSITIVE),
    "duration": Key("number", 1.6, **_POSITIVE),
    "seeds": Key("integer", 64, low=1),
    "seed": Key("integer", 0, low=0),
    "chunk": Key("integer", 32, low=1),
    "noise_power": Key("number", 50e-9, low=0, high=MAX_NOISE_POWER),
    "settle": Key("number", 0.2, **_POSITIVE),
    "thresholds": Key("axis", [3.0], **_POSITIVE, high=MAX_FORCE),
    "band": Key("number", 0.5, **_POSITIVE),
    "max_lag": Key("integer", 100, low=1),
    "track_after": Key("number", 0.3, low=0),
    "onset_level": Key("number", 0.1, **_POSITIVE),
    "perturbations": Key("axis", [0.0], low=0, high=0.5, high_open=True),
    # the plant's simulator: MuJoCo's C library on CPU threads, MJX, or "auto" (C without an
    # accelerator or with >= 8 CPU threads, else MJX; sim/native.py resolve_backend)
    "simulator": Key("choice", "auto", choices=("auto", "mujoco", "mjx")),
}


@dataclasses.dataclass(frozen=True)
class StudySettings(Keyed):
    """``[study]``: ``robot`` is ``"arm7"``, ``"point_mass"`` or a model file's absolute
    path; times in s; ``thresholds`` (N·m) and ``perturbations`` (relative inertia errors)
    are axes of the results."""

    robot: str
    mass: float
    duration: float
    seeds: int
    seed: int
    chunk: int
    noise_power: float
    settle: float
    thresholds: tuple[float, ...]
    band: float
    max_lag: int
    track_after: float
    onset_level: float
    perturbations: tuple[float, ...]
    simulator: str = "auto"


@dataclasses.dataclass(frozen=True)
class GainSetConfig(Keyed):
    """One gain set: its name, the gains (per joint or scalar leaves), the observer's
    discretisation, and the file it was read from (None: written in the config)."""

    name: str
    gains: Any
    discretization: str = "explicit"
    file: str | None = None


@dataclasses.dataclass(frozen=True)
class StudyConfig(Keyed):
    """A checked study: settings, scenarios (:class:`momobs_jax.sim.scenarios.ScenarioConfig`)
    and gain sets, in the config's order (the order is the ``gain_set`` axis)."""

    study: StudySettings
    scenarios: tuple
    gain_sets: tuple
    source: str = "study config"

    def keys(self) -> list[str]:
        return ["study", "scenarios", "gains", "gain_files", "discretization"]

    def as_dict(self) -> dict:
        """The config as JSON (what the study's manifest records)."""
        return jsonable_config(self)

    @property
    def gains(self):
        """``{name: gains}`` (read-only), in the config's order."""
        return MappingProxyType({g.name: g.gains for g in self.gain_sets})

    @property
    def gain_names(self) -> list[str]:
        return [g.name for g in self.gain_sets]

    @property
    def discretization(self) -> dict:
        """``{name: form}`` of the gain sets that are not explicit Euler."""
        return {g.name: g.discretization for g in self.gain_sets if g.discretization != "explicit"}

    @property
    def gain_files(self) -> dict:
        return {g.name: g.file for g in self.gain_sets if g.file is not None}

    def gain_set(self, name: str) -> GainSetConfig:
        for g in self.gain_sets:
            if g.name == name:
                return g
        raise KeyError(f"no gain set '{name}'; the gain sets are {self.gain_names}")

    def with_seeds(self, seeds: int) -> StudyConfig:
        """The same study with ``seeds`` noise seeds (chunks no larger than that)."""
        check_value("seeds", seeds, Key("integer", low=1), ValueError)
        study = dataclasses.replace(self.study, seeds=seeds, chunk=min(self.study.chunk, seeds))
        return dataclasses.replace(self, study=study)


def discretization_of(cfg: StudyConfig, name: str) -> str:
    """The discretisation a gain set of ``cfg`` runs with (``"explicit"`` by default)."""
    return cfg.gain_set(name).discretization


# --- loading --------------------------------------------------------------------------
def load_study_config(path) -> StudyConfig:
    """Read and check a study config file (:func:`check_study_config`); a robot file and
    gain files named in it are read relative to the config's folder."""
    raw = read_toml(path, "study config", "see momobs_jax/studies/*.toml", StudyConfigError)
    return check_study_config(raw, str(path), base=Path(path).parent)


def check_study_config(raw, where: str = "study config", base=None) -> StudyConfig:
    """Validate a study config (as parsed TOML, or an already checked
    :class:`StudyConfig`, returned as it is) and fill in defaults; raises
    :class:`StudyConfigError` naming the key and the fix. ``raw`` is not modified.

    Args:
      raw: the parsed config.
      where: its name in messages (the file path).
      base: the folder that robot and gain-file paths are relative to (default: the
        working folder).
    """
    if isinstance(raw, StudyConfig):
        return raw
    if not isinstance(raw, dict):
        raise StudyConfigError(f"{where}: a study config is a table of sections, got {raw!r}")
    allowed = {"study", "scenarios", "gains", "random_gains"}
    for section in raw:
        if section not in allowed:
            raise StudyConfigError(
                f"{where}: unknown section [{section}]; allowed: {sorted(allowed)}"
            )
    values = read_table(raw.get("study", {}), STUDY_KEYS, where, "[study]", StudyConfigError)
    values["robot"] = robot_name(values["robot"], where, "[study] robot", base, StudyConfigError)
    study = StudySettings(**values)
    for key in ("settle", "track_after"):
        if getattr(study, key) >= study.duration:
            raise StudyConfigError(
                f"{where}: [study] {key} = {getattr(study, key):g} s must be shorter than "
                f"duration = {study.duration:g} s (no samples would count)"
            )
    robot = study_robot(study)
    scenarios = raw.get("scenarios", [])
    if not isinstance(scenarios, list) or not scenarios:
        raise StudyConfigError(f'{where}: no [[scenarios]]; add at least one, e.g. type = "free"')
    checked = tuple(
        _scenarios.check_scenario(sc, i, robot, study.duration, where, StudyConfigError)
        for i, sc in enumerate(scenarios)
    )
    names = [sc.name for sc in checked]
    for name in names:
        if names.count(name) > 1:
            raise StudyConfigError(f"{where}: two scenarios are named '{name}'")
    for i, sc in enumerate(checked):
        first = sc.first_event()
        if np.isfinite(first) and first + study.track_after >= study.duration:
            raise StudyConfigError(
                f"{where}: [[scenarios]][{i}] '{sc.name}': the event at {first:g} s + "
                f"track_after = {study.track_after:g} s leaves no tracking window before "
                f"duration = {study.duration:g} s"
            )
    gain_sets = _gain_sets(raw.get("gains", {}), robot.nv, where, base)
    gain_sets += _random_gains(raw.get("random_gains"), where)
    if not gain_sets:
        raise StudyConfigError(f"{where}: no gain sets; add e.g. [gains.FO25] with K = 25.0")
    return StudyConfig(study, checked, tuple(gain_sets), where)


def study_robot(study: StudySettings):
    """The study's robot (loaded once per process, robot and precision)."""
    return cached_robot(study.robot, study.mass)


# --- gain sets --------------------------------------------------------------------------
def _gain_sets(section, n: int, where: str, base) -> list[GainSetConfig]:
    if not isinstance(section, dict):
        raise StudyConfigError(f"{where}: [gains] must hold tables [gains.NAME]")
    out = []
    for name, table in section.items():
        label = f"{where}: [gains.{name}]"
        if isinstance(table, str):
            table = {"file": table}
        if not isinstance(table, dict):
            raise StudyConfigError(f"{label} must be a table of gains")
        table = dict(table)  # the caller's table is not modified
        form = table.pop("discretization", None)
        if form is not None and form not in DISCRETIZATIONS:
            raise StudyConfigError(
                f"{label} discretization must be one of {list(DISCRETIZATIONS)}, got {form!r}"
            )
        file = None
        if "file" in table:
            gains, file, tuned_form = _gain_from_file(table, n, label, base)
            form = form or tuned_form  # as tuned, unless the table says otherwise
        else:
            gains = _gain_from_table(table, n, label)
        form = form or "explicit"
        spec = observer_spec(gains)
        if form != "explicit" and spec.implicit is None:
            two = " and ".join(two_forms())
            raise StudyConfigError(
                f"{label} discretization = {form!r} applies to the {two} only; "
                f"the {spec.name} observer has one form: remove the key"
            )
        out.append(GainSetConfig(name, gains, form, file))
    return out


def _gain_from_table(table: dict, n: int, label: str):
    kind = next((k for k in GAIN_KINDS.values() if set(k._fields) == set(table)), None)
    if kind is None:
        known = "; ".join(f"{', '.join(k._fields)} ({name})" for name, k in GAIN_KINDS.items())
        raise StudyConfigError(
            f"{label} has keys {sorted(table)}; give the gains of one observer ({known}), or "
            'file = "gains.json" (from momobs tune)'
        )
    for key, value in table.items():
        vals = value if isinstance(value, list) else [value]
        if not vals or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals
        ):
            raise StudyConfigError(f"{label} {key} must be a number > 0 or a list of them")
    return gains_from_values(label, kind, table, n, StudyConfigError)


def _gain_from_file(table: dict, n: int, label: str, base):
    """``file = "gains.json"`` (and ``observer = "SOSML"``): the gains ``momobs tune`` wrote;
    the gain set, the file's path and the discretisation it was tuned for."""
    extra = set(table) - {"file", "observer"}
    if extra:
        raise StudyConfigError(
            f"{label} has key(s) {sorted(extra)}; next to file = give only observer = ..."
        )
    if not isinstance(table["file"], str):
        raise StudyConfigError(f"{label} file must be a path (string), got {table['file']!r}")
    observer = table.get("observer")
    if observer is not None and observer not in GAIN_KINDS:
        raise StudyConfigError(
            f"{label} observer must be one of {', '.join(GAIN_KINDS)}, got {observer!r}"
        )
    path = config_path(table["file"], base)
    gains, meta = read_gains_file(path, n, observer, StudyConfigError, what="the study's robot")
    return gains, str(path), meta["discretization"]


def _random_gains(spec, where: str) -> list[GainSetConfig]:
    """A random design: ``n`` gain sets of one kind, each gain log-uniform in its range."""
    if spec is None:
        return []
    label = "[random_gains]"
    if not isinstance(spec, dict):
        raise StudyConfigError(f"{where}: {label} must be a table")
    kind_name = spec.get("kind", "SOSML")
    kind = GAIN_KINDS.get(kind_name)
    if kind is None:
        raise StudyConfigError(
            f"{where}: {label} kind must be one of {', '.join(GAIN_KINDS)}, got {kind_name!r}"
        )
    keys = {"kind": Key("choice", "SOSML", choices=tuple(GAIN_KINDS)),
            "n": Key("integer", 16, low=1), "seed": Key("integer", 0, low=0),
            **{f: Key("numbers", None, **_POSITIVE) for f in kind._fields}}  # fmt: skip
    values = read_table(spec, keys, where, label, StudyConfigError)
    for f in kind._fields:
        r = values[f]
        if r is None or len(r) != 2:
            raise StudyConfigError(
                f"{where}: {label} needs a [lo, hi] range for each of {kind._fields} ({f}: "
                f"{spec.get(f)!r})"
            )
        if r[1] < r[0]:
            raise StudyConfigError(f"{where}: {label} {f}[1] must be >= {r[0]:g}, got {r[1]!r}")
    rng = np.random.default_rng(values["seed"])
    out = []
    for i in range(values["n"]):
        drawn = {}
        for f in kind._fields:
            lo, hi = values[f]
            drawn[f] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        out.append(GainSetConfig(f"random{i:03d}", kind(**drawn)))
    return out


# --- identity ---------------------------------------------------------------------------
def jsonable_config(cfg: StudyConfig) -> dict:
    """The config as JSON (the manifest's record of it)."""
    forms = cfg.discretization
    study = cfg.study.as_dict()
    # the simulator a study runs on is resolved per machine and joins its identity in
    # config_hash (and the manifest's "simulator"): the key itself is left out, so that the
    # identity is the simulator that ran, whatever the key said ("mjx" adds nothing)
    del study["simulator"]
    return {
        "study": study,
        "scenarios": [sc.as_json() for sc in cfg.scenarios],
        "gains": {
            g.name: {
                "type": type(g.gains).__name__,
                **{f: np.asarray(v).tolist() for f, v in g.gains._asdict().items()},
            }
            for g in cfg.gain_sets
        },
        # the order of the gain sets is the gain_set axis: it is part of the study
        "gain_order": cfg.gain_names,
        # only the non-default forms, so that studies of explicit gains keep their identity
        **({"discretization": forms} if forms else {}),
    }


def config_hash(cfg: StudyConfig, simulator: str = "mjx", *, robot_by_path: bool = False) -> str:
    """The study's identity: every setting and gain value, the gain sets' order, the robot
    (a bundled one by name, a model file by its content: the study folder and the file may
    move, an edited file is another study), and the simulator that ran it (``"mjx"`` or
    ``"mujoco"``, as resolved: MJX's float32 and MuJoCo C's float64 runs differ in
    round-off, so their chunks never mix). ``robot_by_path``: the identity with the model
    file's absolute path instead of its content, which a folder whose manifest has no
    ``robot_model`` record carries (it is resumed under it)."""
    record = jsonable_config(cfg)
    digest = None if robot_by_path else robot_file_digest(cfg.study.robot, error=StudyConfigError)
    if digest is not None:
        record["study"]["robot"] = f"sha256:{digest}"
    if simulator != "mjx":  # MJX adds nothing to the identity; MuJoCo C does
        record["simulator"] = simulator
    text = json.dumps(record, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
