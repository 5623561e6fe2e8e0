"""Monte Carlo studies: gain sets x noise seeds x scenarios x model perturbations.

A study is described by a config (TOML, see ``momobs_jax/studies/*.toml``), checked
completely before any compute (:func:`check_study_config`). :func:`run_study` evaluates it
in chunks of seeds (memory stays bounded whatever the study's size), each chunk one
``jit(vmap)`` over seeds, sharded over every local JAX device along the seed axis
(``jax.sharding``), and writes every finished chunk to disk at once (atomically). A study
killed half-way and started again with the same config and folder resumes: finished
chunks are not recomputed, and the results are identical to an uninterrupted run (every
seed's PRNG key is ``fold_in(key(seed), seed_index)``, whatever the chunking).

Results are a labelled array ``values[gain_set, seed, scenario, perturbation, joint,
metric]`` (``results.npz``, with its coordinates) plus ``manifest.json`` (config, versions,
dimensions, coordinates) and ``summary.json`` (means and quantiles over seeds).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import platform
import time
import warnings
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax import metrics
from momobs_jax._checks import check_number, show
from momobs_jax._toml import read_toml
from momobs_jax.observers.gains import FirstOrderGains, SOSMGains, SOSMLGains, check_gains
from momobs_jax.observers.implicit import DISCRETIZATIONS
from momobs_jax.observers.rollout import observe
from momobs_jax.robots.bundled import point_mass
from momobs_jax.robots.load import load_robot
from momobs_jax.robots.perturb import perturb_inertia
from momobs_jax.sim import scenarios as _scenarios
from momobs_jax.sim.simulate import Noise, default_controller, simulate
from momobs_jax.theory.stability import warn_unstable

FORMAT = "momobs-study/1"
DIMS = ("gain_set", "seed", "scenario", "perturbation", "joint", "metric")

#: [study] key -> (default, check_number's range); None: checked apart
_STUDY = {
    "robot": ("arm7", None),
    "mass": (1.0, {"low": 0, "low_open": True}),
    "duration": (1.6, {"low": 0, "low_open": True}),
    "seeds": (64, {"low": 1, "integer": True}),
    "seed": (0, {"low": 0, "integer": True}),
    "chunk": (32, {"low": 1, "integer": True}),
    "noise_power": (50e-9, {"low": 0}),
    "settle": (0.2, {"low": 0, "low_open": True}),
    "thresholds": ([3.0], {"low": 0, "low_open": True}),
    "band": (0.5, {"low": 0, "low_open": True}),
    "max_lag": (100, {"low": 1, "integer": True}),
    "track_after": (0.3, {"low": 0}),
    "onset_level": (0.1, {"low": 0, "low_open": True}),
    "perturbations": ([0.0], {"low": 0, "high": 0.5, "high_open": True}),
}
_JOINTS = {"point_mass": 1, "arm7": 7}  # joint count of each study robot, known before loading
#: scenario key -> check_number's range ("time": within [0, duration); "joint": an index)
_SCENARIO_KEYS = {
    "amplitude": {}, "peak": {}, "freq": {"low": 0, "low_open": True},
    "width": {"low": 0, "low_open": True}, "duration": {"low": 0, "low_open": True},
    "noise_power": {"low": 0}, "t0": "time", "contact_t0": "time", "joint": "joint",
}  # fmt: skip
_GAIN_TYPES = {
    frozenset({"K"}): FirstOrderGains,
    frozenset({"S", "T"}): SOSMGains,
    frozenset({"S1", "T1", "S2", "T2"}): SOSMLGains,
}
_KINDS = {"FO": FirstOrderGains, "SOSM": SOSMGains, "SOSML": SOSMLGains}


class StudyConfigError(ValueError):
    """A study config that cannot run; the message says what to fix."""


class StudyWarning(UserWarning):
    """Something in a study folder was set aside (a bad chunk); the message names it."""


class StudyResult(NamedTuple):
    """A finished study: ``values`` with dimensions :data:`DIMS` and their coordinates."""

    values: np.ndarray
    coords: dict
    manifest: dict

    def sel(self, **where) -> np.ndarray:
        """Values at named coordinates, e.g. ``sel(gain_set="FO25", metric="rmse")``."""
        unknown = sorted(set(where) - set(DIMS))
        if unknown:
            raise KeyError(f"sel: no dimension {unknown}; the dimensions are {list(DIMS)}")
        index = []
        for dim in DIMS:
            if dim in where:
                labels = list(self.coords[dim])
                if where[dim] not in labels:
                    raise KeyError(f"{dim} has no '{where[dim]}'; it has {labels}")
                index.append(labels.index(where[dim]))
            else:
                index.append(slice(None))
        return self.values[tuple(index)]


# --- configuration ----------------------------------------------------------------------
def load_study_config(path) -> dict:
    """Read and check a study config file (:func:`check_study_config`); gain files named
    in it are read relative to the config's folder."""
    raw = read_toml(path, "study config", "see momobs_jax/studies/*.toml", StudyConfigError)
    return check_study_config(raw, str(path), base=Path(path).parent)


