"""Monte Carlo studies: gain sets x noise seeds x scenarios x model perturbations.

A study is described by a config (TOML, see ``momobs_jax/studies/*.toml``), checked
completely before any compute into a frozen :class:`~momobs_jax.studies.config.StudyConfig`
(:mod:`momobs_jax.studies.config`). :func:`run_study` evaluates it in chunks of seeds
(memory stays bounded whatever the study's size), each chunk one ``jit(vmap)`` over seeds,
sharded over every local JAX device along the seed axis (``jax.sharding``), and writes
every finished chunk to disk at once (atomically, :mod:`momobs_jax.studies.storage`). A
study killed half-way and started again with the same config and folder resumes: finished
chunks are not recomputed, and the results are identical to an uninterrupted run (every
seed's PRNG key is ``fold_in(key(seed), seed_index)``, whatever the chunking).

Results (:mod:`momobs_jax.studies.results`) are a labelled array ``values[gain_set, seed,
scenario, perturbation, joint, metric]`` (``results.npz``, with its coordinates) plus
``manifest.json`` (config, versions, dimensions, coordinates) and ``summary.json`` (means
and quantiles over seeds). :func:`simulate_run` re-simulates one run of a study (a figure).
"""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax.observers.registry import check_gains
from momobs_jax.observers.rollout import observe
from momobs_jax.observers.stability import warn_unstable
from momobs_jax.robots.load import model_digest
from momobs_jax.robots.perturb import perturb_inertia
from momobs_jax.robots.robot import Robot
from momobs_jax.sim import native
from momobs_jax.sim import scenarios as _scenarios
from momobs_jax.sim.simulate import Noise, Trajectory, default_controller, simulate
from momobs_jax.studies import distributed
from momobs_jax.studies.config import (  # noqa: F401  (re-exported: the study's API in one module)
    StudyConfig,
    StudyConfigError,
    check_study_config,
    config_hash,
    discretization_of,
    jsonable_config,
    load_study_config,
    robot_file_digest,
    study_robot,
)
from momobs_jax.studies.metrics import (
    MetricSettings,
    metric_keys,
    run_metrics,
    settings_of,
)
from momobs_jax.studies.results import DIMS, StudyResult, assemble, load_study, summarize  # noqa: F401
from momobs_jax.studies.storage import (  # noqa: F401
    FORMAT,
    StudyWarning,
    claim,
    prepare_out,
    read_chunk,
    read_manifest,
    release,
    set_aside,
    write_chunk,
)

_write_chunk = write_chunk  # the name the fault-injection tests use


def metric_names(study) -> list[str]:
    """The metric axis's labels of a ``[study]`` table (``str`` of :func:`metric_keys`)."""
    return [str(k) for k in metric_keys(study["thresholds"])]


def _stack_gains(gains: list, n: int):
    return jax.tree.map(
        lambda *xs: jnp.stack([jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)) for x in xs]),
        *gains,
    )


class Plan(NamedTuple):
    """A study made concrete: the robot, one observer model per perturbation, the built
    scenarios, and the gain sets stacked by (type, discretisation)."""

    robot: Robot
    observers: list  # per perturbation
    scenarios: list  # BuiltScenario
    gain_names: list
    groups: list  # (indices, stacked gains, discretization)
    t: np.ndarray


def plan(cfg: StudyConfig) -> Plan:
    """The robot, observer models, scenarios and stacked gains of a checked study."""
    study = cfg.study
    robot = study_robot(study)
    observers = [
        robot if p == 0 else perturb_inertia(robot, jax.random.PRNGKey(1000 + i), p)
        for i, p in enumerate(study.perturbations)
    ]
    built = [_scenarios.build(robot, sc, study.duration, study.noise_power) for sc in cfg.scenarios]
    names = cfg.gain_names
    by_type: dict = {}
    for i, g in enumerate(cfg.gain_sets):
        by_type.setdefault((type(g.gains), g.discretization), []).append(i)
    groups = [
        (idx, _stack_gains([cfg.gain_sets[i].gains for i in idx], robot.nv), form)
        for (_, form), idx in by_type.items()
    ]
    t = np.arange(int(round(study.duration / robot.dt))) * robot.dt
    return Plan(robot, observers, built, names, groups, t)


