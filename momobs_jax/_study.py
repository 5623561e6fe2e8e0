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

import hashlib
import json
import os
import platform
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax import _scenarios, metrics
from momobs_jax._gains import FirstOrderGains, SOSMGains, SOSMLGains
from momobs_jax._load import load_robot
from momobs_jax._models import point_mass
from momobs_jax._observe import observe
from momobs_jax._perturb import perturb_inertia
from momobs_jax._simulate import Noise, default_controller, simulate
from momobs_jax._toml import read_toml

FORMAT = "momobs-study/1"
DIMS = ("gain_set", "seed", "scenario", "perturbation", "joint", "metric")

_STUDY_KEYS = {
    "robot": (str,), "mass": (int, float), "duration": (int, float), "seeds": (int,),
    "seed": (int,), "chunk": (int,), "noise_power": (int, float), "settle": (int, float),
    "thresholds": (list,), "band": (int, float), "max_lag": (int,), "track_after": (int, float),
    "onset_level": (int, float), "perturbations": (list,),
}  # fmt: skip
_DEFAULTS = {
    "robot": "arm7", "mass": 1.0, "duration": 1.6, "seeds": 64, "seed": 0, "chunk": 32,
    "noise_power": 50e-9, "settle": 0.2, "thresholds": [3.0], "band": 0.5, "max_lag": 100,
    "track_after": 0.3, "onset_level": 0.1, "perturbations": [0.0],
}  # fmt: skip
_GAIN_TYPES = {
    frozenset({"K"}): FirstOrderGains,
    frozenset({"S", "T"}): SOSMGains,
    frozenset({"S1", "T1", "S2", "T2"}): SOSMLGains,
}


class StudyConfigError(ValueError):
    """A study config that cannot run; the message says what to fix."""


class StudyResult(NamedTuple):
    """A finished study: ``values`` with dimensions :data:`DIMS` and their coordinates."""

    values: np.ndarray
    coords: dict
    manifest: dict

    def sel(self, **where) -> np.ndarray:
        """Values at named coordinates, e.g. ``sel(gain_set="FO25", metric="rmse")``."""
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
    """Read and check a study config file (:func:`check_study_config`)."""
    raw = read_toml(path, "study config", "see momobs_jax/studies/*.toml", StudyConfigError)
    return check_study_config(raw, str(path))


def check_study_config(raw: dict, where: str = "study config") -> dict:
    """Validate a study config (as parsed TOML) and fill in defaults; raises
    :class:`StudyConfigError` naming the key and the fix."""
    allowed = {"study", "scenarios", "gains", "random_gains"}
    for section in raw:
        if section not in allowed:
            raise StudyConfigError(
                f"{where}: unknown section [{section}]; allowed: {sorted(allowed)}"
            )
    study = dict(_DEFAULTS)
    for key, value in raw.get("study", {}).items():
        if key not in _STUDY_KEYS:
            raise StudyConfigError(
                f"{where}: unknown key '{key}' in [study]; allowed: {sorted(_STUDY_KEYS)}"
            )
        if not isinstance(value, _STUDY_KEYS[key]) or isinstance(value, bool):
            names = " or ".join(t.__name__ for t in _STUDY_KEYS[key])
            raise StudyConfigError(f"{where}: [study] {key} must be {names}, got {value!r}")
        study[key] = value
    if study["robot"] not in ("arm7", "point_mass"):
        raise StudyConfigError(
            f"{where}: [study] robot must be 'arm7' or 'point_mass', got {study['robot']!r}"
        )
    for key in ("seeds", "chunk", "max_lag"):
        if study[key] < 1:
            raise StudyConfigError(f"{where}: [study] {key} must be >= 1, got {study[key]}")
    for key in ("duration", "settle", "band"):
        if not study[key] > 0:
            raise StudyConfigError(f"{where}: [study] {key} must be > 0, got {study[key]}")
    for key in ("thresholds", "perturbations"):
        if not study[key]:
            raise StudyConfigError(
                f"{where}: [study] {key} is an empty axis; give at least one value"
            )
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in study[key]):
            raise StudyConfigError(f"{where}: [study] {key} must be a list of numbers")
    if not all(0 <= p < 0.5 for p in study["perturbations"]):
        raise StudyConfigError(
            f"{where}: [study] perturbations are relative inertia errors in [0, 0.5)"
        )
    scenarios = raw.get("scenarios", [])
    if not isinstance(scenarios, list) or not scenarios:
        raise StudyConfigError(f'{where}: no [[scenarios]]; add at least one, e.g. type = "free"')
    names = set()
    for i, sc in enumerate(scenarios):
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
        if sc["name"] in names:
            raise StudyConfigError(f"{where}: two scenarios are named '{sc['name']}'")
        names.add(sc["name"])
    gains = {
        name: _gain_from_table(name, table, where) for name, table in raw.get("gains", {}).items()
    }
    gains.update(_random_gains(raw.get("random_gains"), where))
    if not gains:
        raise StudyConfigError(f"{where}: no gain sets; add e.g. [gains.FO25] with K = 25.0")
    return {"study": study, "scenarios": scenarios, "gains": gains}


