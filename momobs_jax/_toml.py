"""Config files: TOML read into frozen, typed records, every value checked with one style.

Study configs (:mod:`momobs_jax.studies.config`) and tuning configs
(:mod:`momobs_jax.tuning.config`) are both read here: :func:`read_toml` parses the file, and
:func:`read_table` checks one table against a declaration of its keys (:class:`Key`), so
both say the same thing the same way: ``cfg.toml: [study] seeds must be an integer, got
2.5 (float)``, ``cfg.toml: [[scenarios]][2] 'hit' amplitude must be a number, got 'ten'
(str)``. The records are frozen dataclasses; :class:`Keyed` gives them read-only
``cfg["study"]["seeds"]`` access as well as attribute access.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Collection
from pathlib import Path
from typing import Any

from momobs_jax._checks import check_number


class ConfigError(ValueError):
    """A config that cannot run; the message names the file, the key and the fix."""


def read_toml(path, what: str, hint: str, error: type[Exception] = ValueError) -> dict:
    """Parse ``path``; ``FileNotFoundError`` (with ``hint``) if missing, ``error`` if not TOML."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at '{path}'; {hint}")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML ({err})") from err


class Keyed:
    """Read-only mapping access to a frozen dataclass's fields: ``cfg["study"]["seeds"]``."""

    def __getitem__(self, key: str):
        if key not in self.keys():
            raise KeyError(f"{type(self).__name__} has no '{key}'; it has {list(self.keys())}")
        return getattr(self, key)

    def __contains__(self, key) -> bool:
        return key in self.keys()

    def keys(self) -> list[str]:
        return [f.name for f in dataclasses.fields(self)]  # type: ignore[arg-type]

    def get(self, key: str, default=None):
        return getattr(self, key) if key in self.keys() else default

    def as_dict(self) -> dict:
        """The record as plain JSON-able values (tuples as lists, nested records as dicts)."""
        return {k: _plain(getattr(self, k)) for k in self.keys()}


def _plain(x):
    if isinstance(x, Keyed):
        return x.as_dict()
    if isinstance(x, (tuple, list)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return x


_REQUIRED: Any = object()

#: bounds that keep every computation finite (simulation and observers, float32 included):
#: a force or torque of a scenario or an injected contact (N, N·m), a velocity-noise power
#: per sample ((rad/s)^2: sigma up to 0.1 rad/s), a Lipschitz bound of tau_e (N·m/s)
MAX_FORCE = 1e5
MAX_NOISE_POWER = 1e-2
MAX_LIPSCHITZ = 1e6


@dataclasses.dataclass(frozen=True)
class Key:
    """One key of a table: its kind, default and range.

    ``kind``: ``"number"``, ``"integer"``, ``"bool"``, ``"string"``, ``"choice"`` (one of
    ``choices``), ``"axis"`` (a non-empty list of distinct numbers, read as a tuple),
    ``"numbers"`` (a non-empty list of numbers), ``"vector3"`` (3 numbers, not all 0) or
    ``"name"`` (a string or a non-negative integer index). ``time``: a number within
    ``[0, duration)``. ``empty``: ``"numbers"`` may be ``[]``. ``None`` as the default means
    "not given".
    """

    kind: str
    default: Any = _REQUIRED
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: Collection[Any] = ()
    time: bool = False
    empty: bool = False


def _type_name(value) -> str:
    return type(value).__name__


def check_value(where: str, value, key: Key, error: type[Exception], duration=None):
    """``value`` checked against ``key`` (message prefix ``where``); returns it typed."""
    limits: dict[str, Any] = dict(
        low=key.low, high=key.high, low_open=key.low_open, high_open=key.high_open
    )
    if key.time and duration is not None:
        limits = dict(low=0.0, high=duration, low_open=False, high_open=True)
    kind = key.kind
    if kind in ("number", "integer"):
        x = check_number(where, value, integer=kind == "integer", error=error, **limits)
        return int(x) if kind == "integer" else float(x)
    if kind == "bool":
        if not isinstance(value, bool):
            raise error(f"{where} must be true or false, got {value!r} ({_type_name(value)})")
        return value
    if kind == "string":
        if not isinstance(value, str) or not value:
            raise error(f"{where} must be a non-empty string, got {value!r} ({_type_name(value)})")
        return value
    if kind == "choice":
        if value not in key.choices:
            shown = ", ".join(repr(c) for c in key.choices)
            raise error(f"{where} must be one of {shown}, got {value!r}")
        return value
    if kind == "name":
        if isinstance(value, str) and value:
            return value
        if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
            return value
        raise error(f"{where} must be a name (string) or an index (integer >= 0), got {value!r}")
    if kind in ("axis", "numbers", "vector3"):
        if kind == "vector3":
            if not (isinstance(value, list) and len(value) == 3):
                raise error(f"{where} must be a list of 3 numbers, got {value!r}")
        elif not isinstance(value, list) or not (value or key.empty):
            what = ("a list of numbers" if key.empty else "a non-empty list of numbers") + (
                " (an axis)" if kind == "axis" else "")  # fmt: skip
            raise error(f"{where} must be {what}, got {value!r}")
        xs = tuple(
            float(check_number(f"{where}[{i}]", x, error=error, **limits))
            for i, x in enumerate(value)
        )
        if kind == "axis" and len(set(xs)) != len(xs):
            raise error(f"{where} has repeated values {list(value)}")
        if kind == "vector3" and not any(xs):
            raise error(f"{where} must not be [0, 0, 0]")
        return xs
    raise AssertionError(kind)


def read_table(
    given,
    keys: dict[str, Key],
    where: str,
    label: str,
    error: type[Exception],
    *,
    duration: float | None = None,
    skip: tuple = (),
) -> dict:
    """Check table ``given`` (``label`` is its name in messages, e.g. ``"[study]"``) against
    ``keys``: unknown keys, types and ranges; returns every key's checked value (defaults
    filled; a key whose default is ``None`` stays ``None`` when not given). Keys in
    ``skip`` are left to the caller (their raw value, or the default)."""
    if not isinstance(given, dict):
        raise error(f"{where}: {label} must be a table")
    unknown = [k for k in given if k not in keys]
    if unknown:
        raise error(f"{where}: unknown key '{unknown[0]}' in {label}; allowed: {sorted(keys)}")
    out = {}
    for name, key in keys.items():
        if name not in given:
            if key.default is _REQUIRED:
                raise error(f"{where}: {label} needs {name}")
            out[name] = key.default
        elif name in skip:
            out[name] = given[name]
        else:
            out[name] = check_value(f"{where}: {label} {name}", given[name], key, error, duration)
    return out


def config_path(value, base) -> Path:
    """A path given in a config: as it is if absolute, else relative to ``base`` (the
    config's folder; ``None``: the working directory)."""
    path = Path(value)
    return path if path.is_absolute() or base is None else Path(base) / path


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
