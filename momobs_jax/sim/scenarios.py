"""Named scenarios, shared by studies and tuning: what the plant does and what hits it.

A scenario is a ``[[scenarios]]`` table (checked into a :class:`ScenarioConfig`) with a
``type`` and its parameters, for any robot (bundled or a model file):

- ``free``: hold the reference pose, no external force (noise floor, false positives);
- ``joint_sine``: a sinusoidal external torque (``amplitude`` N·m, ``freq`` Hz) on ``joint``
  (a name or an index) from ``t0`` on (tracking, lag);
- ``joint_bump``: a smooth bump ``amplitude sin^2`` of ``width`` s at ``t0`` on ``joint``;
- ``impact``: a padded impact, a half-sine force of ``peak`` N for ``duration`` s at ``t0``
  along ``direction`` on ``body`` (or at ``site``; default: the last body of the kinematic
  chain that is not a finger, :func:`default_body`);
- ``contact``: a press on a sphere (``radius`` m), placed at the reference pose 10 µm from
  the robot along ``press_direction`` from ``body`` (or ``site``): from ``t0`` the
  controller pushes the body along that direction with a force that ramps smoothly to
  ``force`` N in ``ramp`` s (a reference offset ``Kp^-1 J^T F``) and holds it, a sustained
  MJX contact of compliant ``solref`` (time constant ``max(0.02, 2 dt)`` s, critically
  damped) rather than an impact;
- ``impact_contact``: an impact (``t0``), then the press (``contact_t0``).

Every scenario may set its own ``noise_power`` (velocity-noise power per sample).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._toml import MAX_FORCE, MAX_NOISE_POWER, Key, Keyed, read_table
from momobs_jax.robots.robot import Robot
from momobs_jax.robots.scene import with_obstacle
from momobs_jax.sim import profiles
from momobs_jax.sim.simulate import Disturbance, Reference, default_controller, hold_reference

_POS: dict[str, Any] = {"low": 0, "low_open": True}
#: every scenario key: kind, range, and each type's default
KEYS = {
    "name": Key("string", None),
    "type": Key("string", None),
    "noise_power": Key("number", None, low=0, high=MAX_NOISE_POWER),
    "t0": Key("number", None, time=True),
    "amplitude": Key("number", None, low=-MAX_FORCE, high=MAX_FORCE),
    "freq": Key("number", None, **_POS, high=1e3),
    "width": Key("number", None, **_POS),
    "joint": Key("name", None),
    "peak": Key("number", None, low=-MAX_FORCE, high=MAX_FORCE),
    "duration": Key("number", None, **_POS),
    "direction": Key("vector3", None),
    "body": Key("string", None),
    "site": Key("string", None),
    "contact_t0": Key("number", None, time=True),
    "force": Key("number", None, **_POS, high=MAX_FORCE),
    "ramp": Key("number", None, **_POS),
    "press_direction": Key("vector3", None),
    "radius": Key("number", None, **_POS),
}
_IMPACT = {"peak": 30.0, "duration": 0.02, "t0": 0.45, "direction": (-1.0, 0.0, 0.0),
           "body": None, "site": None}  # fmt: skip
_PRESS = {"force": 20.0, "ramp": 0.3, "press_direction": (0.0, 0.0, -1.0), "radius": 0.04,
          "body": None, "site": None}  # fmt: skip
#: type -> its keys and their defaults (besides name, type, noise_power)
TYPES: dict[str, dict] = {
    "free": {},
    "joint_sine": {"amplitude": 5.0, "freq": 2.0, "joint": 0, "t0": 0.0},
    "joint_bump": {"amplitude": 5.0, "width": 0.2, "joint": 0, "t0": 0.3},
    "impact": _IMPACT,
    "contact": {"t0": 0.7, **_PRESS},
    "impact_contact": {**_IMPACT, "contact_t0": 0.7, **_PRESS},
}
COMMON = {"name", "type", "noise_power"}
#: gap between the sphere and the robot at the reference pose (m): touching, not pressed
GAP = 1e-5


@dataclasses.dataclass(frozen=True)
class ScenarioConfig(Keyed):
    """A checked scenario: its type's parameters filled in (others None); ``joint`` is an
    index, ``body`` a body name (the site's body when ``site`` is given). The
    parameters are typed ``Any``: each is a number, a tuple or a name where its type uses
    it, else None."""

    name: str
    type: str
    noise_power: Any = None
    t0: Any = None
    amplitude: Any = None
    freq: Any = None
    width: Any = None
    joint: Any = None
    peak: Any = None
    duration: Any = None
    direction: Any = None
    body: Any = None
    site: Any = None
    contact_t0: Any = None
    force: Any = None
    ramp: Any = None
    press_direction: Any = None
    radius: Any = None

    def first_event(self) -> float:
        """When the first external force starts (inf for ``free``)."""
        times = [t for t in (self.t0, self.contact_t0) if t is not None]
        return min(times) if times else np.inf

    def press_t0(self) -> float | None:
        """When the press starts (None: no press)."""
        if self.type == "contact":
            return self.t0
        return self.contact_t0 if self.type == "impact_contact" else None

    def as_json(self) -> dict:
        return {k: v for k, v in self.as_dict().items() if v is not None}


def _bodies(m) -> list[str]:
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody)]


def _depth(m, b: int) -> int:
    d = 0
    while b:
        b = int(m.body_parentid[b])
        d += 1
    return d


def _collides(m, b: int) -> bool:
    return any(int(m.geom_bodyid[g]) == b and m.geom_contype[g] & 1 for g in range(m.ngeom))


def default_body(robot: Robot, geometry: bool = False) -> str:
    """The last body of the kinematic chain that is not a finger (the deepest body whose
    name has no "finger"; ties: the last); with ``geometry``, the deepest with collision
    geoms. ``ValueError`` listing the bodies if there is none."""
    m = robot.mj_model
    names = _bodies(m)
    candidates = [
        b for b in range(1, m.nbody)
        if "finger" not in names[b].lower() and (not geometry or _collides(m, b))
    ]  # fmt: skip
    if not candidates:
        what = "with collision geometry (contype 1) " if geometry else ""
        raise ValueError(f"{robot.name}: no body {what}to act on; give body = one of {names[1:]}")
    return names[max(candidates, key=lambda b: (_depth(m, b), b))]


def check_scenario(raw, i: int, robot: Robot, duration: float, where: str, error):
    """One ``[[scenarios]]`` table (``i``: its index) checked for ``robot`` and a study of
    ``duration`` s; raises ``error`` naming the key."""
    if not isinstance(raw, dict):
        raise error(f"{where}: [[scenarios]][{i}] must be a table")
    kind = raw.get("type")
    if kind not in TYPES:
        raise error(f"{where}: [[scenarios]][{i}] type {kind!r} is not one of {sorted(TYPES)}")
    keys = {k: KEYS[k] for k in sorted(COMMON | set(TYPES[kind]))}
    name = raw.get("name", f"{kind}{i}")
    if not isinstance(name, str) or not name:
        raise error(f"{where}: [[scenarios]][{i}] name must be a non-empty string")
    label = f"[[scenarios]][{i}] '{name}'"
    values = read_table(raw, keys, where, f"{label} ({kind})", error, duration=duration)
    values = {k: v for k, v in values.items() if v is not None}
    values = {**TYPES[kind], **values, "name": name}
    at = f"{where}: {label}"
    m = robot.mj_model
    if "joint" in values:
        values["joint"] = _joint_index(robot, values["joint"], at, error)
    if kind in ("impact", "impact_contact") and values["duration"] >= duration:
        raise error(f"{at} duration must be shorter than the study's {duration:g} s")
    if "body" in values:
        if values.get("site") is not None:
            try:
                sid = robot.site_id(values["site"])
            except ValueError as err:
                raise error(f"{at} site: {err}") from None
            body = _bodies(m)[int(m.site_bodyid[sid])]
            if values.get("body") not in (None, body):
                raise error(
                    f"{at}: site '{values['site']}' is on body '{body}', not "
                    f"'{values['body']}'; give one of body or site"
                )
            values["body"] = body
        elif values.get("body") is not None:
            try:
                robot.body_id(values["body"])
            except ValueError as err:
                raise error(f"{at} body: {err}") from None
        else:
            try:
                values["body"] = default_body(robot, geometry=kind != "impact")
            except ValueError as err:
                raise error(f"{at}: {err}") from None
    sc = ScenarioConfig(**values)
    if sc.press_t0() is not None:
        b = robot.body_id(sc.body)
        if not _collides(m, b):
            raise error(
                f"{at}: body '{sc.body}' has no collision geometry to press with; give body = "
                f"one with geoms (contype 1), e.g. '{_safe_default(robot)}'"
            )
        push = _press_torque(robot, sc)
        if not np.linalg.norm(push) > 1e-9:
            raise error(
                f"{at}: press_direction {list(sc.press_direction)} moves no joint of "
                f"{robot.name} at body '{sc.body}'; choose a direction its joints can push along"
            )
    return sc


def _safe_default(robot: Robot) -> str:
    try:
        return default_body(robot, geometry=True)
    except ValueError:
        return "?"


def _joint_index(robot: Robot, joint, at: str, error) -> int:
    names = list(robot.joint_names)
    if isinstance(joint, str):
        if joint not in names:
            raise error(
                f"{at} joint '{joint}' is not a joint of {robot.name}; its joints are {names}"
            )
        return names.index(joint)
    if joint > robot.nv - 1:
        raise error(f"{at} joint must be >= 0 and <= {robot.nv - 1}, got {joint}")
    return int(joint)


class BuiltScenario(NamedTuple):
    """A scenario made concrete for one robot and duration: the plant (with the obstacle
    for a press), the reference, the external forces, and when each event happens."""

    name: str
    plant: Robot
    reference: Reference
    disturbance: Disturbance
    wrench_body: str | None
    noise_power: float
    event_t0: float  # when the first external force starts (inf for "free")
    impact: tuple | None = None  # (t0, t1) of the impact
    press: tuple | None = None  # (t0, t1) of the press's ramp; held from t1 on


def _pose_data(robot: Robot):
    m = robot.mj_model
    d = mujoco.MjData(m)
    if m.nkey:
        mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    return d


def reference_pose(robot: Robot) -> np.ndarray:
    """The pose every scenario holds: the model's first keyframe, else ``q = 0``."""
    return robot.mj_model.key_qpos[0].copy() if robot.mj_model.nkey else np.zeros(robot.nv)


def _point(robot: Robot, sc: ScenarioConfig, d) -> np.ndarray:
    """The scenario's point at the reference pose: the site, else the body's centre of mass."""
    if sc.site is not None:
        return d.site_xpos[robot.site_id(sc.site)].copy()
    return d.xipos[robot.body_id(sc.body)].copy()


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _press_torque(robot: Robot, sc: ScenarioConfig) -> np.ndarray:
    """``J^T n`` (N·m per N of press) at the scenario's point and reference pose."""
    m = robot.mj_model
    d = _pose_data(robot)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jac(m, d, jacp, None, _point(robot, sc, d), robot.body_id(sc.body))
    return jacp.T @ _unit(sc.press_direction)


def _obstacle_scene(robot: Robot, sc: ScenarioConfig) -> Robot:
    """The robot and a sphere placed along ``press_direction`` from the scenario's point so
    that, at the reference pose, the nearest robot geom is :data:`GAP` away; its contact is
    compliant (time constant ``max(0.02, 2 dt)``, critically damped; MuJoCo recommends a
    time constant of at least twice the timestep) and overrides the links' own."""
    d = _pose_data(robot)
    p, n = _point(robot, sc, d), _unit(sc.press_direction)
    plant = with_obstacle(robot, p + 10.0 * n, sc.radius)
    m = plant.mj_model
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "obstacle")
    m.geom_solref[gid] = [max(0.02, 2 * robot.dt), 1.0]
    m.geom_solimp[gid] = [0.9, 0.95, 0.001, 0.5, 2.0]
    m.geom_priority[gid] = 1  # its solref/solimp/friction, not a mix with the link's
    dm = mujoco.MjData(m)
    dm.qpos[:] = d.qpos
    others = [g for g in range(m.ngeom) if g != gid and m.geom_contype[g] & m.geom_conaffinity[gid]]

    def gap(s):
        m.geom_pos[gid] = p + s * n
        mujoco.mj_kinematics(m, dm)
        fromto = np.zeros(6)
        return min(mujoco.mj_geomDistance(m, dm, gid, g, 10.0, fromto) for g in others)

    lo, hi = 0.0, 2.0
    if gap(lo) >= GAP:  # the point is outside the geometry: start from the sphere's radius
        lo = -sc.radius
    for _ in range(60):  # bisection on the distance of the sphere from the point
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) < GAP else (lo, mid)
    m.geom_pos[gid] = p + hi * n
    return plant.with_model(m)


