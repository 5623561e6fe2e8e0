"""CSV logs: a column mapping (TOML or a dict), with presets for libfranka and KUKA FRI.

A mapping names the time column(s) and, for each signal, either a pattern with ``{i}`` (one
column per joint, ``i`` counted from ``index_base``; the number of joints is found from the
header) or an explicit list of column names (docs/logs.md, "CSV")::

    [csv]                         # every key but q and tau is optional
    time = "time"                 # or ["sec", "nanosec"]: summed after scaling
    time_scale = 1e-3             # or one per time column; here ms -> s
    q = "state.q[{i}]"            # or ["j1_pos", "j2_pos", ...]
    qd = "state.dq[{i}]"
    tau = "state.tau_J[{i}]"
    tau_ext_ref = "state.tau_ext_hat_filtered[{i}]"
    tau_ext_ref_sign = 1.0        # -1 if the log's estimate has the opposite sign to tau_e
    q_scale = 1.0                 # positions x q_scale are rad (m): 0.017453292519943295 for
    qd_scale = 1.0                # degrees (deg/s); the same for velocities
    index_base = 0
    joints = ["fr3_joint1", ...]  # the columns' joints, by name: matched to a robot's by name
    delimiter = ","

Without ``joints`` the columns carry no names (``#0..``); ``momobs replay`` and ``momobs
tune`` then name them with the robot's joints in order (:func:`momobs_jax.logs.name_joints`),
as a preset's columns are. With ``joints``, the mapping's names are what the columns hold, in
whatever order: the robot's joints are matched to them by name, never by position.

Presets (``preset="franka"`` / ``"kuka_fri"``) fill these for two vendors' layouts; see
:data:`PRESETS` for exactly what each assumes.
"""

from __future__ import annotations

import csv as _csv
import re
from pathlib import Path

import numpy as np

from momobs_jax._atomic import write
from momobs_jax._toml import read_toml
from momobs_jax.logs.joint_log import JointLog, make_log

#: Column layouts of two vendors' logs.
#:
#: ``franka``: the CSV that libfranka's ``franka::logToCSV`` writes (the robot-state log a
#: ``ControlException`` carries, also written by many users' loggers): a header row
#: ``time,success_rate,state.q[0..6],state.q_d[..],state.dq[..],state.dq_d[..],
#: state.tau_J[..],state.tau_ext_hat_filtered[..],cmd....``, ``time`` in milliseconds
#: (``Duration::toMSec``); spaces around names are ignored. That is libfranka 0.9.1 on
#: (July 2022, "Make column names in logToCSV unique"). Releases up to 0.9.0 wrote the
#: layout of :data:`FRANKA_0_9_0`: ``duration, success rate, q[0], q[1], ...,
#: tau_ext_hat_filtered[6],sent commands,q_d[0], ..., tau_J_d[6]`` (``duration`` the same
#: ``toMSec`` stamp), an empty cell under ``sent commands``, and the state and the command
#: both naming ``q_d[i]``, ``dq_d[i]``. The preset tells the two apart by the header and
#: reads the state's columns, left of ``sent commands``. ``tau`` is ``tau_J`` (the measured
#: link-side joint torque, gravity included); ``tau_ext_hat_filtered`` is the robot's own
#: estimate. The columns are the joints 1..7 in order and carry no names: give ``joints=``
#: (or ``joints`` in a mapping).
#:
#: ``kuka_fri``: KUKA ships no CSV logger with the FRI client SDK; this preset assumes one
#: column per value of ``LBRState``'s getters, named after them:
#: ``timestampSec, timestampNanoSec`` (Unix time), ``measuredJointPosition[0..6]``,
#: ``measuredTorque[0..6]``, ``externalTorque[0..6]`` (optional). FRI gives no velocities:
#: derive them (:func:`momobs_jax.logs.with_velocities`).
PRESETS: dict[str, dict] = {
    "franka": {
        "time": "time",
        "time_scale": 1e-3,
        "q": "state.q[{i}]",
        "qd": "state.dq[{i}]",
        "tau": "state.tau_J[{i}]",
        "tau_ext_ref": "state.tau_ext_hat_filtered[{i}]",
        "index_base": 0,
    },
    "kuka_fri": {
        "time": ["timestampSec", "timestampNanoSec"],
        "time_scale": [1.0, 1e-9],
        "q": "measuredJointPosition[{i}]",
        "tau": "measuredTorque[{i}]",
        "tau_ext_ref": "externalTorque[{i}]",
        "index_base": 0,
    },
}