def _gain_from_table(name, table, where):
    if not isinstance(table, dict):
        raise StudyConfigError(f"{where}: [gains.{name}] must be a table of gains")
    kind = _GAIN_TYPES.get(frozenset(table))
    if kind is None:
        raise StudyConfigError(
            f"{where}: [gains.{name}] has keys {sorted(table)}; give K (first order), S and T "
            "(SOSM) or S1, T1, S2, T2 (SOSML)"
        )
    for key, value in table.items():
        vals = value if isinstance(value, list) else [value]
        if not vals or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in vals
        ):
            raise StudyConfigError(
                f"{where}: [gains.{name}] {key} must be a number > 0 or a list of them"
            )
    return kind(**{k: np.asarray(table[k], dtype=float) for k in kind._fields})


def _random_gains(spec, where) -> dict:
    """A random design: ``n`` gain sets of one kind, each gain log-uniform in its range."""
    if spec is None:
        return {}
    spec = dict(spec)
    kind_name, n, seed = spec.pop("kind", "SOSML"), spec.pop("n", 16), spec.pop("seed", 0)
    kind = {"FO": FirstOrderGains, "SOSM": SOSMGains, "SOSML": SOSMLGains}.get(kind_name)
    if kind is None:
        raise StudyConfigError(f"{where}: [random_gains] kind must be FO, SOSM or SOSML")
    if set(spec) != set(kind._fields):
        raise StudyConfigError(
            f"{where}: [random_gains] needs a [lo, hi] range for each of {kind._fields}"
        )
    rng = np.random.default_rng(seed)
    out = {}
    for i in range(n):
        values = {}
        for f in kind._fields:
            lo, hi = spec[f]
            if not 0 < lo <= hi:
                raise StudyConfigError(
                    f"{where}: [random_gains] {f} range must satisfy 0 < lo <= hi"
                )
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
    }


