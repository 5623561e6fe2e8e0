"""Model edits through ``MjSpec``: each takes a :class:`Robot` and returns a new one.

Every edit starts from :func:`spec_of` — a copy of the robot's ``MjSpec`` with the values of
its compiled model copied back (``MjSpec.copy_back``) — so edits compose in any order and
whatever the robot came from (a bundled name, a file, an ``MjSpec``, an in-memory ``MjModel``
edited by hand): an obstacle added after an inertia error keeps the error, removing the
servos keeps the obstacle, and so on. The robot the edit is applied to is never modified.

- :func:`with_torque_control`: the model's actuators removed (keyframes' ``ctrl`` too), so
  the library's torque controller drives the joints;
- :func:`with_obstacle`: a fixed sphere the robot can press on;
- :func:`with_friction_loss`, :func:`with_options` (timestep, integrator, implicit damping,
  contacts on/off);
- :func:`with_contact_geometry`: mesh collision geoms replaced by fitted primitives or
  coarser convex hulls, or collisions kept only on the bodies a scenario needs (MJX's mesh
  collisions are slow, docs/dynamics.md);
- :func:`momobs_jax.perturb_inertia` (``robots/perturb.py``) edits masses and inertias the
  same way.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence

import mujoco
import numpy as np

from momobs_jax.robots.robot import Robot

_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
CONTACT_MODES = ("as_is", "primitives", "hull", "none")


def spec_of(robot: Robot) -> mujoco.MjSpec:
    """A fresh ``MjSpec`` of the robot as it is now: a copy of its spec (or one rebuilt from
    its source, or from MuJoCo's last loaded XML) with the compiled model's values copied
    back, so parameter edits made on ``robot.mj_model`` are kept.

    Raises:
      ValueError: no spec can be found whose structure matches the compiled model.
    """
    spec = _base_spec(robot)
    spec.compile()  # copy_back needs a compiled spec
    try:
        spec.copy_back(robot.mj_model)
    except ValueError as err:
        raise ValueError(
            f"{robot.name}: its compiled model no longer matches its MjSpec ({err}); it was "
            "changed in structure outside momobs_jax.robots.edit. Build the robot from the "
            "edited spec with Robot.from_spec(spec)"
        ) from None
    if spec.compiler.inertiafromgeom == mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE:
        # copied-back inertias are explicit; 'true' would recompute them from the geoms
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_AUTO
    return spec


def _base_spec(robot: Robot) -> mujoco.MjSpec:
    if robot.spec is not None:
        return robot.spec.copy()
    if robot.source:
        if os.path.isfile(robot.source):
            return mujoco.MjSpec.from_file(robot.source)
        return mujoco.MjSpec.from_string(robot.source)
    # an in-memory MjModel: MuJoCo can write back the last model its XML loader compiled
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "model.xml")
        try:
            mujoco.mj_saveLastXML(path, robot.mj_model)
        except ValueError:
            raise ValueError(
                f"{robot.name}: no MjSpec to edit (the robot was made from an in-memory "
                "MjModel that is not MuJoCo's last loaded XML model); build it with "
                "Robot.from_spec(spec) or momobs_jax.load_robot(path)"
            ) from None
        return mujoco.MjSpec.from_file(path)


def _compile(spec: mujoco.MjSpec, robot: Robot, what: str) -> Robot:
    try:
        m = spec.compile()
    except ValueError as err:
        raise ValueError(
            f"{robot.name}: MuJoCo could not compile the model {what}: {err}"
        ) from None
    return Robot.from_mj_model(m, name=robot.name, source=robot.source, spec=spec)


# --- actuators ------------------------------------------------------------------------
def with_torque_control(robot: Robot) -> Robot:
    """The robot with every actuator removed (and the keyframes' ``ctrl``), so that
    :func:`momobs_jax.simulate` drives its joints with the library's torque controller
    through ``qfrc_applied``: the torque-controlled robot of the paper."""
    spec = spec_of(robot)
    for act in list(spec.actuators):
        spec.delete(act)
    for key in spec.keys:
        key.ctrl = np.zeros(0)
        key.act = np.zeros(0)
    return _compile(spec, robot, "without its actuators")


# --- scene --------------------------------------------------------------------------------
def with_obstacle(robot: Robot, pos, radius: float = 0.05, name: str = "obstacle") -> Robot:
    """The robot's scene with a fixed sphere that the robot's geoms collide with.

    The sphere is world geometry (no joint): the scene has the robot's joints, so the
    plant simulated in it and the robot the observer uses share ``q``. The sphere collides
    with every geom of the robot whose ``contype`` is odd (arm7: all links). Every earlier
    edit (inertia errors, removed actuators, options) is kept.

    Args:
      robot: any robot (bundled, loaded, edited, or built from an ``MjSpec``).
      pos: ``(3,)`` world position of the sphere's centre, m.
      radius: m, > 0.
      name: the sphere's geom name (a scene can hold several obstacles).
    """
    pos = np.asarray(pos, dtype=float)
    if pos.shape != (3,) or not np.all(np.isfinite(pos)):
        raise ValueError(f"obstacle pos must be a finite (3,) position in m, got {pos!r}")
    if not radius > 0:
        raise ValueError(f"obstacle radius must be > 0 m, got {radius!r}")
    spec = spec_of(robot)
    if any(g.name == name for g in spec.geoms):
        raise ValueError(f"{robot.name} already has a geom named '{name}': pass another name=")
    spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[radius, 0, 0],
        pos=pos.tolist(),
        contype=0,
        conaffinity=1,
        rgba=[0.8, 0.2, 0.2, 1],
    )
    out = _compile(spec, robot, f"with the obstacle '{name}'")
    return Robot.from_mj_model(out.mj_model, f"{robot.name}+{name}", robot.source, spec)


# --- parameters ---------------------------------------------------------------------------
def with_friction_loss(robot: Robot, frictionloss) -> Robot:
    """The robot with joint ``frictionloss`` (N·m or N, one value or one per joint): MuJoCo
    solves it as a constraint, so :func:`momobs_jax.simulate` reports it apart from the
    external torque (``Trajectory.truth.friction_loss``)."""
    values = np.broadcast_to(np.asarray(frictionloss, dtype=float), (robot.nv,))
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ValueError(f"frictionloss must be finite and >= 0 (N·m), got {frictionloss!r}")
    spec = spec_of(robot)
    joints = [j for j in spec.joints if j.type != mujoco.mjtJoint.mjJNT_FREE]
    for j, v in zip(joints, values, strict=True):
        j.frictionloss = float(v)
    return _compile(spec, robot, "with friction loss")


def with_options(
    robot: Robot,
    *,
    timestep: float | None = None,
    integrator: str | None = None,
    eulerdamp: bool | None = None,
    contacts: bool | None = None,
) -> Robot:
    """The robot with other simulation options (None keeps the current one).

    Args:
      timestep: s, > 0 (the sample period of :func:`momobs_jax.simulate`).
      integrator: ``"Euler"`` or ``"implicitfast"`` (what MJX and the simulator support).
      eulerdamp: Euler's implicit joint damping on (MuJoCo's default) or off.
      contacts: False disables every contact (MuJoCo's ``contact`` flag); joint limits and
        friction loss stay.
    """
    spec = spec_of(robot)
    if timestep is not None:
        if not (isinstance(timestep, (int, float)) and np.isfinite(timestep) and timestep > 0):
            raise ValueError(f"timestep must be a finite number of seconds > 0, got {timestep!r}")
        spec.option.timestep = float(timestep)
    if integrator is not None:
        key = str(integrator).lower()
        if key not in _INTEGRATORS:
            raise ValueError(
                f"integrator must be one of 'Euler', 'implicitfast' (MJX and momobs_jax.simulate), "
                f"got {integrator!r}"
            )
        spec.option.integrator = _INTEGRATORS[key]
    for flag, on, bit in (
        ("eulerdamp", eulerdamp, mujoco.mjtDisableBit.mjDSBL_EULERDAMP),
        ("contacts", contacts, mujoco.mjtDisableBit.mjDSBL_CONTACT),
    ):
        if on is None:
            continue
        if not isinstance(on, bool):
            raise ValueError(f"{flag} must be True, False or None, got {on!r}")
        flags = int(spec.option.disableflags)
        spec.option.disableflags = (flags & ~int(bit)) if on else (flags | int(bit))
    return _compile(spec, robot, "with new options")


# --- contact geometry ---------------------------------------------------------------------
def _collides(g) -> bool:
    return bool(g.contype or g.conaffinity)


def _farthest_points(pts: np.ndarray, k: int) -> np.ndarray:
    """``k`` of ``pts`` spread over the set (greedy farthest-point sampling, deterministic)."""
    if len(pts) <= k:
        return pts
    chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return pts[chosen]


def with_contact_geometry(
    robot: Robot,
    contacts: str = "primitives",
    *,
    primitive: str = "capsule",
    fit: str = "aabb",
    maxhullvert: int = 16,
    keep: Sequence[str] | None = None,
) -> Robot:
    """The robot with contact geometry MJX simulates quickly (mesh collisions are slow in
    MJX on a CPU; ``benchmarks/contact_geometry.py`` measures each option).

    Args:
      contacts: ``"as_is"``; ``"primitives"``: each colliding mesh geom becomes a
        ``primitive`` fitted to its mesh by MuJoCo's compiler (visual geoms untouched);
        ``"hull"``: each colliding mesh is replaced by the convex hull of ``maxhullvert`` of
        its vertices (farthest-point sampled); ``"none"``: the robot's geoms collide with
        nothing, except those of the bodies named in ``keep`` (an obstacle added later
        collides with those only).
      primitive: ``"capsule"``, ``"box"``, ``"ellipsoid"``, ``"cylinder"`` or ``"sphere"``.
      fit: ``"aabb"`` (default: the primitive encloses the mesh's bounding box in the mesh's
        principal frame) or ``"inertia"`` (the primitive of equal inertia, MuJoCo's
        default, smaller than the mesh). Sets the model's ``compiler.fitaabb``.
      maxhullvert: > 3, for ``"hull"``.
      keep: body names whose geoms keep colliding, for ``"none"``.
    """
    if contacts not in CONTACT_MODES:
        raise ValueError(f"contacts must be one of {CONTACT_MODES}, got {contacts!r}")
    types = {
        "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
        "box": mujoco.mjtGeom.mjGEOM_BOX,
        "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    }
    if primitive not in types:
        raise ValueError(f"primitive must be one of {tuple(types)}, got {primitive!r}")
    if fit not in ("aabb", "inertia"):
        raise ValueError(f"fit must be 'aabb' or 'inertia', got {fit!r}")
    if not (isinstance(maxhullvert, int) and maxhullvert > 3):
        raise ValueError(f"maxhullvert must be an integer > 3, got {maxhullvert!r}")
    if keep is not None and contacts != "none":
        raise ValueError("keep= is for contacts='none' (which bodies still collide)")
    if contacts == "as_is":
        return robot
    for b in keep or ():
        robot.body_id(b)  # ValueError listing the bodies
    spec = spec_of(robot)
    m = robot.mj_model
    kept = set(keep or ())
    for gid, g in enumerate(spec.geoms):
        body = g.parent.name if g.parent is not None else "world"
        if body == "world" or not _collides(g):
            continue
        if contacts == "primitives" and g.type == mujoco.mjtGeom.mjGEOM_MESH:
            g.type = types[primitive]  # the compiler fits it to g.meshname
        elif contacts == "hull" and g.type == mujoco.mjtGeom.mjGEOM_MESH:
            mid = int(m.geom_dataid[gid])
            adr, num = int(m.mesh_vertadr[mid]), int(m.mesh_vertnum[mid])
            pts = _farthest_points(np.asarray(m.mesh_vert[adr : adr + num], float), maxhullvert)
            name = f"{g.meshname}_hull{maxhullvert}_{gid}"
            spec.add_mesh(name=name, uservert=pts.ravel().tolist())
            # the compiled mesh frame: geom_pos/quat already hold the mesh's offset
            g.meshname, g.pos, g.quat = name, m.geom_pos[gid].tolist(), m.geom_quat[gid].tolist()
        elif contacts == "none" and body not in kept:
            g.contype, g.conaffinity = 0, 0
    if contacts == "primitives":
        spec.compiler.fitaabb = fit == "aabb"
    return _compile(spec, robot, f"with contacts='{contacts}'")
