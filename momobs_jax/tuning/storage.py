"""A tuning run's folder (``momobs tune --out``): ``tune.json``, the run's identity (its
config, the simulator ``auto`` resolves to, the files it reads by their content), checked
before any compute; a folder holding the same run resumes from its checkpoints."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

from momobs_jax import _atomic
from momobs_jax.sim.native import NativeUnavailable, resolve_backend
from momobs_jax.studies.config import robot_file_digest
from momobs_jax.tuning.config import ConfigError

FORMAT = "momobs-tune/1"


def _config_hash(cfg, *, by_path: bool = False) -> str:
    """The run's identity in ``tune.json``: the config, the simulator auto resolves to, and
    the files it reads by their content (a robot model file, the log, its mapping and
    friction files), not where they are: the folders may move, an edited file is another
    run. ``by_path``: the identity runs had before (the files' absolute paths in it), to
    resume those."""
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
    """Check ``--out`` before any compute and create it: new or empty, or holding this
    same tuning run (``tune.json`` with this config's hash: it resumes from its
    checkpoints). Refuses a file, a study folder, any other folder with files in it."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder; choose a folder path")
    manifest = out / "tune.json"
    this = {"format": FORMAT, "config_hash": _config_hash(cfg), "config": cfg.as_dict()}
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{manifest} is corrupt ({err}); choose another --out") from None
        was = old.get("config_hash") if isinstance(old, dict) else None
        # a run begun before the files' content joined the identity: its hash by path (only
        # computed when needed: it digests the log's files again)
        if was != this["config_hash"] and (was is None or was != _config_hash(cfg, by_path=True)):
            raise ConfigError(
                f"{out} holds another tuning run (config {was}, this one "
                f"{this['config_hash']}); choose another --out folder (nothing was touched)"
            )
        return
    if (out / "manifest.json").is_file():
        raise ConfigError(f"{out} holds a study (manifest.json); choose another --out folder")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(
            f"{out} is not empty and holds no tuning run; choose an empty or new --out folder"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
        _atomic.write_json(manifest, this)
    except OSError as err:
        raise ConfigError(
            f"cannot write to --out {out} ({err.strerror or err}); choose a writable folder"
        ) from None


def resume_simulator(cfg, out: Path):
    """Under ``[problem] simulator = "auto"``, a run in ``out`` resumes on the simulator it
    began with (its ``tune.json`` hash says which), whatever this machine's ``auto`` would
    take for a new run; ``cfg`` as it is otherwise (a new or another run's folder)."""
    if cfg.log is not None or cfg.problem.simulator != "auto":
        return cfg
    try:
        old = json.loads((out / "tune.json").read_text())["config_hash"]
    except (OSError, ValueError, KeyError, TypeError):
        return cfg
    for simulator in ("mjx", "mujoco"):
        pinned = dataclasses.replace(
            cfg, problem=dataclasses.replace(cfg.problem, simulator=simulator)
        )
        try:
            if old in (_config_hash(pinned), _config_hash(pinned, by_path=True)):
                return pinned
        except NativeUnavailable:
            pass  # not on this machine: prepare_out refuses the folder
    return cfg