def config_hash(cfg: dict) -> str:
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
    groups: list  # (indices, stacked gains)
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
        by_type.setdefault(type(cfg["gains"][name]), []).append(i)
    for name, g in cfg["gains"].items():
        for f, leaf in zip(g._fields, g, strict=True):
            if np.ndim(leaf) == 1 and len(leaf) != robot.nv:
                raise StudyConfigError(
                    f"gain set '{name}': {f} has {len(leaf)} entries but {robot.name} has "
                    f"{robot.nv} joints; give one per joint or a scalar"
                )
    groups = [
        (idx, _stack_gains([cfg["gains"][names[i]] for i in idx], robot.nv))
        for idx in by_type.values()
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
    order = np.argsort(np.concatenate([idx for idx, _ in plan.groups]))

    def one_seed(key):
        traj, inputs = simulate_seed(scenario, observer, controller, key)
        truth = traj.tau_ext.astype(jnp.float32)
        rows = []
        for _, stacked in plan.groups:
            est = jax.vmap(lambda g: observe(g, inputs, dt).tau_ext)(stacked)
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


def _prepare_out(out: Path, manifest: dict) -> None:
    """Check that ``out`` is empty, or holds this very study (resume); never deletes."""
    path = out / "manifest.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old.get("config_hash") != manifest["config_hash"]:
            raise StudyConfigError(
                f"{out} holds another study's results (config {old.get('config_hash')}, this one "
                f"{manifest['config_hash']}); choose another --out folder (nothing was touched)"
            )
        return
    if out.exists() and any(out.iterdir()):
        raise StudyConfigError(
            f"{out} is not empty and holds no study manifest; choose an empty or new --out folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, manifest)


def _write_json(path: Path, data) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def run_study(
    cfg: dict, out, *, progress: bool = True, devices=None, stop_after: int | None = None
) -> StudyResult:
    """Run (or resume) a checked study config into folder ``out``.

    Args:
      cfg: from :func:`load_study_config` / :func:`check_study_config`.
      out: the output folder: new or empty, or holding this same study (it resumes).
      progress: a progress bar over chunks.
      devices: JAX devices to shard seeds over (default: all local devices).
      stop_after: stop after computing this many chunks (for tests of resumption).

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
    coords = {
        "gain_set": plan.gain_names,
        "seed": list(range(study["seeds"])),
        "scenario": [s.name for s in plan.scenarios],
        "perturbation": [float(p) for p in study["perturbations"]],
        "joint": list(plan.robot.joint_names),
        "metric": metric_names(study),
    }
    manifest = {
        "format": FORMAT,
        "config_hash": config_hash(cfg),
        "config": _jsonable_config(cfg),
        "dims": list(DIMS),
        "coords": coords,
        "chunks": n_chunks,
        "versions": _versions(),
    }
    _prepare_out(out, manifest)
    (out / "chunks").mkdir(exist_ok=True)
    functions = {}
    done = 0
    bar = tqdm(range(n_chunks), desc="study", unit="chunk", disable=None if progress else True)
    for c in bar:
        path = out / "chunks" / f"chunk_{c:05d}.npz"
        if path.is_file():
            continue
        if stop_after is not None and done >= stop_after:
            bar.close()
            return None
        lo, hi = c * chunk, min((c + 1) * chunk, study["seeds"])
        keys = seed_keys(study, lo, lo + chunk)  # full chunks: one compile; extra seeds dropped
        keys = _shard(keys, devices)
        per_scenario = []
        for s, scenario in enumerate(plan.scenarios):
            per_pert = []
            for p, observer in enumerate(plan.observers):
                if (s, p) not in functions:
                    functions[s, p] = _chunk_function(plan, study, scenario, observer)
                per_pert.append(np.asarray(functions[s, p](keys))[:, : hi - lo])
            per_scenario.append(np.stack(per_pert, axis=2))  # (G, C, P, n, M)
        values = np.stack(per_scenario, axis=2)  # (G, C, S, P, n, M)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, values=values, seeds=np.arange(lo, hi))
        os.replace(tmp, path)
        done += 1
    bar.close()
    return _assemble(out, manifest)


def _assemble(out: Path, manifest: dict) -> StudyResult:
    parts = [
        np.load(out / "chunks" / f"chunk_{c:05d}.npz")["values"] for c in range(manifest["chunks"])
    ]
    values = np.concatenate(parts, axis=1)
    np.savez(out / "results.npz", values=values, dims=np.array(DIMS))
    result = StudyResult(values, manifest["coords"], manifest)
    _write_json(out / "summary.json", summarize(result))
    return result


def load_study(out) -> StudyResult:
    """A finished study from its folder."""
    out = Path(out)
    manifest = json.loads((out / "manifest.json").read_text())
    values = np.load(out / "results.npz")["values"]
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
