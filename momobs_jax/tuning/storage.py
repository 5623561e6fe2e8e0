"""A tuning run's folder (``momobs tune --out``): ``tune.json``, the run's identity (its
config, the simulator ``auto`` resolves to, the files it reads by their content), checked
before any compute (:mod:`momobs_jax.runs`); a folder holding the same run resumes from its
checkpoints, on the simulator it began with (:func:`resume_simulator`)."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

from momobs_jax import runs
from momobs_jax.sim.native import NativeUnavailable, resolve_backend
from momobs_jax.studies.config import robot_file_digest
from momobs_jax.tuning.config import ConfigError

#: tune.json's format
FORMAT = runs.TUNING.format


def _config_hash(cfg, *, by_path: bool = False) -> str:
    """The run's identity in ``tune.json``: the config, the simulator auto resolves to, and
    the files it reads by their content (a robot model file, the log, its mapping and
    friction files), not where they are: the folders may move, an edited file is another
    run. ``by_path``: the identity with the files' absolute paths instead of their bytes
    (a tune.json holding that hash resumes too)."""
    record = cfg.as_dict()
    problem = record.get("problem") or {}
    asked = problem.pop("simulator", "auto")  # runs from before the key keep their identity
    if resolve_backend(asked) == "mujoco":  # C and MJX (JAX) round differently, logs too
        record["simulator"] = "mujoco"
    if not by_path:
        for name, table in (("problem", problem), ("log", record.get("log") or {})):
            digest = (
                robot_file_digest(table["robot"], f"[{name}] robot", ConfigError)
                if "robot" in table
                else None
            )
            if digest is not None:
                table["robot"] = f"sha256:{digest}"
        for key in ("path", "mapping", "friction"):  # their bytes are digested below
            if (record.get("log") or {}).get(key) not in (None, "identify"):
                record["log"][key] = "file"
    h = hashlib.sha256(json.dumps(record, sort_keys=True).encode())
    if cfg.log is not None:  # a run on a log is that log's: an edited log is another run
        for name in (cfg.log.path, cfg.log.mapping, cfg.log.friction):
            if name is not None and name != "identify":
                _digest_into(h, Path(name))
    return h.hexdigest()[:16]


def _digest_into(h, path: Path) -> None:
    """Feed a file's bytes (a folder's files, by relative name) into ``h``."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with f.open("rb") as stream:
            for block in iter(functools.partial(stream.read, 1 << 20), b""):
                h.update(block)


def prepare_out(out: Path, cfg) -> None:
    """Check ``--out`` before any compute and create it (:func:`momobs_jax.runs.prepare`):
    new or empty, or holding this same tuning run (``tune.json`` with this config's hash, or
    its hash by path: it resumes from its checkpoints). Refuses a file, a study folder, any
    other folder with files in it."""
    this = {"format": FORMAT, "config_hash": _config_hash(cfg), "config": cfg.as_dict()}
    # the hash by path is computed only when needed: it digests the log's files again
    runs.prepare(out, runs.TUNING, this, ConfigError,
                 fallback=lambda old: _config_hash(cfg, by_path=True))  # fmt: skip


def resume_simulator(cfg, out: Path):
    """Under ``[problem] simulator = "auto"``, a run in ``out`` resumes on the simulator it
    began with (its ``tune.json`` hash says which), whatever this machine's ``auto`` would
    take for a new run; ``cfg`` as it is otherwise (a new or another run's folder)."""
    if cfg.log is not None or cfg.problem.simulator != "auto":
        return cfg
    try:
        old = runs.read_identity(out / runs.TUNING.identity, runs.TUNING, ConfigError)
    except (OSError, ConfigError):
        return cfg  # a new folder, or one prepare_out refuses
    for simulator in ("mjx", "mujoco"):
        pinned = dataclasses.replace(
            cfg, problem=dataclasses.replace(cfg.problem, simulator=simulator)
        )
        try:
            if old["config_hash"] in (_config_hash(pinned), _config_hash(pinned, by_path=True)):
                return pinned
        except NativeUnavailable:
            pass  # not on this machine: prepare_out refuses the folder
    return cfg