def _number(where, value, **limits):
    return check_number(where, value, error=StudyConfigError, **limits)


def check_study_config(raw: dict, where: str = "study config", base=None) -> dict:
    """Validate a study config (as parsed TOML) and fill in defaults; raises
    :class:`StudyConfigError` naming the key and the fix. Every value is checked here
    (types, finiteness, ranges, times within the duration, gains per joint, gain files),
    so that a study that starts runs to the end with defined metrics.

    Args:
      raw: the parsed config.
      where: its name in messages (the file path).
      base: the folder that gain-file paths are relative to (default: the working folder).
    """
    allowed = {"study", "scenarios", "gains", "random_gains"}
    for section in raw:
        if section not in allowed:
            raise StudyConfigError(
                f"{where}: unknown section [{section}]; allowed: {sorted(allowed)}"
            )
    given = raw.get("study", {})
    if not isinstance(given, dict):
        raise StudyConfigError(f"{where}: [study] must be a table")
    study = {k: d for k, (d, _) in _STUDY.items()}
    for key, value in given.items():
        if key not in _STUDY:
            raise StudyConfigError(
                f"{where}: unknown key '{key}' in [study]; allowed: {sorted(_STUDY)}"
            )
        study[key] = value
    if study["robot"] not in _JOINTS:
        raise StudyConfigError(
            f"{where}: [study] robot must be 'arm7' or 'point_mass', got {study['robot']!r}"
        )
    for key, (_, limits) in _STUDY.items():
        if key == "robot":
            continue
        if key in ("thresholds", "perturbations"):
            values = study[key]
            if not isinstance(values, list) or not values:
                raise StudyConfigError(
                    f"{where}: [study] {key} must be a non-empty list of numbers (an axis), "
                    f"got {values!r}"
                )
            for i, x in enumerate(values):
                _number(f"{where}: [study] {key}[{i}]", x, **limits)
            if len(set(values)) != len(values):
                raise StudyConfigError(f"{where}: [study] {key} has repeated values {values}")
            study[key] = [float(x) for x in values]
        else:
            study[key] = _number(f"{where}: [study] {key}", study[key], **limits)
    duration = study["duration"]
    for key in ("settle", "track_after"):
        if study[key] >= duration:
            raise StudyConfigError(
                f"{where}: [study] {key} = {study[key]:g} s must be shorter than duration = "
                f"{duration:g} s (no samples would count)"
            )
    scenarios = raw.get("scenarios", [])
    if not isinstance(scenarios, list) or not scenarios:
        raise StudyConfigError(f'{where}: no [[scenarios]]; add at least one, e.g. type = "free"')
    scenarios = [_check_scenario(i, sc, study, where) for i, sc in enumerate(scenarios)]
    names = [sc["name"] for sc in scenarios]
    for name in names:
        if names.count(name) > 1:
            raise StudyConfigError(f"{where}: two scenarios are named '{name}'")
    n = _JOINTS[study["robot"]]
    gains_section = raw.get("gains", {})
    if not isinstance(gains_section, dict):
        raise StudyConfigError(f"{where}: [gains] must hold tables [gains.NAME]")
    gains, sources, forms = {}, {}, {}
    for name, table in gains_section.items():
        if isinstance(table, str):
            table = {"file": table}
        given = isinstance(table, dict) and "discretization" in table
        table, form = _discretization(name, table, where)
        if isinstance(table, dict) and "file" in table:
            gains[name], sources[name], tuned_form = _gain_from_file(name, table, n, where, base)
            form = form if given else tuned_form  # as tuned, unless the table says otherwise
        else:
            gains[name] = _gain_from_table(name, table, n, where)
        if form != "explicit":
            if isinstance(gains[name], FirstOrderGains):
                raise StudyConfigError(
                    f"{where}: [gains.{name}] discretization = {form!r} applies to the SOSM and "
                    "SOSML only; the first-order observer has one form: remove the key"
                )
            forms[name] = form
    gains.update(_random_gains(raw.get("random_gains"), where))
    if not gains:
        raise StudyConfigError(f"{where}: no gain sets; add e.g. [gains.FO25] with K = 25.0")
    return {
        "study": study, "scenarios": scenarios, "gains": gains, "gain_files": sources,
        "discretization": forms,
    }  # fmt: skip


def _discretization(name, table, where):
    """``[gains.NAME] discretization = "implicit"``: the table without the key, and the form
    (``"explicit"`` when absent)."""
    if not isinstance(table, dict) or "discretization" not in table:
        return table, "explicit"
    table = dict(table)
    form = table.pop("discretization")
    if form not in DISCRETIZATIONS:
        raise StudyConfigError(
            f"{where}: [gains.{name}] discretization must be one of {list(DISCRETIZATIONS)}, "
            f"got {form!r}"
        )
    return table, form