def _float32(inputs):
    """The observer's inputs as the studies run them (float32), from MJX or MuJoCo C."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), inputs)


def simulate_seed(scenario, observer, controller, key):
    """One noise seed of a scenario on MJX: the simulated run and the observer's float32
    inputs."""
    traj = simulate(
        scenario.plant, scenario.reference, scenario.disturbance, key,
        controller=controller, noise=Noise(velocity_power=scenario.noise_power),
        wrench_body=scenario.wrench_body,
    )  # fmt: skip
    inputs = observer.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
    return traj, _float32(inputs)


def simulate_seeds(scenario, observer, controller, keys, simulator: str):
    """Seeds ``keys`` (``(C, 2)``) of a scenario on ``simulator`` (``"mujoco"``: MuJoCo C
    threads, float64; ``"mjx"``: vmapped MJX): the runs (leading seed axis) and the
    observer's float32 inputs."""
    if simulator == "mujoco":
        traj, inputs = native.simulate_batch(
            scenario.plant, scenario.reference, scenario.disturbance, keys,
            controller=controller, noise=Noise(velocity_power=scenario.noise_power),
            wrench_body=scenario.wrench_body, observer=observer,
        )  # fmt: skip
        return traj, _float32(inputs)
    return jax.vmap(lambda k: simulate_seed(scenario, observer, controller, k))(keys)


def _measure(plan: Plan, settings: MetricSettings):
    """``f(inputs, truth, event_t0) -> (G, n, M)`` for one seed: every gain set's estimate
    and its metrics, in the config's gain order (``event_t0`` an argument: one compile for
    every scenario)."""
    dt = plan.robot.dt
    t = jnp.asarray(plan.t)
    order = np.argsort(np.concatenate([idx for idx, _, _ in plan.groups]))

    def one_seed(inputs, truth, event_t0):
        rows = []
        for _, stacked, form in plan.groups:
            run = lambda g, f=form: observe(g, inputs, dt, discretization=f).tau_ext  # noqa: E731
            est = jax.vmap(run)(stacked)
            rows.append(jax.vmap(lambda e: run_metrics(e, truth, t, settings, event_t0))(est))
        return jnp.concatenate(rows)[order]  # (G, n, M) in the config's gain order

    return one_seed


def _mjx_chunk_function(plan: Plan, settings: MetricSettings, scenario, observer):
    """``f(keys (C, 2), reference, disturbance, noise_power, event_t0) -> (G, C, n, M)``:
    simulation, inputs and metrics in one MJX program, for every scenario on this plant."""
    controller = default_controller(scenario.plant)
    measure = _measure(plan, settings)
    plant, body = scenario.plant, scenario.wrench_body

    def one_seed(key, reference, disturbance, noise_power, event_t0):
        traj = simulate(
            plant, reference, disturbance, key, controller=controller,
            noise=Noise(velocity_power=noise_power), wrench_body=body,
        )  # fmt: skip
        inputs = observer.observer_input(traj.q_mes, traj.qd_mes, traj.tau_mes)
        inputs = _float32(inputs)
        return measure(inputs, traj.tau_ext.astype(jnp.float32), event_t0)

    return jax.jit(jax.vmap(one_seed, in_axes=(0, None, None, None, None), out_axes=1))


def seed_keys(study, start: int, stop: int):
    """The PRNG keys of seeds ``start .. stop - 1`` (the same whatever the chunking)."""
    base = jax.random.PRNGKey(study["seed"])
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(start, stop))


class Run(NamedTuple):
    """One run of a study, re-simulated (:func:`simulate_run`)."""

    scenario: _scenarios.BuiltScenario
    trajectory: Trajectory
    estimates: dict  # gain-set name -> (T, n) estimate
    robot: Robot


def simulate_run(cfg: StudyConfig, scenario: str, seed: int = 0, perturbation: float = 0.0) -> Run:
    """Seed ``seed`` of ``scenario`` of a study, every gain set's estimate on it: the very
    run the study measured (same keys, plant, simulator, observer model and float32
    inputs) when run on the same kind of machine (``[study] simulator = "auto"`` resolves
    per machine)."""
    cfg = check_study_config(cfg)
    names = [sc.name for sc in cfg.scenarios]
    if scenario not in names:
        raise KeyError(f"the study has no scenario '{scenario}'; it has {names}")
    perts = list(cfg.study.perturbations)
    if perturbation not in perts:
        raise KeyError(f"the study has no perturbation {perturbation}; it has {perts}")
    if not 0 <= seed < cfg.study.seeds:
        raise KeyError(f"seed {seed} is not in the study's 0..{cfg.study.seeds - 1}")
    p = plan(cfg)
    built = p.scenarios[names.index(scenario)]
    observer = p.observers[perts.index(perturbation)]
    keys = seed_keys(cfg.study, seed, seed + 1)
    simulator = native.resolve_backend(cfg.study.simulator, [built.plant, observer])
    traj, inputs = simulate_seeds(built, observer, default_controller(built.plant), keys, simulator)
    traj, inputs = jax.tree.map(lambda x: x[0], (traj, inputs))
    estimates = {
        g.name: np.asarray(
            observe(g.gains, inputs, p.robot.dt, discretization=g.discretization).tau_ext
        )
        for g in cfg.gain_sets
    }
    return Run(built, traj, estimates, p.robot)


