"""``momobs tune`` configuration files (TOML), checked before any compute."""

from __future__ import annotations

import inspect
from pathlib import Path

from momobs_jax._checks import check_number
from momobs_jax._toml import read_toml
from momobs_jax.observers.implicit import DISCRETIZATIONS

_NUMBER = (int, float)

#: section -> key -> (accepted types, default)
SCHEMA: dict[str, dict[str, tuple]] = {
    "problem": {
        "robot": ((str,), "point_mass"),
        "mass": (_NUMBER, 1.0),
        "duration": (_NUMBER, None),
        "lipschitz": (_NUMBER, None),
        "noise_power": (_NUMBER, 50e-9),
        "seeds": ((int,), 8),
        "scenarios": ((int,), 4),
        "settle": (_NUMBER, 0.2),
        "bumps": ((int,), 3),
        "impact_time": (_NUMBER, 0.45),
        "impact_peak": (_NUMBER, 30.0),
        "impact_duration": (_NUMBER, 0.02),
        "contact_move_start": (_NUMBER, 0.7),
        "inertia_error": (_NUMBER, 0.0),
        "seed": ((int,), 0),
    },
    "observer": {
        "kind": ((str,), "SOSML"),
        "safety": ((list,), [1.05, 1.3, 2.0]),
        "compare_fo": ((bool,), True),
        "discretization": ((str,), "explicit"),
    },
    "loss": {
        "noise_weight": (_NUMBER, 1.0),
        "delay_weight": (_NUMBER, 0.0),
        "threshold": (_NUMBER, 3.0),
    },
    "optimizer": {
        "steps": ((int,), 200),
        "learning_rate": (_NUMBER, 0.05),
        "patience": ((int,), 50),
        "smoothing": (_NUMBER, 1e-3),
    },
    "delta": {"d1": (_NUMBER, 0.0), "d3": (_NUMBER, 0.0), "d4": (_NUMBER, 0.0)},
}

ROBOT_KEYS = {
    "point_mass": {"mass", "duration", "lipschitz", "noise_power", "seeds", "scenarios",
                   "settle", "bumps", "seed"},
    "arm7": {"duration", "lipschitz", "noise_power", "seeds", "settle", "impact_time",
             "impact_peak", "impact_duration", "contact_move_start", "inertia_error", "seed"},
}  # fmt: skip


#: ranges of the numbers (check_number's keywords); "time": within [0, duration)
RANGES = {
    "problem": {
        "mass": {"low": 0, "low_open": True}, "duration": {"low": 0, "low_open": True},
        "lipschitz": {"low": 0, "low_open": True}, "noise_power": {"low": 0},
        "seeds": {"low": 1}, "scenarios": {"low": 1}, "settle": "time", "bumps": {"low": 1},
        "impact_time": "time", "impact_peak": {}, "impact_duration": {"low": 0, "low_open": True},
        "contact_move_start": "time", "inertia_error": {"low": 0, "high": 0.5, "high_open": True},
        "seed": {"low": 0},
    },
    "loss": {"noise_weight": {"low": 0}, "delay_weight": {"low": 0},
             "threshold": {"low": 0, "low_open": True}},
    "optimizer": {"steps": {"low": 1}, "learning_rate": {"low": 0, "low_open": True},
                  "patience": {"low": 1}, "smoothing": {"low": 0, "low_open": True}},
    "delta": {"d1": {"low": 0}, "d3": {"low": 0}, "d4": {"low": 0}},
}  # fmt: skip


class ConfigError(ValueError):
    """A bad configuration; the message names the file, the key and the fix."""


def _default_duration(robot: str) -> float:
    """The problem builder's own default (read from its signature, not repeated here)."""
    from momobs_jax.tuning.problems import arm7_problem, point_mass_problem

    builder = point_mass_problem if robot == "point_mass" else arm7_problem
    return inspect.signature(builder).parameters["duration"].default


