"""A study's folder on disk: the manifest (its identity, :mod:`momobs_jax.runs`), the chunk
files (each with its identity and a signature), the claims that let several processes share
one folder.

Every file is written atomically and never through a link (:mod:`momobs_jax._atomic`).
A chunk is signed with the user's key (:mod:`momobs_jax._signing`) over its values, seeds,
index and the study's hash: a chunk of another study, an altered one, or a forged one whose
checksum was recomputed never verifies, and is recomputed. Nothing here is ever deleted: a
bad file is renamed ``NAME.bad`` (:func:`set_aside`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import platform
import stat
import warnings
import zipfile
from pathlib import Path

import numpy as np

from momobs_jax import _atomic, _signing, runs
from momobs_jax._checks import show
from momobs_jax.studies.config import StudyConfigError

#: the manifest's format
FORMAT = runs.STUDY.format


class StudyWarning(UserWarning):
    """Something in a study folder was set aside (a bad chunk); the message names it."""


def write_json(path: Path, data) -> None:
    _atomic.write_json(path, data)


#: what a manifest must hold besides its format and hash, with its type (a manifest missing
#: one is refused by name)
_MANIFEST_KEYS = {"config": dict, "coords": dict, "dims": list}
_DIMS = ("gain_set", "seed", "scenario", "perturbation", "joint", "metric")


def read_manifest(path: Path) -> dict:
    """The study manifest at ``path`` (:func:`momobs_jax.runs.read_identity`), its required
    keys and coordinates checked (one line naming the key otherwise)."""
    manifest = runs.read_identity(path, runs.STUDY, StudyConfigError)
    for key, kind in _MANIFEST_KEYS.items():
        if not isinstance(manifest.get(key), kind):
            raise StudyConfigError(
                f"{path} has no valid '{key}' ({kind.__name__}); it was edited or truncated: "
                "restore it, or move the folder away and start anew"
            )
    coords = manifest["coords"]
    for dim in _DIMS:
        if not isinstance(coords.get(dim), list):
            raise StudyConfigError(
                f"{path}: coords has no '{dim}' list; it was edited or truncated: restore it, "
                "or move the folder away and start anew"
            )
    return manifest


def prepare_out(out: Path, manifest: dict, by_path: str | None = None) -> str:
    """Check that ``out`` is empty, or holds this very study (resume); never deletes
    (:func:`momobs_jax.runs.prepare`: several processes may start on one new folder).

    Returns the study's hash in the folder: ``manifest["config_hash"]``, or ``by_path``
    (the study's hash with its robot file by path) for a study whose manifest has no
    ``robot_model`` and holds that hash (its chunks carry it). A study whose robot compiles
    to another model under the same MuJoCo version (an edited include or mesh file, which
    the identity's file digest does not see) is refused, and so is a manifest whose
    coordinates differ from the config's."""

    def fallback(old: dict) -> str | None:
        return by_path if "robot_model" not in old else None

    def hint(old: dict) -> str:
        found = _robot_hint(old, manifest)
        there, here = old.get("coords", {}).get("gain_set", []), manifest["coords"]["gain_set"]
        if not found and sorted(there) == sorted(here) and there != here:
            found = (
                f" (the gain sets are in another order: {there} there, {here} here; the order "
                "is the gain_set axis)"
            )
        was, now = old.get("simulator", "mjx"), manifest.get("simulator")  # none: MJX
        if was and now and was != now and not found:
            found = (
                f" (it was simulated with {was}, this run would use {now}: set [study] "
                f'simulator = "{was}" to resume it)'
            )
        return found

    def check(old: dict) -> None:
        path = out / runs.STUDY.identity
        edited = [d for d in _DIMS if old["coords"].get(d) != manifest["coords"][d]]
        if edited:  # the same config, other coordinates: the manifest was edited
            raise StudyConfigError(
                f"{path}: coords {edited} differ from what this study's config gives ("
                f"{old['coords'][edited[0]]!r:.80} there, {manifest['coords'][edited[0]]!r:.80} "
                "here): the manifest was edited; restore it, or choose another --out folder "
                "(nothing was touched)"
            )
        was, now = old.get("robot_model"), manifest.get("robot_model")
        if (isinstance(was, dict) and now and was.get("mujoco") == now["mujoco"]
                and was.get("sha256") != now["sha256"]):  # fmt: skip
            raise StudyConfigError(
                f"{out}: the robot {manifest['config']['study']['robot']} compiles to another "
                "model than the study began with (an edited include, mesh or asset file?); "
                "restore it, or choose another --out folder (nothing was touched)"
            )

    return runs.prepare(out, runs.STUDY, manifest, StudyConfigError, read=read_manifest,
                        fallback=fallback, hint=hint, check=check)  # fmt: skip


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


# --- chunks: each carries its identity and a signature, and is claimed before it is computed
def _signed(values: np.ndarray, seeds: np.ndarray, c: int, study_hash: str) -> tuple:
    """What a chunk's signature covers: a format tag, the study, the index, the values (dtype,
    shape, bytes) and the seeds."""
    values = np.ascontiguousarray(values)
    return ("momobs-chunk/1", study_hash, str(int(c)), str(values.dtype), repr(values.shape),
            values.tobytes(), np.ascontiguousarray(seeds, dtype=np.int64).tobytes())  # fmt: skip


def write_chunk(path: Path, values, seeds, c: int, study_hash: str) -> None:
    signature = _signing.sign(*_signed(values, seeds, c, study_hash))
    _atomic.write(path, lambda f: np.savez(f, values=values, seeds=seeds, chunk=c,
                                           study=study_hash, signature=signature))  # fmt: skip


def read_chunk(path: Path, c: int, seeds: np.ndarray, shape: tuple, study_hash: str):
    """The chunk's values, or ``(None, why)`` if the file is not this study's chunk ``c``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "signature" not in z.files and "sha256" in z.files:
                return None, "carries no signature (an older momobs-jax wrote it)"
            got = {k: z[k] for k in ("values", "seeds", "chunk", "study", "signature")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        return None, f"unreadable ({type(err).__name__}: {err})"
    if str(got["study"]) != study_hash:
        return None, f"belongs to another study ({got['study']}, this one {study_hash})"
    if int(got["chunk"]) != c or not np.array_equal(got["seeds"], seeds):
        return None, f"holds chunk {int(got['chunk'])} (seeds {show(got['seeds'])}), not {c}"
    if got["values"].shape != shape:
        return None, f"has values of shape {got['values'].shape}, expected {shape}"
    if not _signing.verify(str(got["signature"]), *_signed(got["values"], got["seeds"], c,
                                                           study_hash)):  # fmt: skip
        return None, (
            "fails its signature (altered or forged, or signed with another key: another user's "
            f"or host's; set {_signing.ENV} alike on hosts that share a folder)"
        )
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
    kernel if this process dies (so no lock is ever stale). None if another holds it.

    The lock file is never followed (``O_NOFOLLOW``) nor truncated: one that is not a plain
    file of this user with a single link (a symlink or a hard link planted there, pointing
    at a file the user can write) is refused, naming it. The holder's pid and host are
    written over the file's first bytes, padded, for whoever looks."""
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(lock, flags, 0o644)
    except OSError as err:  # ELOOP: a symbolic link stands there
        raise StudyConfigError(
            f"{lock}: cannot be opened as a lock ({err.strerror or err}; a symbolic link?): "
            "something else made it; remove it and run again"
        ) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1 or st.st_uid != os.getuid():
        os.close(fd)
        raise StudyConfigError(
            f"{lock}: not a lock file of this user's (a link to another file, or another "
            "user's): something else made it; remove it and run again"
        )
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    os.pwrite(fd, f"{os.getpid()} {platform.node()}".ljust(79)[:79].encode() + b"\n", 0)
    return fd


def release(lock: Path, fd) -> None:
    with contextlib.suppress(FileNotFoundError):
        lock.unlink()
    os.close(fd)