def discretization_of(cfg: dict, name: str) -> str:
    """The discretisation a gain set of ``cfg`` runs with (``"explicit"`` by default)."""
    return cfg.get("discretization", {}).get(name, "explicit")


def _check_scenario(i: int, sc, study: dict, where: str) -> dict:
    if not isinstance(sc, dict):
        raise StudyConfigError(f"{where}: scenario #{i} must be a table [[scenarios]]")
    sc = dict(sc)
    kind = sc.get("type")
    if kind not in _scenarios.TYPES:
        raise StudyConfigError(
            f"{where}: scenario #{i} type {kind!r} is not one of {sorted(_scenarios.TYPES)}"
        )
    extra = set(sc) - _scenarios.TYPES[kind] - _scenarios.COMMON
    if extra:
        raise StudyConfigError(
            f"{where}: scenario #{i} ({kind}) has unknown key(s) {sorted(extra)}; allowed: "
            f"{sorted(_scenarios.TYPES[kind] | _scenarios.COMMON)}"
        )
    if "contact" in kind and study["robot"] != "arm7":
        raise StudyConfigError(
            f"{where}: scenario '{sc.get('name')}' ({kind}) needs robot = 'arm7'"
        )
    sc.setdefault("name", f"{kind}{i}")
    if not isinstance(sc["name"], str) or not sc["name"]:
        raise StudyConfigError(f"{where}: scenario #{i} name must be a non-empty string")
    label = f"{where}: scenario '{sc['name']}'"
    duration = study["duration"]
    for key, limits in _SCENARIO_KEYS.items():
        if key not in sc:
            continue
        if limits == "time":
            limits = {"low": 0, "high": duration, "high_open": True}
        elif limits == "joint":
            limits = {"low": 0, "high": _JOINTS[study["robot"]] - 1, "integer": True}
        _number(f"{label} {key}", sc[key], **limits)
    if kind in ("impact", "impact_contact") and sc.get("duration", 0.02) >= duration:
        raise StudyConfigError(f"{label} duration must be shorter than the study's {duration:g} s")
    if "direction" in sc:
        d = sc["direction"]
        if not (isinstance(d, list) and len(d) == 3):
            raise StudyConfigError(f"{label} direction must be a list of 3 numbers, got {d!r}")
        for j, x in enumerate(d):
            _number(f"{label} direction[{j}]", x)
        if not any(d):
            raise StudyConfigError(f"{label} direction must not be [0, 0, 0]")
    if "body" in sc and not isinstance(sc["body"], str):
        raise StudyConfigError(f"{label} body must be a body name (string), got {sc['body']!r}")
    if kind != "free":  # the tracking window after the first event must hold samples
        first = min(sc.get(k, d) for k, d in (("t0", _EVENT_T0[kind]), ("contact_t0", 1e9)))
        if first + study["track_after"] >= duration:
            raise StudyConfigError(
                f"{label}: the event at {first:g} s + track_after = {study['track_after']:g} s "
                f"leaves no tracking window before duration = {duration:g} s"
            )
    return sc


#: each scenario type's default first-event time (as _scenarios.build uses them)
_EVENT_T0 = {"joint_sine": 0.0, "joint_bump": 0.3, "impact": 0.45, "contact": 0.7,
             "impact_contact": 0.45}  # fmt: skip


def _gain_values(label: str, kind, values: dict, n: int) -> object:
    """A gain set from ``{field: number or per-joint list}``: finite, > 0, scalar or n."""
    out = {}
    for key in kind._fields:
        value = values[key]
        vals = value if isinstance(value, list) else [value]
        if isinstance(value, list) and len(value) not in (1, n):
            raise StudyConfigError(
                f"{label} {key} has {len(value)} entries but the robot has {n} joints; give one "
                "per joint or a scalar"
            )
        if not vals:
            raise StudyConfigError(f"{label} {key} is an empty list")
        for x in vals:
            check_number(f"{label} {key}", x, low=0, low_open=True, error=StudyConfigError)
        out[key] = np.asarray(value, dtype=float)
    return kind(**out)


def _gain_from_table(name, table, n, where):
    if not isinstance(table, dict):
        raise StudyConfigError(f"{where}: [gains.{name}] must be a table of gains")
    kind = _GAIN_TYPES.get(frozenset(table))
    if kind is None:
        raise StudyConfigError(
            f"{where}: [gains.{name}] has keys {sorted(table)}; give K (first order), S and T "
            '(SOSM), S1, T1, S2, T2 (SOSML), or file = "gains.json" (from momobs tune)'
        )
    for key, value in table.items():
        vals = value if isinstance(value, list) else [value]
        if not vals or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               for v in vals):  # fmt: skip
            raise StudyConfigError(
                f"{where}: [gains.{name}] {key} must be a number > 0 or a list of them"
            )
    return _gain_values(f"{where}: [gains.{name}]", kind, table, n)