def load_config(path: str | Path) -> dict:
    """Read and validate a tuning config; returns ``{section: {key: value}}`` with defaults.

    Raises:
      FileNotFoundError: no such file.
      ConfigError: not TOML, an unknown section or key, a wrong type, a bad value.
    """
    raw = read_toml(path, "tuning config", "see tuning/configs/ for examples", ConfigError)
    return validate(raw, str(path))


def validate(raw: dict, where: str = "config") -> dict:
    out: dict = {}
    for section in raw:
        if section not in SCHEMA:
            raise ConfigError(
                f"{where}: unknown section [{section}]; allowed: "
                + ", ".join(f"[{s}]" for s in SCHEMA)
            )
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        if not isinstance(given, dict):
            raise ConfigError(f"{where}: [{section}] must be a table")
        for key in given:
            if key not in keys:
                raise ConfigError(
                    f"{where}: unknown key '{key}' in [{section}]; allowed: {', '.join(keys)}"
                )
        out[section] = {}
        for key, (types, default) in keys.items():
            value = given.get(key, default)
            wrong = not isinstance(value, types) or (isinstance(value, bool) and bool not in types)
            if value is not None and wrong:
                names = " or ".join(t.__name__ for t in types)
                raise ConfigError(
                    f"{where}: [{section}] {key} must be {names}, "
                    f"got {value!r} ({type(value).__name__})"
                )
            out[section][key] = value
    robot = out["problem"]["robot"]
    if robot not in ROBOT_KEYS:
        raise ConfigError(
            f"{where}: [problem] robot must be one of {sorted(ROBOT_KEYS)}, got '{robot}'"
        )
    extra = set(raw.get("problem", {})) - ROBOT_KEYS[robot] - {"robot"}
    if extra:
        raise ConfigError(
            f"{where}: [problem] key(s) {sorted(extra)} do not apply to robot '{robot}'"
        )
    kind = out["observer"]["kind"]
    if kind not in ("SOSML", "SOSM", "FO"):
        raise ConfigError(f"{where}: [observer] kind must be SOSML, SOSM or FO, got '{kind}'")
    form = out["observer"]["discretization"]
    if form not in DISCRETIZATIONS:
        raise ConfigError(
            f"{where}: [observer] discretization must be one of {list(DISCRETIZATIONS)}, "
            f"got {form!r}"
        )
    if form != "explicit" and kind == "FO":
        raise ConfigError(
            f"{where}: [observer] discretization = {form!r} applies to SOSM and SOSML only"
        )
    safety = out["observer"]["safety"]
    if not safety or not all(isinstance(x, _NUMBER) and not isinstance(x, bool) for x in safety):
        raise ConfigError(
            f"{where}: [observer] safety must be a list of numbers > 1, got {safety!r}"
        )
    for i, x in enumerate(safety):
        check_number(f"{where}: [observer] safety[{i}]", x, low=1, low_open=True,
                     error=ConfigError)  # fmt: skip
    duration = out["problem"]["duration"]
    if duration is None:
        duration = _default_duration(robot)
    for section, ranges in RANGES.items():
        for key, limits in ranges.items():
            value = out[section][key]
            if value is None or (section == "problem" and key not in ROBOT_KEYS[robot]):
                continue
            if limits == "time":
                limits = {"low": 0, "high": duration, "high_open": True}
            integer = isinstance(SCHEMA[section][key][1], int) and section != "delta"
            check_number(f"{where}: [{section}] {key}", value, integer=integer,
                         error=ConfigError, **limits)  # fmt: skip
            if key == "settle":  # (also inside [0, duration) above)
                limits = {}
    if robot == "arm7":
        p = out["problem"]
        if p["impact_time"] + p["impact_duration"] >= duration:
            raise ConfigError(
                f"{where}: [problem] impact_time + impact_duration must end before duration "
                f"= {duration:g} s"
            )
    return out