#: The ``franka`` preset for libfranka <= 0.9.0's logToCSV (see :data:`PRESETS`), chosen by
#: the header: the state's columns, found left of the ``sent commands`` separator column.
FRANKA_0_9_0: dict = {
    "time": "duration",
    "time_scale": 1e-3,
    "q": "q[{i}]",
    "qd": "dq[{i}]",
    "tau": "tau_J[{i}]",
    "tau_ext_ref": "tau_ext_hat_filtered[{i}]",
    "index_base": 0,
}
_FRANKA_SEPARATOR = "sent commands"

_KEYS = {
    "time", "time_scale", "q", "qd", "tau", "tau_ext_ref", "tau_ext_ref_sign", "q_scale",
    "qd_scale", "index_base", "joints", "delimiter", "preset",
}  # fmt: skip
_OPTIONAL_SIGNALS = ("qd", "tau_ext_ref")


def load_mapping(path) -> dict:
    """A mapping from a TOML file: its ``[csv]`` table (or the top level)."""
    data = read_toml(path, "CSV mapping", "write one (docs/logs.md, 'CSV')")
    return data.get("csv", data)


def _mapping(mapping, preset) -> tuple[dict, str]:
    if isinstance(mapping, (str, Path)):
        where = str(mapping)
        mapping = load_mapping(mapping)
    else:
        where = "mapping"
    mapping = dict(mapping or {})
    preset = mapping.pop("preset", preset)
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"{where}: unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        given = mapping
        mapping = {**PRESETS[preset], **mapping}
        if preset == "franka":  # which libfranka release: decided by the header (read_csv)
            mapping["_franka"] = sorted(given)
    unknown = sorted(set(mapping) - _KEYS - {"_franka"})
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_KEYS)}")
    for key in ("time", "q", "tau"):
        if key not in mapping:
            what = "a column name" if key == "time" else "a column pattern with {i}"
            raise ValueError(
                f"{where}: needs '{key}' ({what} or a list of columns), or preset = one of "
                f"{sorted(PRESETS)}"
            )
    names = mapping.get("joints")
    if names is not None and not (
        isinstance(names, list) and names and all(isinstance(j, str) for j in names)
    ):
        raise ValueError(f"{where}: joints must be a list of joint names, got {names!r}")
    for key in ("q_scale", "qd_scale", "tau_ext_ref_sign"):
        x = mapping.get(key, 1.0)
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not (np.isfinite(x) and x):
            raise ValueError(f"{where}: {key} must be a finite number other than 0, got {x!r}")
    return mapping, where