def _shard(keys, devices):
    if len(devices) <= 1 or keys.shape[0] % len(devices):
        return keys
    mesh = jax.sharding.Mesh(np.asarray(devices), ("seed",))
    return jax.device_put(
        keys, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    )


def _versions() -> dict:
    from momobs_jax._version import __version__

    return {
        "momobs_jax": __version__,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "devices": [str(d) for d in jax.devices()],
    }


def run_study(
    cfg: StudyConfig,
    out,
    *,
    progress: bool = True,
    devices=None,
    stop_after: int | None = None,
    poll: float = 0.5,
    on_chunk=None,
) -> StudyResult | None:
    """Run (or resume) a checked study config into folder ``out``.

    Every chunk file carries the study's hash, its index, its seeds and a checksum; on
    resume each is verified, and one that fails (truncated, altered, empty, another
    chunk's or another study's) is named in a :class:`StudyWarning`, renamed
    ``*.npz.bad`` and recomputed. Several processes may run on one folder at once: each
    claims a chunk (an ``flock``) before computing it, so they share the work, and each
    waits for the others' chunks before assembling the results. Under ``jax.distributed``
    (:mod:`momobs_jax.studies.distributed`, initialised before this is called) process
    ``i`` of ``N`` computes the chunks ``c`` with ``c mod N = i``, the chunks are gathered
    to every process at the end, and process 0 alone writes ``results.npz``.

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

    cfg = check_study_config(cfg)
    out = Path(out)
    study = cfg.study
    devices = list(jax.local_devices() if devices is None else devices)
    chunk = study.chunk
    if len(devices) > 1 and chunk % len(devices):
        raise StudyConfigError(
            f"[study] chunk = {chunk} must be a multiple of the {len(devices)} devices"
        )
    n_chunks = -(-study.seeds // chunk)
    made = plan(cfg)
    for g in cfg.gain_sets:  # eager checks before anything is traced
        check_gains(g.gains, made.robot.nv)
        if g.discretization == "explicit":
            warn_unstable(g.gains, made.robot.dt)
    coords = {
        "gain_set": made.gain_names,
        "seed": list(range(study.seeds)),
        "scenario": [s.name for s in made.scenarios],
        "perturbation": [float(p) for p in study.perturbations],
        "joint": list(made.robot.joint_names),
        "metric": metric_names(study),
    }
    simulator = native.resolve_backend(
        _folder_simulator(out) if study.simulator == "auto" else study.simulator,
        [sc.plant for sc in made.scenarios] + list(made.observers),
    )
    study_hash = config_hash(cfg, simulator)
    distributed.agree(study_hash)  # several processes: one study (files, simulator), or none
    manifest = {
        "format": FORMAT,
        "config_hash": study_hash,
        "simulator": simulator,
        "config": jsonable_config(cfg),
        "robot_model": {  # what the robot compiled to (checked on resume: storage.py)
            "file_sha256": robot_file_digest(study.robot, error=StudyConfigError),
            "sha256": model_digest(made.robot.mj_model),
            "mujoco": mujoco.__version__,
        },
        "gain_files": cfg.gain_files,
        "dims": list(DIMS),
        "coords": coords,
        "chunks": n_chunks,
        "versions": _versions(),
    }
    by_path = config_hash(cfg, simulator, robot_by_path=True)
    study_hash = prepare_out(out, manifest, by_path if by_path != study_hash else None)
    manifest["config_hash"] = study_hash  # the folder's: its chunks carry it
    (out / "chunks").mkdir(exist_ok=True)
    G, S, P = len(made.gain_names), len(made.scenarios), len(made.observers)
    n, M = made.robot.nv, len(coords["metric"])

    def expected(c):
        lo, hi = c * chunk, min((c + 1) * chunk, study.seeds)
        return lo, hi, np.arange(lo, hi), (G, hi - lo, S, P, n, M)

    def finished(c):
        path = out / "chunks" / f"chunk_{c:05d}.npz"
        if not path.is_file():
            return None
        _, _, seeds, shape = expected(c)
        values, why = read_chunk(path, c, seeds, shape, study_hash)
        if why is not None:
            set_aside(path, why)
        return values

    me, count = jax.process_index(), jax.process_count()
    pending = [c for c in range(n_chunks) if distributed.owner(c, count) == me]
    parts, done = {}, 0
    bar = tqdm(total=len(pending), desc="study", unit="chunk", disable=None if progress else True)
    while pending:
        progressed = False
        for c in list(pending):
            values, how = finished(c), "found"
            if values is None:
                if stop_after is not None and done >= stop_after:
                    bar.close()
                    return None
                lock = out / "chunks" / f"chunk_{c:05d}.lock"
                fd = claim(lock)
                if fd is None:
                    continue  # another process is computing it
                try:
                    values = finished(c)  # it may have finished it while we looked
                    if values is None:
                        values = _compute_chunk(
                            made, study, study_hash, devices, simulator, *expected(c)
                        )
                        path = out / "chunks" / f"chunk_{c:05d}.npz"
                        write_chunk(path, values, expected(c)[2], c, study_hash)
                        done += 1
                        how = "computed"
                finally:
                    release(lock, fd)
            if on_chunk is not None:
                on_chunk(c, how)
            parts[c] = values
            pending.remove(c)
            progressed = True
            bar.update(1)
        if pending and not progressed:
            time.sleep(poll)  # the rest are being computed by other processes
    bar.close()
    if count > 1:  # every process gets every chunk; process 0 writes the results
        dtype = jax.dtypes.canonicalize_dtype(np.float64)
        full = distributed.gather(parts, n_chunks, lambda c: expected(c)[3], dtype)
        if me != 0:
            return StudyResult(np.concatenate(full, axis=1), coords, manifest)
        return assemble(out, manifest, full)
    return assemble(out, manifest, [parts[c] for c in range(n_chunks)])


def _folder_simulator(out: Path) -> str:
    """What ``simulator = "auto"`` means for ``out``: the simulator its study was begun
    with (``"mjx"`` where its manifest names none), so that a study resumes on another
    kind of machine as it began; ``"auto"`` for a new folder (or an unreadable manifest,
    which :func:`prepare_out` then refuses)."""
    path = out / "manifest.json"
    if not path.is_file():
        return "auto"
    try:
        old = read_manifest(path)
    except StudyConfigError:
        return "auto"
    was = old.get("simulator", "mjx")
    return was if was in ("mjx", "mujoco") else "auto"


#: compiled functions by (study hash, simulator, plant, perturbation, devices): a study
#: run again in one process (a resume, a test) does not compile again
_COMPILED: dict = {}


def _compiled(key, make):
    if key not in _COMPILED:
        while len(_COMPILED) >= 16:  # bounded: the oldest goes
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = make()
    return _COMPILED[key]


def _plant_index(made: Plan, s: int) -> int:
    """The first scenario simulating the same plant and wrench body as scenario ``s``: the
    scenarios of one plant share one compiled program."""
    sc = made.scenarios[s]
    return next(
        i
        for i, o in enumerate(made.scenarios)
        if o.plant is sc.plant and o.wrench_body == sc.wrench_body
    )


def _compute_chunk(made: Plan, study, study_hash, devices, simulator, lo, hi, seeds, shape):
    del seeds, shape
    keys = seed_keys(study, lo, lo + study.chunk)  # full chunks: one compile; extra dropped
    settings = settings_of(study)
    per_scenario = []
    for s, scenario in enumerate(made.scenarios):
        per_pert = []
        event_t0 = float(scenario.event_t0)  # an argument (weakly typed): one compile
        if simulator == "mujoco":  # C threads for the plant (once), one XLA program for the rest
            controller = default_controller(scenario.plant)
            traj, inputs0 = simulate_seeds(scenario, made.observers[0], controller, keys, simulator)
        for p, observer in enumerate(made.observers):
            if simulator == "mujoco":
                inputs = inputs0
                if p:  # another observer model on the same runs
                    inputs = native.observer_inputs(observer, traj.q_mes, traj.qd_mes, traj.tau_mes)
                    inputs = _float32(inputs)
                measure = _compiled(
                    (study_hash, simulator, tuple(devices)),
                    lambda: jax.jit(jax.vmap(_measure(made, settings), (0, 0, None), 1)),
                )
                truth = np.asarray(traj.tau_ext, np.float32)
                values = measure(inputs, truth, event_t0)
            else:
                fn = _compiled(
                    (study_hash, simulator, _plant_index(made, s), p, tuple(devices)),
                    lambda sc=scenario, ob=observer: _mjx_chunk_function(made, settings, sc, ob),
                )
                values = fn(
                    _shard(keys, devices), scenario.reference, scenario.disturbance,
                    float(scenario.noise_power), event_t0,
                )  # fmt: skip
            per_pert.append(np.asarray(values)[:, : hi - lo])
        per_scenario.append(np.stack(per_pert, axis=2))  # (G, C, P, n, M)
    return np.stack(per_scenario, axis=2)  # (G, C, S, P, n, M)
