"""``simulate``: one closed-loop run, on MJX or on MuJoCo's C library.

The loop itself, its types and its checks are :mod:`momobs_jax.sim.loop` (MJX, the module
docstring there says what it simulates and records); :mod:`momobs_jax.sim.native` runs the
same loop on MuJoCo's C threads. This module chooses between them for one call and re-exports
the loop's public names, so ``from momobs_jax.sim.simulate import Noise`` keeps working.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.robots.robot import Robot
from momobs_jax.sim import native
from momobs_jax.sim.loop import (
    FRICTION_LOSS,
    NO_FRICTION,
    NO_NOISE,
    PAPER_NOISE,
    Controller,
    Disturbance,
    Friction,
    GroundTruth,
    Noise,
    Reference,
    Trajectory,
    _check_finite_run,
    _is_traced,
    _simulate,
    check_run,
    colliding_meshes,
    default_controller,
    hold_reference,
    loop_radius,
    no_disturbance,
    sinusoid_reference,
    smooth_move_reference,
)

SIMULATORS = ("auto", "mjx", "mujoco")
#: MJX on a CPU, per colliding mesh geom and step (s): 0.25 s per step measured for a Panda's
#: ten mesh geoms with contacts (docs/environment.md)
MESH_STEP_SECONDS = 0.025


class SimulationWarning(UserWarning):
    """A simulation that will run far slower than it needs to; the message says what to do."""


def _use_c(plant, simulator, *arrays) -> bool:
    """Whether this call runs on MuJoCo C (module docstring of ``simulate``'s argument)."""
    if simulator == "mjx":
        return False
    traced = any(_is_traced(x) for x in jax.tree.leaves(arrays))
    if simulator == "mujoco":
        if traced:
            raise ValueError("simulator='mujoco' runs eagerly: call simulate outside jit/vmap, "
                             "or use simulator='mjx'")  # fmt: skip
        return True
    if traced or jax.default_backend() != "cpu":
        return False
    scalars = all(np.ndim(x) == 0 for x in jax.tree.leaves(arrays[-3:-1]))  # noise, friction
    try:
        native.check_native(plant)
        if native.available() and scalars:
            return True
        why = "no C compiler for MuJoCo's C path" if scalars else "per-joint noise or friction"
    except native.NativeUnavailable as err:
        why = str(err)
    meshes = colliding_meshes(plant)
    if meshes == 0:
        return False  # MJX, at its usual speed
    n = int(np.shape(arrays[0].q)[0])
    per_step = MESH_STEP_SECONDS * meshes
    warnings.warn(
        f"simulate: {plant.name} has {meshes} colliding mesh geoms; MJX on a CPU takes about "
        f"{per_step:.2g} s per step with them, {per_step * n:.0f} s for these {n} steps "
        f"({why}): use momobs_jax.with_contact_geometry(robot, "
        "'primitives') for capsules (about 1000x faster), or run on a GPU",
        SimulationWarning,
        stacklevel=3,
    )
    return False


def _simulate_c(plant, reference, disturbance, key, controller, noise, friction, wrench_body,
                friction_loss) -> Trajectory:  # fmt: skip
    """One seed on MuJoCo's C library, in the model's float type."""
    traj, _ = native.simulate_batch(
        plant, reference, disturbance, jnp.asarray(key)[None], controller=controller,
        noise=noise, friction=friction, wrench_body=wrench_body, friction_loss=friction_loss,
    )  # fmt: skip
    dtype = jnp.result_type(plant.model.body_mass)
    return jax.tree.map(
        lambda x: jnp.asarray(np.asarray(x)[0], dtype if np.issubdtype(np.asarray(x).dtype,
                                                                       np.floating) else None),
        traj,
    )  # fmt: skip


def simulate(
    plant: Robot,
    reference: Reference,
    disturbance: Disturbance,
    key: jax.Array,
    *,
    controller: Controller | None = None,
    noise: Noise = NO_NOISE,
    friction: Friction = NO_FRICTION,
    wrench_body: str | None = None,
    friction_loss: str = "apart",
    simulator: str = "auto",
) -> Trajectory:
    """Simulate the plant following ``reference`` under ``disturbance``; see the module doc.

    Pure in its array arguments: ``jax.vmap`` over ``disturbance``, ``key``, ``noise``,
    ``friction`` or ``reference`` runs many scenarios and seeds at once (one compile).

    Args:
      plant: the simulated robot (e.g. ``with_obstacle(load_robot("arm7"), ...)``); its
        ``opt.timestep`` is the sample period. Its own actuators, if any, drive their joints
        (``robots/actuators.py``: joint transmissions with affine force; others are refused
        with their name; ``load_robot(..., actuation="torque")`` removes them).
      reference: ``(T, n)`` positions and velocities to follow; ``q[0]``, ``qd[0]`` is the
        initial state.
      disturbance: external joint torques ``(T, n)`` and a wrench ``(T, 6)``.
      key: PRNG key of the measurement noise.
      controller: PD gains; :func:`default_controller` (stability-checked) if None.
      noise, friction: measurement models and unmodelled plant friction.
      wrench_body: body that ``disturbance.wrench`` acts on (at its centre of mass); default
        :attr:`Robot.end_body` (the last link of the arm, the hand on an arm with a gripper).
      friction_loss: where MuJoCo's joint ``frictionloss`` goes: ``"apart"`` (default) only
        in ``truth.friction_loss``, not in ``tau_ext`` (it is the robot's own friction, a
        model error the observer sees, not an external torque); ``"known"``: also added to
        the recorded ``tau`` and ``tau_mes``, as a perfectly identified friction model
        would; ``"external"``: counted in ``tau_ext``.
      simulator: ``"mjx"``, ``"mujoco"`` (MuJoCo's C library,
        :func:`momobs_jax.sim.native.simulate_batch` for this one seed: float64, returned in
        the model's float type; eager calls only) or ``"auto"`` (default, as studies choose):
        an eager call on a CPU backend takes the C path where it can run (it is 10-1000x
        faster there than MJX, whose compile alone takes seconds), everything else MJX (under
        ``jit``/``vmap``/``grad``, on an accelerator). Where the C path cannot run a model
        whose mesh geoms collide (MJX's mesh collisions take about 0.025 s per mesh geom and
        step on a CPU: minutes for a published arm), a :class:`SimulationWarning` gives the
        time to expect and names :func:`momobs_jax.with_contact_geometry`.

    Returns:
      a :class:`Trajectory`.

    Raises:
      ValueError: bad shapes or dtypes, unsupported integrator or actuators, and, when
        called outside ``jit``/``vmap``, a state that became non-finite (naming the first
        bad sample and the likely cause).
    """
    check_run(plant, reference, disturbance, friction_loss)
    if simulator not in SIMULATORS:
        raise ValueError(f"simulator must be one of {SIMULATORS}, got {simulator!r}")
    body = plant.end_body_id if wrench_body is None else plant.body_id(wrench_body)
    controller = default_controller(plant) if controller is None else controller
    if _use_c(plant, simulator, reference, disturbance, key, noise, friction, controller):
        return _simulate_c(plant, reference, disturbance, key, controller, noise, friction,
                           wrench_body, friction_loss)  # fmt: skip
    traj = _simulate(
        plant, reference, disturbance, key, controller, noise, friction, body, friction_loss
    )
    if not _is_traced(traj.qd):
        _check_finite_run(plant, traj, controller)
    return traj


__all__ = [
    "FRICTION_LOSS",
    "NO_FRICTION",
    "NO_NOISE",
    "PAPER_NOISE",
    "SIMULATORS",
    "Controller",
    "Disturbance",
    "Friction",
    "GroundTruth",
    "Noise",
    "Reference",
    "SimulationWarning",
    "Trajectory",
    "check_run",
    "colliding_meshes",
    "default_controller",
    "hold_reference",
    "loop_radius",
    "no_disturbance",
    "simulate",
    "sinusoid_reference",
    "smooth_move_reference",
]