def _gain_from_file(name, table, n, where, base):
    """``[gains.NAME] file = "gains.json"`` (and ``observer = "SOSML"``): the gains that
    ``momobs tune`` wrote; returns the gain set, the file's path and the discretisation it
    was tuned for."""
    label = f"{where}: [gains.{name}]"
    extra = set(table) - {"file", "observer"}
    if extra:
        raise StudyConfigError(
            f"{label} has key(s) {sorted(extra)}; next to file = give only observer = ..."
        )
    if not isinstance(table["file"], str):
        raise StudyConfigError(f"{label} file must be a path (string), got {table['file']!r}")
    path = Path(table["file"])
    path = path if path.is_absolute() or base is None else Path(base) / path
    if not path.is_file():
        raise StudyConfigError(f"{label} file '{path}' does not exist; run momobs tune first")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StudyConfigError(
            f"{path}: not valid JSON ({err}); expected the gains.json of momobs tune"
        ) from None
    if not isinstance(data, dict) or data.get("observer") not in _KINDS:
        raise StudyConfigError(
            f"{path}: not a gains.json of momobs tune (no 'observer' of FO, SOSM or SOSML)"
        )
    observer = table.get("observer", data["observer"])
    if observer not in _KINDS:
        raise StudyConfigError(f"{label} observer must be FO, SOSM or SOSML, got {observer!r}")
    if observer == data["observer"]:
        values = data
    elif observer == "FO" and isinstance(data.get("first_order"), dict):
        values = {"K": data["first_order"].get("K_after")}
    else:
        held = [data["observer"]] + (["FO"] if "first_order" in data else [])
        raise StudyConfigError(f"{path}: holds {held} gains, not {observer}; set observer to one")
    if data.get("joints", n) != n:
        raise StudyConfigError(
            f"{path}: tuned for {data['joints']} joints, but the study's robot has {n}; tune "
            "for this robot"
        )
    kind = _KINDS[observer]
    missing = [k for k in kind._fields if not isinstance(values.get(k), (list, int, float))]
    if missing:
        raise StudyConfigError(f"{path}: {observer} gains {missing} are missing or not numbers")
    joints = {len(values[k]) for k in kind._fields if isinstance(values[k], list)}
    if joints - {1, n}:
        raise StudyConfigError(
            f"{path}: gains for {sorted(joints)} joints, but the study's robot has {n}; "
            "tune for this robot"
        )
    form = data.get("discretization", "explicit") if values is data else "explicit"
    if form not in DISCRETIZATIONS:
        raise StudyConfigError(f"{path}: discretization must be one of {list(DISCRETIZATIONS)}")
    return _gain_values(f"{path}: {observer}", kind, values, n), str(path), form


def _random_gains(spec, where) -> dict:
    """A random design: ``n`` gain sets of one kind, each gain log-uniform in its range."""
    if spec is None:
        return {}
    if not isinstance(spec, dict):
        raise StudyConfigError(f"{where}: [random_gains] must be a table")
    spec = dict(spec)
    kind_name, n, seed = spec.pop("kind", "SOSML"), spec.pop("n", 16), spec.pop("seed", 0)
    kind = _KINDS.get(kind_name)
    if kind is None:
        raise StudyConfigError(f"{where}: [random_gains] kind must be FO, SOSM or SOSML")
    _number(f"{where}: [random_gains] n", n, low=1, integer=True)
    _number(f"{where}: [random_gains] seed", seed, low=0, integer=True)
    if set(spec) != set(kind._fields):
        raise StudyConfigError(
            f"{where}: [random_gains] needs a [lo, hi] range for each of {kind._fields}"
        )
    for f in kind._fields:
        r = spec[f]
        if not (isinstance(r, list) and len(r) == 2):
            raise StudyConfigError(f"{where}: [random_gains] {f} must be [lo, hi], got {r!r}")
        lo = _number(f"{where}: [random_gains] {f}[0]", r[0], low=0, low_open=True)
        _number(f"{where}: [random_gains] {f}[1]", r[1], low=lo)
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(n):
        values = {}
        for f in kind._fields:
            lo, hi = spec[f]
            values[f] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        out[f"random{i:03d}"] = kind(**values)
    return out


def _jsonable_config(cfg: dict) -> dict:
    return {
        "study": cfg["study"],
        "scenarios": cfg["scenarios"],
        "gains": {
            k: {
                "type": type(g).__name__,
                **{f: np.asarray(v).tolist() for f, v in g._asdict().items()},
            }
            for k, g in cfg["gains"].items()
        },
        # the order of the gain sets is the gain_set axis: it is part of the study
        "gain_order": list(cfg["gains"]),
        # only the non-default forms, so that studies of explicit gains keep their identity
        **({"discretization": cfg["discretization"]} if cfg.get("discretization") else {}),
    }


