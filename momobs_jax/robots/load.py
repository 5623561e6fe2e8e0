"""Loading robots: the bundled ``"arm7"``, or any MJCF / URDF file, as shipped."""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import tempfile
import warnings
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from momobs_jax.robots.edit import with_torque_control
from momobs_jax.robots.robot import Robot

BUNDLED = {"arm7": "arm7.xml"}
ACTUATION = ("servo", "torque")


def bundled_path(name: str) -> Path:
    """Path of a bundled model file (``"arm7"``)."""
    return Path(str(resources.files("momobs_jax.robots") / "models" / BUNDLED[name]))


def load_robot(name_or_path: str | os.PathLike, *, actuation: str = "servo") -> Robot:
    """Load a robot for the observers and the simulator.

    Args:
      name_or_path: ``"arm7"`` (the bundled 7-DoF arm: Panda kinematics with the
        identified inertial parameters of Gaz et al. 2019, see ``models/arm7.xml``), or a
        path to an MJCF (``.xml``) or URDF (``.urdf``) file. Mesh files that cannot be
        found (``package://`` URIs, a model shipped without its ``assets/``) do not stop
        the load: the geoms using them are dropped with one warning, which says whether
        any of them collided (inertias come from ``<inertial>``, not meshes; a body whose
        inertia would come from a missing mesh is an error). MuJoCo's own compiler
        messages (mesh warnings) are captured and surfaced once as a Python warning.
      actuation: ``"servo"`` (default): the model as shipped; :func:`momobs_jax.simulate`
        drives its own actuators (position/velocity servos get set-points from the
        reference, motors the library's torque) and records the joint torque they apply
        (``qfrc_actuator``) as the measured torque. ``"torque"``: the actuators are
        removed (keyframes' ``ctrl`` too, :func:`momobs_jax.robots.edit.with_torque_control`)
        and the library's torque controller drives the joints. See docs/dynamics.md.

    Raises:
      FileNotFoundError: no such file and not a bundled name.
      ValueError: the file does not parse, has free/ball joints (named), or ``actuation``
        is not one of ``"servo"``, ``"torque"``.
    """
    if actuation not in ACTUATION:
        raise ValueError(f"actuation must be one of {ACTUATION}, got {actuation!r}")
    robot = _load(name_or_path)
    return with_torque_control(robot) if actuation == "torque" and robot.mj_model.nu else robot


