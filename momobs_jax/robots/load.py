"""Loading robots: the bundled ``"arm7"``, or any MJCF / URDF file."""

from __future__ import annotations

import os
import warnings
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import mujoco

from momobs_jax.robots.robot import Robot

BUNDLED = {"arm7": "arm7.xml"}


def bundled_path(name: str) -> Path:
    """Path of a bundled model file (``"arm7"``)."""
    return Path(str(resources.files("momobs_jax.robots") / "models" / BUNDLED[name]))


def load_robot(name_or_path: str | os.PathLike) -> Robot:
    """Load a robot for the observers.

    Args:
      name_or_path: ``"arm7"`` (the bundled 7-DoF arm: Panda kinematics with the
        identified inertial parameters of Gaz et al. 2019, see ``models/arm7.xml``), or a
        path to an MJCF (``.xml``) or URDF (``.urdf``) file. A URDF whose meshes cannot be
        resolved (``package://`` URIs, missing files) still loads for dynamics: its mesh
        geometry is dropped with a warning (inertias come from ``<inertial>``, not meshes).

    Raises:
      FileNotFoundError: no such file and not a bundled name.
      ValueError: the file does not parse, or has free/ball joints (named).
    """
    key = os.fspath(name_or_path)
    if key in BUNDLED:
        path = bundled_path(key)
        return Robot.from_mj_model(
            mujoco.MjModel.from_xml_path(str(path)), name=key, source=str(path)
        )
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
        xml = _prepare_urdf(path, root)
        mj_model = _compile(lambda: mujoco.MjModel.from_xml_string(xml), path)
        source = xml
    elif root.tag == "mujoco":
        mj_model = _compile(lambda: mujoco.MjModel.from_xml_path(str(path)), path)
        source = str(path.resolve())
    else:
        raise ValueError(f"{path}: root element <{root.tag}> is neither <mujoco> nor <robot>")
    return Robot.from_mj_model(mj_model, name=path.name, source=source)


def _compile(make, path):
    try:
        return make()
    except ValueError as err:
        raise ValueError(f"{path}: MuJoCo could not load the model: {err}") from err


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