def config_hash(cfg: dict) -> str:
    """The study's identity: every setting and gain value, and the gain sets' order."""
    text = json.dumps(_jsonable_config(cfg), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- evaluation ---------------------------------------------------------------------------
def metric_names(study: dict) -> list[str]:
    names = ["rmse", "peak_error", "noise_std", "noise_ptp", "quiet_max", "event_max", "lag",
             "convergence_time"]  # fmt: skip
    for th in study["thresholds"]:
        names += [f"delay@{th:g}", f"false_positive@{th:g}", f"first@{th:g}"]
    return names


def _run_metrics(est, truth, t, study, event_t0):
    """``(n, M)`` metrics of one run: ``est``, ``truth`` ``(T, n)``."""
    settle = study["settle"]
    settled = t > settle
    if np.isfinite(event_t0):
        quiet = settled & (t < event_t0)
        event = t >= event_t0
        track = t >= event_t0 + study["track_after"]
    else:
        quiet = event = track = settled
    # the true onset: when any joint's |tau_e| first exceeds onset_level
    onset = metrics.crossing_time(jnp.max(jnp.abs(truth), axis=1), t, study["onset_level"], settle)
    onset = jnp.where(jnp.isfinite(onset), onset, t[-1])

    def per_joint(e, tr):
        row = [
            metrics.rmse(e, tr, track),
            metrics.peak_error(e, tr, track),
            metrics.noise_std(e, quiet),
            metrics.noise_peak_to_peak(e, quiet),
            metrics.masked_max_abs(e, quiet),
            metrics.masked_max_abs(e, event),
            metrics.lag(e, tr, t[1] - t[0], study["max_lag"]),
            metrics.convergence_time_to(e, tr, t, onset, study["band"]),
        ]
        for th in study["thresholds"]:
            row += [
                metrics.detection_delay(e, t, th, onset),
                metrics.false_positive_rate(e, th, quiet),
            ]
            row += [jnp.nan]  # isolation, filled below
        return jnp.stack([jnp.asarray(x, est.dtype) for x in row])

    out = jax.vmap(per_joint, in_axes=(1, 1))(est, truth)  # (n, M)
    names = metric_names(study)
    for th in study["thresholds"]:
        first = metrics.first_joint(est, t, th, onset)
        col = names.index(f"first@{th:g}")
        out = out.at[:, col].set((jnp.arange(est.shape[1]) == first).astype(est.dtype))
    return out


def _stack_gains(gains: list, n: int):
    return jax.tree.map(
        lambda *xs: jnp.stack([jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)) for x in xs]),
        *gains,
    )


class _Plan(NamedTuple):
    robot: object
    observers: list  # per perturbation
    scenarios: list  # BuiltScenario
    gain_names: list
    groups: list  # (indices, stacked gains, discretization)
    t: np.ndarray


def _plan(cfg: dict) -> _Plan:
    study = cfg["study"]
    robot = load_robot("arm7") if study["robot"] == "arm7" else point_mass(study["mass"])
    observers = [
        robot if p == 0 else perturb_inertia(robot, jax.random.PRNGKey(1000 + i), p)
        for i, p in enumerate(study["perturbations"])
    ]
    built = [
        _scenarios.build(robot, sc, study["duration"], study["noise_power"])
        for sc in cfg["scenarios"]
    ]
    names = list(cfg["gains"])
    by_type: dict = {}
    for i, name in enumerate(names):
        key = (type(cfg["gains"][name]), discretization_of(cfg, name))
        by_type.setdefault(key, []).append(i)
    for sc, b in zip(cfg["scenarios"], built, strict=True):
        if b.wrench_body is not None:
            try:
                robot.body_id(b.wrench_body)
            except ValueError as err:
                raise StudyConfigError(f"scenario '{sc['name']}' body: {err}") from None
    groups = [
        (idx, _stack_gains([cfg["gains"][names[i]] for i in idx], robot.nv), form)
        for (_, form), idx in by_type.items()
    ]
    t = np.arange(int(round(study["duration"] / robot.dt))) * robot.dt
    return _Plan(robot, observers, built, names, groups, t)


def simulate_seed(scenario, observer, controller, key):
    """One noise seed of a scenario: the simulated run and the observer's float32 inputs."""
    traj = simulate(
        scenario.plant, scenario.reference, scenario.disturbance, key,
        controller=controller, noise=Noise(velocity_power=scenario.noise_power),
        wrench_body=scenario.wrench_body,
    )  # fmt: skip
    inputs = observer.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
    return traj, jax.tree.map(lambda x: x.astype(jnp.float32), inputs)