def model_digest(mj_model: mujoco.MjModel) -> str:
    """The sha256 of a compiled model (``mj_saveModel``'s bytes): everything the compiler
    read (includes, meshes, defaults) as it compiled it. Equal models give equal digests
    under one MuJoCo version; another version may write other bytes for the same model."""
    buffer = np.zeros(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def _load(name_or_path: str | os.PathLike) -> Robot:
    key = os.fspath(name_or_path)
    if key in BUNDLED:
        path = bundled_path(key)
        spec = mujoco.MjSpec.from_file(str(path))
        return Robot.from_mj_model(_compile(spec, path), name=key, source=str(path), spec=spec)
    path = Path(key).expanduser()
    if not path.is_file():
        raise FileNotFoundError(
            f"no robot model at '{key}': give a bundled name ({', '.join(BUNDLED)}) or the "
            "path of an MJCF (.xml) or URDF (.urdf) file"
        )
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        raise ValueError(f"{path}: not a valid XML file ({err})") from err
    if root.tag == "robot":
        source = _prepare_urdf(path, root)
        spec = _parse(lambda: mujoco.MjSpec.from_string(source), path)
    elif root.tag == "mujoco":
        source = str(path.resolve())
        spec = _parse(lambda: mujoco.MjSpec.from_file(source), path)
        _drop_missing_meshes(spec, path)
    else:
        raise ValueError(f"{path}: root element <{root.tag}> is neither <mujoco> nor <robot>")
    return Robot.from_mj_model(_compile(spec, path), name=path.name, source=source, spec=spec)


def _parse(make, path):
    try:
        return make()
    except ValueError as err:
        raise ValueError(f"{path}: MuJoCo could not load the model: {err}") from err


@contextlib.contextmanager
def _captured_c_output():
    """Collect what MuJoCo's C code writes to stdout/stderr (mesh warnings), at the file
    descriptor level; yields a list that holds the text afterwards."""
    out: list[str] = []
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            os.dup2(tmp.fileno(), 1)
            os.dup2(tmp.fileno(), 2)
            yield out
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


def _compile(spec: mujoco.MjSpec, path) -> mujoco.MjModel:
    try:
        with _captured_c_output() as text:
            model = spec.compile()
    except ValueError as err:
        raise ValueError(f"{path}: MuJoCo could not load the model: {err}") from err
    lines = [ln.strip() for ln in "".join(text).splitlines() if ln.strip()]
    if lines:
        unique = list(dict.fromkeys(lines))
        warnings.warn(
            f"{Path(str(path)).name}: MuJoCo's compiler said ({len(lines)} line(s)): "
            + " | ".join(unique[:5])
            + (" ..." if len(unique) > 5 else ""),
            UserWarning,
            stacklevel=4,
        )
    return model


def _mesh_file(spec: mujoco.MjSpec, mesh, base: Path) -> Path | None:
    if not mesh.file:
        return base  # vertices given inline: nothing to find
    if "://" in mesh.file:
        return None
    p = Path(mesh.file)
    if not p.is_absolute():
        p = base / (spec.meshdir or "") / p
    return p if p.is_file() else None


def _drop_missing_meshes(spec: mujoco.MjSpec, path: Path) -> None:
    """Drop the meshes whose files are absent and the geoms that use them (one warning)."""
    base = path.resolve().parent
    missing = {
        m.name or Path(m.file).stem for m in spec.meshes if _mesh_file(spec, m, base) is None
    }
    if not missing:
        return
    dropped, colliding = 0, set()
    for g in list(spec.geoms):
        if g.type != mujoco.mjtGeom.mjGEOM_MESH or g.meshname not in missing:
            continue
        body = g.parent
        if body is not None and not body.explicitinertial:
            raise ValueError(
                f"{path}: body '{body.name}' takes its inertia from mesh '{g.meshname}', whose "
                "file is missing; add the mesh files or an <inertial> to the body"
            )
        if g.contype or g.conaffinity:
            colliding.add(body.name if body is not None else "world")
        spec.delete(g)
        dropped += 1
    for m in list(spec.meshes):
        if (m.name or Path(m.file).stem) in missing:
            spec.delete(m)
    what = (
        f"collision geometry of {sorted(colliding)} is gone (no contacts there)"
        if colliding
        else "none of them collided: dynamics and contacts are unaffected"
    )
    warnings.warn(
        f"{path.name}: {len(missing)} mesh file(s) not found (meshdir "
        f"'{spec.meshdir or '.'}'); dropped {dropped} geom(s) using them; {what}",
        UserWarning,
        stacklevel=4,
    )


def _resolve_mesh(filename: str, base: Path) -> Path | None:
    if "://" in filename:
        return None  # package:// and other URIs: no ROS workspace to resolve them against
    p = Path(filename)
    p = p if p.is_absolute() else base / p
    return p if p.is_file() else None


def _prepare_urdf(path: Path, root: ET.Element) -> str:
    """The URDF as MuJoCo will compile it: ``<visual>``/``<collision>`` elements whose mesh
    cannot be resolved are dropped (with one warning)."""
    dropped = []
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for el in list(link.findall(tag)):
                mesh = el.find("geometry/mesh")
                if mesh is None:
                    continue
                filename = mesh.get("filename", "")
                resolved = _resolve_mesh(filename, path.parent)
                if resolved is None:
                    link.remove(el)
                    dropped.append(f"{link.get('name')}:{tag}:{filename}")
                else:
                    mesh.set("filename", str(resolved))
    if dropped:
        warnings.warn(
            f"{path.name}: {len(dropped)} mesh geometries could not be resolved and were "
            f"dropped (dynamics are unaffected; contacts with those links are not "
            f"simulated): {', '.join(dropped[:5])}{' ...' if len(dropped) > 5 else ''}",
            UserWarning,
            stacklevel=3,
        )
    ext = root.find("mujoco")
    if ext is None:
        ext = ET.SubElement(root, "mujoco")
    compiler = ext.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(ext, "compiler")
    compiler.set("discardvisual", "true")
    compiler.set("strippath", "false")
    return ET.tostring(root, encoding="unicode")
