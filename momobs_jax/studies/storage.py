"""A study's folder on disk: the manifest, the chunk files (each with its identity and a
checksum), the claims that let several processes share one folder, and atomic writes.

Nothing here is ever deleted: a bad file is renamed ``NAME.bad`` (:func:`set_aside`).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import platform
import warnings
import zipfile
from pathlib import Path

import numpy as np

from momobs_jax._checks import show
from momobs_jax.studies.config import StudyConfigError

FORMAT = "momobs-study/1"


class StudyWarning(UserWarning):
    """Something in a study folder was set aside (a bad chunk); the message names it."""


def unique_tmp(path: Path) -> Path:
    """A temporary name next to ``path``, private to this process (several may write)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_json(path: Path, data) -> None:
    tmp = unique_tmp(path)
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def read_manifest(path: Path) -> dict:
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StudyConfigError(
            f"{path} is corrupt ({err}); restore it, or move the folder away and start anew"
        ) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise StudyConfigError(f"{path} is not a {FORMAT} study manifest; choose another --out")
    return manifest


def writable(out: Path, err: OSError) -> StudyConfigError:
    return StudyConfigError(
        f"cannot write to --out {out} ({err.strerror or err}); choose a writable folder"
    )


def prepare_out(out: Path, manifest: dict, legacy_hash: str | None = None) -> str:
    """Check that ``out`` is empty, or holds this very study (resume); never deletes.
    Several processes may start on one new folder: the manifest is created atomically
    (a hard link, which fails if it exists), and the losers compare with it.

    Returns the study's hash in the folder: ``manifest["config_hash"]``, or
    ``legacy_hash`` for a study begun before the robot file's content joined the identity
    (its manifest has no ``robot_model``; its chunks carry that hash). A study whose robot
    compiles to another model under the same MuJoCo version (an edited include or mesh
    file, which the identity's file digest does not see) is refused."""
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
            tmp = unique_tmp(path)
            tmp.write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
            try:
                os.link(tmp, path)
            except FileExistsError:
                pass  # another process made it first: compared below
            finally:
                tmp.unlink()
        except OSError as err:
            raise writable(out, err) from None
    old = read_manifest(path)
    if legacy_hash is not None and "robot_model" not in old:
        if old.get("config_hash") == legacy_hash:
            _check_writable(out)
            return legacy_hash
    if old.get("config_hash") != manifest["config_hash"]:
        hint = _robot_hint(old, manifest)
        there, here = old.get("coords", {}).get("gain_set", []), manifest["coords"]["gain_set"]
        if not hint and sorted(there) == sorted(here) and there != here:
            hint = (
                f" (the gain sets are in another order: {there} there, {here} here; the order "
                "is the gain_set axis)"
            )
        was, now = old.get("simulator", "mjx"), manifest.get("simulator")  # none: before C
        if was and now and was != now and not hint:
            hint = (
                f" (it was simulated with {was}, this run would use {now}: set [study] "
                f'simulator = "{was}" to resume it)'
            )
        raise StudyConfigError(
            f"{out} holds another study's results (config {old.get('config_hash')}, this one "
            f"{manifest['config_hash']}){hint}; choose another --out folder (nothing was touched)"
        )
    was, now = old.get("robot_model"), manifest.get("robot_model")
    if (isinstance(was, dict) and now and was.get("mujoco") == now["mujoco"]
            and was.get("sha256") != now["sha256"]):  # fmt: skip
        raise StudyConfigError(
            f"{out}: the robot {manifest['config']['study']['robot']} compiles to another model "
            "than the study began with (an edited include, mesh or asset file?); restore it, "
            "or choose another --out folder (nothing was touched)"
        )
    _check_writable(out)
    return manifest["config_hash"]


def _robot_hint(old: dict, manifest: dict) -> str:
    """Why the identities differ, where it is the robot file's content."""
    was, now = old.get("robot_model"), manifest.get("robot_model")
    if not (isinstance(was, dict) and now and was.get("file_sha256") != now["file_sha256"]):
        return ""

    def without_robot(config) -> str:
        config = json.loads(json.dumps(config))
        config.get("study", {}).pop("robot", None)
        return json.dumps(config, sort_keys=True)

    if without_robot(old.get("config", {})) != without_robot(manifest["config"]):
        return ""  # other settings differ too: the robot is not the whole story
    return (
        f" (the robot file {manifest['config']['study']['robot']} is not the one the study "
        "began with: its content changed)"
    )


def _check_writable(out: Path) -> None:
    if not os.access(out, os.W_OK):
        raise writable(out, PermissionError(13, "Permission denied"))


# --- chunks: each carries its identity and a checksum, and is claimed before it is computed
def _checksum(values: np.ndarray, seeds: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(values).tobytes())
    h.update(np.ascontiguousarray(seeds, dtype=np.int64).tobytes())
    return h.hexdigest()


def write_chunk(path: Path, values, seeds, c: int, study_hash: str) -> None:
    tmp = unique_tmp(path)
    with open(tmp, "wb") as f:  # a file object: np.savez must not append ".npz"
        np.savez(f, values=values, seeds=seeds, chunk=c, study=study_hash,
                 sha256=_checksum(values, seeds))  # fmt: skip
    os.replace(tmp, path)


def read_chunk(path: Path, c: int, seeds: np.ndarray, shape: tuple, study_hash: str):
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


def claim(lock: Path):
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


def release(lock: Path, fd) -> None:
    with contextlib.suppress(FileNotFoundError):
        lock.unlink()
    os.close(fd)