def _chunk_function(plan: _Plan, study: dict, scenario, observer):
    """``f(keys (C, 2)) -> (G, C, n, M)`` for one scenario and one observer model."""
    controller = default_controller(scenario.plant)
    dt = plan.robot.dt
    t = jnp.asarray(plan.t)
    order = np.argsort(np.concatenate([idx for idx, _, _ in plan.groups]))

    def one_seed(key):
        traj, inputs = simulate_seed(scenario, observer, controller, key)
        truth = traj.tau_ext.astype(jnp.float32)
        rows = []
        for _, stacked, form in plan.groups:
            run = lambda g, f=form: observe(g, inputs, dt, discretization=f).tau_ext  # noqa: E731
            est = jax.vmap(run)(stacked)
            rows.append(
                jax.vmap(lambda e: _run_metrics(e, truth, t, study, scenario.event_t0))(est)
            )
        return jnp.concatenate(rows)[order]  # (G, n, M) in the config's gain order

    return jax.jit(jax.vmap(one_seed, out_axes=1))


def seed_keys(study: dict, start: int, stop: int):
    base = jax.random.PRNGKey(study["seed"])
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, stop))


def _shard(keys, devices):
    if len(devices) <= 1 or keys.shape[0] % len(devices):
        return keys
    mesh = jax.sharding.Mesh(np.asarray(devices), ("seed",))
    return jax.device_put(
        keys, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    )


def _versions() -> dict:
    import momobs_jax

    return {
        "momobs_jax": momobs_jax.__version__,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "devices": [str(d) for d in jax.devices()],
    }


def _unique_tmp(path: Path) -> Path:
    """A temporary name next to ``path``, private to this process (several may write)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _write_json(path: Path, data) -> None:
    tmp = _unique_tmp(path)
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _read_manifest(path: Path) -> dict:
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StudyConfigError(
            f"{path} is corrupt ({err}); restore it, or move the folder away and start anew"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise StudyConfigError(f"{path} is not a {FORMAT} study manifest; choose another --out")
    return manifest


def _writable(out: Path, err: OSError) -> StudyConfigError:
    return StudyConfigError(
        f"cannot write to --out {out} ({err.strerror or err}); choose a writable folder"
    )


def _prepare_out(out: Path, manifest: dict) -> None:
    """Check that ``out`` is empty, or holds this very study (resume); never deletes.
    Several processes may start on one new folder: the manifest is created atomically
    (a hard link, which fails if it exists), and the losers compare with it."""
    if out.exists() and not out.is_dir():
        raise StudyConfigError(f"--out {out} is a file, not a folder; choose a folder path")
    path = out / "manifest.json"
    if not path.is_file():
        if out.exists() and any(not p.name.endswith(".tmp") for p in out.iterdir()):
            raise StudyConfigError(
                f"{out} is not empty and holds no study manifest; choose an empty or new --out "
                "folder"
            )
        try:
            out.mkdir(parents=True, exist_ok=True)
            tmp = _unique_tmp(path)
            tmp.write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
            try:
                os.link(tmp, path)
            except FileExistsError:
                pass  # another process made it first: compared below
            finally:
                tmp.unlink()
        except OSError as err:
            raise _writable(out, err) from None
    old = _read_manifest(path)
    if old.get("config_hash") != manifest["config_hash"]:
        hint = ""
        there, here = old.get("coords", {}).get("gain_set", []), manifest["coords"]["gain_set"]
        if sorted(there) == sorted(here) and there != here:
            hint = (
                f" (the gain sets are in another order: {there} there, {here} here; the order "
                "is the gain_set axis)"
            )
        raise StudyConfigError(
            f"{out} holds another study's results (config {old.get('config_hash')}, this one "
            f"{manifest['config_hash']}){hint}; choose another --out folder (nothing was touched)"
        )
    if not os.access(out, os.W_OK):
        raise _writable(out, PermissionError(13, "Permission denied"))


# --- chunks: each carries its identity and a checksum, and is claimed before it is computed
def _checksum(values: np.ndarray, seeds: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(values).tobytes())
    h.update(np.ascontiguousarray(seeds, dtype=np.int64).tobytes())
    return h.hexdigest()


def _write_chunk(path: Path, values, seeds, c: int, study_hash: str) -> None:
    tmp = _unique_tmp(path)
    with open(tmp, "wb") as f:  # a file object: np.savez must not append ".npz"
        np.savez(f, values=values, seeds=seeds, chunk=c, study=study_hash,
                 sha256=_checksum(values, seeds))  # fmt: skip
    os.replace(tmp, path)


def _read_chunk(path: Path, c: int, seeds: np.ndarray, shape: tuple, study_hash: str):
    """The chunk's values, or ``(None, why)`` if the file is not this study's chunk ``c``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            got = {k: z[k] for k in ("values", "seeds", "chunk", "study", "sha256")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        return None, f"unreadable ({type(err).__name__}: {err})"
    if str(got["study"]) != study_hash:
        return None, f"belongs to another study ({got['study']}, this one {study_hash})"
    if int(got["chunk"]) != c or not np.array_equal(got["seeds"], seeds):
        return None, f"holds chunk {int(got['chunk'])} (seeds {show(got['seeds'])}), not {c}"
    if got["values"].shape != shape:
        return None, f"has values of shape {got['values'].shape}, expected {shape}"
    if str(got["sha256"]) != _checksum(got["values"], got["seeds"]):
        return None, "fails its checksum (the values were altered)"
    return got["values"], None


def set_aside(path: Path, why: str, then: str = "recomputing it", category=None) -> Path | None:
    """Rename a bad file to ``NAME.bad`` (``.bad1``, ... if taken; never delete it) and warn,
    naming it and why. Safe against another process doing the same (a hard link claims the
    new name; None if the file is already gone)."""
    k = 0
    while True:
        bad = path.with_name(f"{path.name}.bad{k or ''}")
        try:
            os.link(path, bad)
            break
        except FileExistsError:
            k += 1
        except FileNotFoundError:
            return None  # another process set it aside first
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    warnings.warn(f"{path}: {why}; set aside as {bad.name}, {then}", category or StudyWarning,
                  stacklevel=3)  # fmt: skip
    return bad


def _claim(lock: Path):
    """An exclusive claim on a chunk: an ``flock`` on its lock file, released by the
    kernel if this process dies (so no lock is ever stale). None if another holds it."""
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()} {platform.node()}\n".encode())
    return fd


