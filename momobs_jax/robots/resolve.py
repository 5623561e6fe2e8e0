"""A robot named by a config: ``"arm7"``, ``"point_mass"`` or a model file, resolved, identified
by its content, and loaded once per process.

Studies and tuning name their robot the same way (``robot = "arm7"`` or a path relative to the
config's folder): :func:`robot_name` checks and resolves the name, :func:`robot_file_digest`
identifies a model file by its bytes (a folder that moves keeps its identity, an edited file
is another robot), :func:`cached_robot` loads it once per process, precision and state of its
files (an edited include or mesh is loaded anew).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
from pathlib import Path

from momobs_jax._toml import config_path
from momobs_jax.robots.bundled import point_mass
from momobs_jax.robots.load import load_robot


def robot_name(value: str, where: str, label: str, base, error) -> str:
    """``"arm7"``, ``"point_mass"``, or the absolute path of a model file (relative paths
    are relative to ``base``); the file must exist."""
    if value in ("arm7", "point_mass"):
        return value
    path = config_path(value, base)
    if not path.is_file():
        raise error(
            f"{where}: {label} = {value!r}: no such model file ({path}); give 'arm7', "
            "'point_mass' or the path of an MJCF (.xml) or URDF (.urdf) file, relative to the "
            "config's folder"
        )
    return str(path.resolve())


@functools.lru_cache(maxsize=8)
def _load_once(robot: str, mass: float, x64: bool, files: tuple):
    return point_mass(mass) if robot == "point_mass" else load_robot(robot)


#: at most this many files of a model's folder are looked at for changes (a model file in
#: a large folder: the model file itself, and the first files the walk meets)
_WATCHED = 2000


def _files_state(robot: str) -> tuple:
    """What would make a loaded model file stale: its content's digest, and the size and
    modification time of the files in its folder (includes, meshes, assets)."""
    if robot in ("arm7", "point_mass"):
        return ()
    folder = Path(robot).parent
    seen = []
    for root, _dirs, names in os.walk(folder):
        for name in names:
            path = os.path.join(root, name)
            with contextlib.suppress(OSError):
                st = os.stat(path)
                seen.append((path, st.st_size, st.st_mtime_ns))
            if len(seen) >= _WATCHED:
                break
        if len(seen) >= _WATCHED:
            break
    return (robot_file_digest(robot), *sorted(seen))


def cached_robot(robot: str, mass: float = 1.0):
    """A robot by name or path, loaded once per process, robot, precision (a robot loaded
    while float64 was on has float64 dynamics: not reused in float32) and state of its
    files (an edited model file, include or mesh is loaded anew)."""
    import jax

    return _load_once(robot, mass, bool(jax.config.read("jax_enable_x64")), _files_state(robot))


def robot_file_digest(robot: str, label: str = "[study] robot", error=ValueError):
    """The sha256 of a robot model file's bytes (None for a bundled robot, named)."""
    if robot in ("arm7", "point_mass"):
        return None
    try:
        return hashlib.sha256(Path(robot).read_bytes()).hexdigest()
    except OSError as err:
        raise error(
            f"{label} = {robot!r}: cannot read the model file ({err.strerror or err})"
        ) from None