def _read_table(path: Path, delimiter: str) -> tuple[list[str], np.ndarray]:
    try:
        with path.open(newline="") as f:
            header = next(_csv.reader(f, delimiter=delimiter), None)
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: not a text file (byte {err.object[err.start]:#04x} at offset {err.start} "
            "is not UTF-8); expected a CSV log (a rosbag2 is read as .db3, .mcap or its folder)"
        ) from None
    if not header:
        raise ValueError(f"{path}: empty file; expected a header row of column names")
    names = [h.strip() for h in header]
    while names and names[-1] == "":  # a trailing delimiter
        names.pop()
    try:
        data = np.genfromtxt(
            path, delimiter=delimiter, skip_header=1, dtype=np.float64,
            usecols=range(len(names)), ndmin=2,
        )  # fmt: skip
    except ValueError as err:  # rows with another number of cells
        detail = " ".join(str(err).split())[:300]
        raise ValueError(
            f"{path}: rows do not match the header's {len(names)} columns ({detail})"
        ) from None
    return names, data


def _columns(spec, names: list[str], key: str, base: int, where: str, path: Path) -> list[int]:
    """Column indices of one signal: a pattern with ``{i}`` (all consecutive joints found) or
    a list of names; ``ValueError`` naming what is missing."""
    if isinstance(spec, str):
        if "{i}" not in spec:
            raise ValueError(f"{where}: {key} = {spec!r} needs '{{i}}' for the joint index")
        cols, i = [], base
        while spec.format(i=i) in names:
            cols.append(names.index(spec.format(i=i)))
            i += 1
        if not cols:
            similar = [n for n in names if re.sub(r"\d+", "", n) == spec.replace("{i}", "")]
            raise ValueError(
                f"{path}: no column {spec.format(i=base)!r} for {key} (pattern {spec!r}); "
                f"columns like it: {similar[:8]}; the file's first columns: {names[:12]}"
            )
        return cols
    if isinstance(spec, list) and spec and all(isinstance(s, str) for s in spec):
        missing = [s for s in spec if s not in names]
        if missing:
            raise ValueError(
                f"{path}: column(s) {missing} for {key} are missing; the file has {names[:20]}"
                + (" ..." if len(names) > 20 else "")
            )
        return [names.index(s) for s in spec]
    raise ValueError(f"{where}: {key} must be a column pattern with {{i}} or a list of names")


def read_csv(
    path,
    mapping=None,
    *,
    preset: str | None = None,
    joints=None,
    nan: str = "refuse",
) -> JointLog:
    """Read a CSV log into a :class:`JointLog` (columns in the file's joint order).

    Args:
      path: the CSV file (a header row of column names, then one row per sample).
      mapping: a dict or a TOML file (see the module doc), or None with ``preset``.
      preset: ``"franka"`` or ``"kuka_fri"`` (:data:`PRESETS`); keys in ``mapping`` win.
      joints: names for columns that carry none (a preset's, e.g. a robot's ``joint_names``),
        in column order; default: the mapping's ``joints``, else unnamed (``#0..``, which
        ``match_joints`` refuses). A mapping that names its joints is authoritative:
        ``joints=`` must then be the same list, or nothing.
      nan: ``"refuse"`` or ``"skip"`` rows with NaN/empty cells (see
        :func:`momobs_jax.logs.make_log`).

    Raises:
      FileNotFoundError: no such file. ValueError: a folder, a missing column (named, with
      the file's columns beside it), signals with different numbers of joints, ``joints=``
      other than the mapping's ``joints``, NaN rows, time going backwards.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(
            f"{path} is a folder; expected a CSV file (or a rosbag2: a folder with "
            "metadata.yaml, a .db3 or a .mcap)"
        )
    if not path.is_file():
        raise FileNotFoundError(f"no CSV log at '{path}'")
    mapping, where = _mapping(mapping, preset)
    delimiter = mapping.get("delimiter", ",")
    names, data = _read_table(path, delimiter)
    if data.size == 0:
        raise ValueError(f"{path}: no data rows below the header")
    lookup = names  # where the signals' columns are looked up
    if "_franka" in mapping:
        mapping, lookup = _franka_layout(mapping, names, path)
    base = int(mapping.get("index_base", 0))
    tcols = mapping["time"] if isinstance(mapping["time"], list) else [mapping["time"]]
    missing = [c for c in tcols if c not in names]
    if missing:
        raise ValueError(f"{path}: time column(s) {missing} are missing; the file has {names[:12]}")
    scale = mapping.get("time_scale", 1.0)
    scales = scale if isinstance(scale, list) else [scale] * len(tcols)
    if len(scales) != len(tcols):
        raise ValueError(f"{where}: time_scale needs one number per time column ({len(tcols)})")
    t = sum(data[:, names.index(c)] * float(s) for c, s in zip(tcols, scales, strict=True))
    signals: dict[str, np.ndarray | None] = {}
    for key in ("q", "qd", "tau", "tau_ext_ref"):
        spec = mapping.get(key)
        if spec is None:
            signals[key] = None
            continue
        try:
            cols = _columns(spec, lookup, key, base, where, path)
        except ValueError:
            if key in _OPTIONAL_SIGNALS and preset_optional(mapping, key):
                signals[key] = None
                continue
            raise
        signals[key] = data[:, cols]
    counts = {k: v.shape[1] for k, v in signals.items() if v is not None}
    if len(set(counts.values())) != 1:
        raise ValueError(f"{path}: signals have different numbers of joint columns: {counts}")
    n = counts["q"]
    names_j = mapping.get("joints")
    if joints is not None:
        if names_j is not None and list(map(str, joints)) != list(names_j):
            raise ValueError(
                f"{path}: joints={list(joints)} conflicts with {where}'s joints = {names_j}; "
                "the mapping names the columns (the robot's joints are matched to them by "
                "name): leave joints= out, or drop joints from the mapping"
            )
        names_j = list(joints)
    if names_j is not None and len(names_j) != n:
        src = "joints=" if joints is not None else f"{where}'s joints"
        raise ValueError(f"{path}: {src} names {len(names_j)} joints but the log has {n} columns")
    for key, scale in (("q", "q_scale"), ("qd", "qd_scale")):
        x = signals[key]
        if x is not None and scale in mapping:
            signals[key] = x * float(mapping[scale])
    if signals["tau_ext_ref"] is not None:
        signals["tau_ext_ref"] = signals["tau_ext_ref"] * float(
            mapping.get("tau_ext_ref_sign", 1.0)
        )
    return make_log(
        t, signals["q"], signals["qd"], signals["tau"], signals["tau_ext_ref"], names_j,
        f"{path}" + (f" (preset {preset})" if preset else ""), nan=nan,
    )  # fmt: skip


def preset_optional(mapping: dict, key: str) -> bool:
    """A preset's optional signal (velocities, the log's own estimate) may be absent."""
    return any(mapping.get(key) == p.get(key) for p in (*PRESETS.values(), FRANKA_0_9_0))


def _franka_layout(mapping: dict, names: list[str], path: Path) -> tuple[dict, list[str]]:
    """The ``franka`` preset for the header's libfranka release: the mapping (keys the user
    gave beside the preset kept) and the column names to look the signals up in (the
    state's, for <= 0.9.0, whose command repeats the state's ``q_d[i]``, ``dq_d[i]``)."""
    mapping = dict(mapping)
    given = {k: mapping[k] for k in mapping.pop("_franka")}
    current = PRESETS["franka"]
    if current["time"] in names and current["q"].format(i=0) in names:
        return mapping, names
    if FRANKA_0_9_0["time"] in names and _FRANKA_SEPARATOR in names:
        cut = names.index(_FRANKA_SEPARATOR)
        return {**mapping, **FRANKA_0_9_0, **given}, names[:cut]
    raise ValueError(
        f"{path}: not a libfranka logToCSV header; expected 'time,success_rate,state.q[0],...' "
        f"(libfranka >= 0.9.1) or 'duration, success rate, q[0], ..., sent commands, ...' "
        f"(<= 0.9.0); the file's first columns: {names[:6]}"
    )


def write_csv(log: JointLog, path, preset: str = "franka") -> Path:
    """Write ``log`` in a preset's layout (for tests, and to hand a log to other tools).

    Time is written with the preset's scale (milliseconds for ``franka``; seconds and
    nanoseconds for ``kuka_fri``); missing optional signals are left out."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    p = PRESETS[preset]
    path = Path(path)
    cols: list[str] = []
    blocks: list[np.ndarray] = []
    if isinstance(p["time"], list):  # seconds + nanoseconds
        sec = np.floor(log.t)
        cols += p["time"]
        blocks += [sec[:, None], np.round((log.t - sec) * 1e9)[:, None]]
    else:
        cols.append(p["time"])
        blocks.append((log.t / p["time_scale"])[:, None])
    for key in ("q", "qd", "tau", "tau_ext_ref"):
        x = getattr(log, key)
        if key not in p or x is None:
            continue
        cols += [p[key].format(i=i + p["index_base"]) for i in range(log.n)]
        blocks.append(x)
    table = np.concatenate(blocks, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write(
        path,
        lambda f: np.savetxt(f, table, delimiter=",", header=",".join(cols), comments="",
                             fmt="%.17g"),
    )  # fmt: skip