def _release(lock: Path, fd) -> None:
    with contextlib.suppress(FileNotFoundError):
        lock.unlink()
    os.close(fd)


def run_study(
    cfg: dict,
    out,
    *,
    progress: bool = True,
    devices=None,
    stop_after: int | None = None,
    poll: float = 0.5,
    on_chunk=None,
) -> StudyResult:
    """Run (or resume) a checked study config into folder ``out``.

    Every chunk file carries the study's hash, its index, its seeds and a checksum; on
    resume each is verified, and one that fails (truncated, altered, empty, another
    chunk's or another study's) is named in a :class:`StudyWarning`, renamed
    ``*.npz.bad`` and recomputed. Several processes may run on one folder at once: each
    claims a chunk (an ``flock``) before computing it, so they share the work, and each
    waits for the others' chunks before assembling the results.

    Args:
      cfg: from :func:`load_study_config` / :func:`check_study_config`.
      out: the output folder: new or empty, or holding this same study (it resumes).
      progress: a progress bar over chunks.
      devices: JAX devices to shard seeds over (default: all local devices).
      stop_after: stop after computing this many chunks (for tests of resumption).
      poll: seconds between looks at chunks that another process is computing.
      on_chunk: called as ``on_chunk(index, how)`` for every chunk, ``how`` being
        ``"computed"`` (by this process) or ``"found"`` (on disk, verified).

    Returns:
      the :class:`StudyResult` (also in ``out/results.npz``), or None if stopped early.
    """
    from tqdm.auto import tqdm

    out = Path(out)
    study = cfg["study"]
    devices = list(jax.local_devices() if devices is None else devices)
    chunk = study["chunk"]
    if len(devices) > 1 and chunk % len(devices):
        raise StudyConfigError(
            f"[study] chunk = {chunk} must be a multiple of the {len(devices)} devices"
        )
    n_chunks = -(-study["seeds"] // chunk)
    plan = _plan(cfg)
    for name in plan.gain_names:  # eager checks before anything is traced
        check_gains(cfg["gains"][name], plan.robot.nv)
        if discretization_of(cfg, name) == "explicit":
            warn_unstable(cfg["gains"][name], plan.robot.dt)
    coords = {
        "gain_set": plan.gain_names,
        "seed": list(range(study["seeds"])),
        "scenario": [s.name for s in plan.scenarios],
        "perturbation": [float(p) for p in study["perturbations"]],
        "joint": list(plan.robot.joint_names),
        "metric": metric_names(study),
    }
    study_hash = config_hash(cfg)
    manifest = {
        "format": FORMAT,
        "config_hash": study_hash,
        "config": _jsonable_config(cfg),
        "gain_files": cfg.get("gain_files", {}),
        "dims": list(DIMS),
        "coords": coords,
        "chunks": n_chunks,
        "versions": _versions(),
    }
    _prepare_out(out, manifest)
    (out / "chunks").mkdir(exist_ok=True)
    G, S, P = len(plan.gain_names), len(plan.scenarios), len(plan.observers)
    n, M = plan.robot.nv, len(coords["metric"])

    def expected(c):
        lo, hi = c * chunk, min((c + 1) * chunk, study["seeds"])
        return lo, hi, np.arange(lo, hi), (G, hi - lo, S, P, n, M)

    def finished(c):
        path = out / "chunks" / f"chunk_{c:05d}.npz"
        if not path.is_file():
            return None
        _, _, seeds, shape = expected(c)
        values, why = _read_chunk(path, c, seeds, shape, study_hash)
        if why is not None:
            set_aside(path, why)
        return values

    parts, done = {}, 0
    bar = tqdm(total=n_chunks, desc="study", unit="chunk", disable=None if progress else True)
    pending = list(range(n_chunks))
    while pending:
        progressed = False
        for c in list(pending):
            values, how = finished(c), "found"
            if values is None:
                if stop_after is not None and done >= stop_after:
                    bar.close()
                    return None
                lock = out / "chunks" / f"chunk_{c:05d}.lock"
                fd = _claim(lock)
                if fd is None:
                    continue  # another process is computing it
                try:
                    values = finished(c)  # it may have finished it while we looked
                    if values is None:
                        values = _compute_chunk(plan, study, study_hash, devices, *expected(c))
                        path = out / "chunks" / f"chunk_{c:05d}.npz"
                        _write_chunk(path, values, expected(c)[2], c, study_hash)
                        done += 1
                        how = "computed"
                finally:
                    _release(lock, fd)
            if on_chunk is not None:
                on_chunk(c, how)
            parts[c] = values
            pending.remove(c)
            progressed = True
            bar.update(1)
        if pending and not progressed:
            time.sleep(poll)  # the rest are being computed by other processes
    bar.close()
    return _assemble(out, manifest, [parts[c] for c in range(n_chunks)])


#: compiled chunk functions by (study hash, scenario, perturbation, devices): a study run
#: again in one process (a resume, a test) does not compile again
_COMPILED: dict = {}


def _compute_chunk(plan, study, study_hash, devices, lo, hi, seeds, shape):
    del seeds, shape
    keys = seed_keys(study, lo, lo + study["chunk"])  # full chunks: one compile; extra dropped
    keys = _shard(keys, devices)
    per_scenario = []
    for s, scenario in enumerate(plan.scenarios):
        per_pert = []
        for p, observer in enumerate(plan.observers):
            key = (study_hash, s, p, tuple(devices))
            if key not in _COMPILED:
                while len(_COMPILED) >= 16:  # bounded: the oldest goes
                    _COMPILED.pop(next(iter(_COMPILED)))
                _COMPILED[key] = _chunk_function(plan, study, scenario, observer)
            per_pert.append(np.asarray(_COMPILED[key](keys))[:, : hi - lo])
        per_scenario.append(np.stack(per_pert, axis=2))  # (G, C, P, n, M)
    return np.stack(per_scenario, axis=2)  # (G, C, S, P, n, M)


def _assemble(out: Path, manifest: dict, parts: list) -> StudyResult:
    values = np.concatenate(parts, axis=1)
    path = out / "results.npz"
    tmp = _unique_tmp(path)
    with open(tmp, "wb") as f:
        np.savez(f, values=values, dims=np.array(DIMS), study=manifest["config_hash"])
    os.replace(tmp, path)
    result = StudyResult(values, manifest["coords"], manifest)
    _write_json(out / "summary.json", summarize(result))
    return result


def load_study(out) -> StudyResult:
    """A finished study from its folder; errors name the file and what to do."""
    out = Path(out)
    path = out / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"no study in {out} (no manifest.json); run momobs study first")
    manifest = _read_manifest(path)
    results = out / "results.npz"
    if not results.is_file():
        raise FileNotFoundError(
            f"{out} holds an unfinished study (no results.npz); run momobs study again to resume"
        )
    try:
        with np.load(results, allow_pickle=False) as z:
            values = z["values"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise StudyConfigError(
            f"{results} is unreadable ({err}); delete it and run momobs study again (the "
            "chunks are kept)"
        ) from None
    expected = tuple(len(manifest["coords"][d]) for d in DIMS)
    if values.shape != expected:
        raise StudyConfigError(
            f"{results} has shape {values.shape}, the manifest says {expected}; delete it and "
            "run momobs study again"
        )
    return StudyResult(values, manifest["coords"], manifest)


def summarize(result: StudyResult) -> dict:
    """Per gain set, scenario, perturbation, joint and metric: mean, std and 5/50/95 %
    quantiles over seeds (infinite values, e.g. missed detections, counted apart)."""
    v = result.values
    finite = np.isfinite(v)
    masked = np.where(finite, v, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: metric undefined
        stats = {
            "mean": np.nanmean(masked, axis=1),
            "std": np.nanstd(masked, axis=1),
            "q05": np.nanquantile(masked, 0.05, axis=1),
            "q50": np.nanquantile(masked, 0.5, axis=1),
            "q95": np.nanquantile(masked, 0.95, axis=1),
            "fraction_infinite": np.mean(np.isinf(v), axis=1),
        }
    c = result.coords
    out: dict = {}
    for gi, g in enumerate(c["gain_set"]):
        for si, s in enumerate(c["scenario"]):
            for pi, p in enumerate(c["perturbation"]):
                for mi, m in enumerate(c["metric"]):
                    key = f"{g}/{s}/perturbation={p:g}/{m}"
                    out[key] = {
                        k: [
                            None if not np.isfinite(x) else float(x) for x in arr[gi, si, pi, :, mi]
                        ]
                        for k, arr in stats.items()
                    }
    return {"dims": ["joint"], "joints": c["joint"], "seeds": len(c["seed"]), "stats": out}