def _press_reference(plant: Robot, sc: ScenarioConfig, t: np.ndarray, q0) -> Reference:
    """Hold ``q0``, then offset the reference by ``s(t) Kp^-1 J^T n F`` (``s`` a quintic
    ramp 0 -> 1 over ``ramp`` s): the PD controller pushes the body with a force that rises
    smoothly to ``F`` while the sphere holds it."""
    kp = np.asarray(default_controller(plant).kp)
    dq = _press_torque(plant, sc) * sc.force / kp
    t0, ramp = sc.press_t0(), sc.ramp
    s = np.clip((t - t0) / ramp, 0.0, 1.0)
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / ramp
    return Reference(jnp.asarray(q0 + shape[:, None] * dq), jnp.asarray(dshape[:, None] * dq))


def build(robot: Robot, sc: ScenarioConfig, duration: float, default_noise: float):
    """Scenario ``sc`` of ``duration`` seconds on ``robot``."""
    if not isinstance(sc, ScenarioConfig):  # a plain table (scripts): checked first
        sc = check_scenario(sc, 0, robot, duration, "scenario", ValueError)
    kind = sc.type
    n = int(round(duration / robot.dt))
    t = np.arange(n) * robot.dt
    joint_torque = np.zeros((n, robot.nv))
    wrench = np.zeros((n, 6))
    q0 = reference_pose(robot)
    plant, body, impact, press = robot, None, None, None
    reference = hold_reference(jnp.asarray(q0), n)
    if kind == "joint_sine":
        profile = np.asarray(profiles.sine(t - sc.t0, sc.amplitude, sc.freq))
        joint_torque[:, sc.joint] = np.where(t >= sc.t0, profile, 0.0)
    elif kind == "joint_bump":
        joint_torque[:, sc.joint] = np.asarray(
            profiles.smooth_bump(t, sc.t0, sc.width, sc.amplitude)
        )
    if kind in ("impact", "impact_contact"):
        force = np.asarray(profiles.padded_impact(t, sc.t0, sc.duration, sc.peak))[:, None]
        force = force * _unit(sc.direction)
        wrench[:, :3] = force
        if sc.site is not None:  # xfrc_applied acts at the centre of mass: add the moment
            d = _pose_data(robot)
            r = _point(robot, sc, d) - d.xipos[robot.body_id(sc.body)]
            wrench[:, 3:] = np.cross(r, force)
        body, impact = sc.body, (sc.t0, sc.t0 + sc.duration)
    if sc.press_t0() is not None:
        plant = _obstacle_scene(robot, sc)
        reference = _press_reference(plant, sc, t, q0)
        press = (sc.press_t0(), sc.press_t0() + sc.ramp)
    return BuiltScenario(
        name=sc.name,
        plant=plant,
        reference=reference,
        disturbance=Disturbance(jnp.asarray(joint_torque), jnp.asarray(wrench)),
        wrench_body=body,
        noise_power=float(default_noise if sc.noise_power is None else sc.noise_power),
        event_t0=float(sc.first_event()),
        impact=impact,
        press=press,
    )
