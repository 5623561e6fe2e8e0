"""A run's folder on disk (a study's, a tuning run's): one identity JSON in it names the run,
so that only the same run resumes there.

The identity file (``manifest.json`` of a study, ``tune.json`` of a tuning run: :data:`KINDS`)
holds the run's ``"format"``, its ``"config_hash"`` and whatever its kind records besides.
:func:`prepare` checks ``--out`` before any compute:

- a file, not a folder: refused;
- no identity file: a folder holding another kind's, or any other file (temporary files of a
  write in flight aside), is refused; otherwise the folder is made and the identity file
  created atomically and exclusively (:func:`momobs_jax._atomic.create`: several processes
  may start on one new folder; the ones that lose compare with the winner's);
- an identity file: its hash must be this run's, or the one the kind computes another way
  for the same run (``fallback``: a study's or a tuning run's files by path rather than by
  content); another run's is refused with one line, and nothing in the folder is touched.

Each kind adds its own checks: a study's coordinates and compiled robot model
(:mod:`momobs_jax.studies.storage`), a tuning run's simulator under ``auto``
(:mod:`momobs_jax.tuning.storage`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from momobs_jax import _atomic


class Kind(NamedTuple):
    """A kind of run folder, and how its messages name it.

    Attributes:
      identity: the identity file's name in the folder.
      format: its ``"format"``.
      name: the run, for a folder holding one (``"{out} holds a study (manifest.json)"``).
      file: the identity, for a folder without one (``"holds no study manifest"``).
      another: a folder of another run of the kind (``"holds another study's results"``).
    """

    identity: str
    format: str
    name: str
    file: str
    another: str


STUDY = Kind("manifest.json", "momobs-study/1", "study", "study manifest",
             "another study's results")  # fmt: skip
TUNING = Kind("tune.json", "momobs-tune/1", "tuning run", "tuning run", "another tuning run")
#: every kind of run folder: a folder of one is refused to the others
KINDS = (STUDY, TUNING)

_AFRESH = "restore it, or move the folder away and start anew"


def read_identity(path: Path, kind: Kind, error: type[Exception]) -> dict:
    """The identity at ``path``: JSON, an object of ``kind``'s format with a
    ``"config_hash"``; one line naming the file otherwise (``error``)."""
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path} is corrupt ({err}); {_AFRESH}") from None
    if not isinstance(data, dict) or data.get("format") != kind.format:
        raise error(f"{path} is not a {kind.format} {kind.file}; choose another --out")
    if not isinstance(data.get("config_hash"), str):
        raise error(
            f"{path} has no valid 'config_hash' (str); it was edited or truncated: {_AFRESH}"
        )
    return data


def writable(out: Path, err: OSError, error: type[Exception]) -> Exception:
    """The error for an ``--out`` that cannot be written."""
    return error(f"cannot write to --out {out} ({err.strerror or err}); choose a writable folder")


def prepare(
    out: Path,
    kind: Kind,
    identity: dict,
    error: type[Exception],
    *,
    read: Callable[[Path], dict] | None = None,
    fallback: Callable[[dict], str | None] | None = None,
    hint: Callable[[dict], str] | None = None,
    check: Callable[[dict], None] | None = None,
) -> str:
    """Check ``out`` for the run ``identity`` names and create it if new (module doc).

    Args:
      out: the folder.
      kind: the run's :class:`Kind`.
      identity: the identity file's content for this run (its ``"config_hash"`` included).
      error: the exception every refusal raises.
      read: reads the identity file, checked (default :func:`read_identity`).
      fallback: the folder's identity -> this run's hash computed the kind's other way
        (None: none); called only when the hashes differ.
      hint: the folder's identity -> why it is another run (``" (...)"``, or ``""``).
      check: the kind's checks of the folder's identity when the hash is this run's.

    Returns:
      the hash the run goes on under: ``identity["config_hash"]``, or ``fallback``'s.
    """
    if out.exists() and not out.is_dir():
        raise error(f"--out {out} is a file, not a folder; choose a folder path")
    path = out / kind.identity
    if not path.is_file():
        for other in KINDS:
            if other != kind and (out / other.identity).is_file():
                raise error(
                    f"{out} holds a {other.name} ({other.identity}); choose another --out folder"
                )
        if out.exists() and any(not p.name.endswith(".tmp") for p in out.iterdir()):
            raise error(
                f"{out} is not empty and holds no {kind.file}; choose an empty or new --out folder"
            )
        try:
            out.mkdir(parents=True, exist_ok=True)
            # another process may make it first: it is compared below
            _atomic.create(path, json.dumps(identity, indent=2, allow_nan=False) + "\n")
        except OSError as err:
            raise writable(out, err, error) from None
    old = read(path) if read is not None else read_identity(path, kind, error)
    this, was = identity["config_hash"], old["config_hash"]
    if was != this:
        if fallback is None or was != fallback(old):
            raise error(
                f"{out} holds {kind.another} (config {was}, this one {this})"
                f"{hint(old) if hint is not None else ''}; choose another --out folder "
                "(nothing was touched)"
            )
        this = was
    elif check is not None:
        check(old)
    if not os.access(out, os.W_OK):
        raise writable(out, PermissionError(13, "Permission denied"), error)
    return this
