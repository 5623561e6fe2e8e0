"""The model's own actuators, as the simulator drives them (docs/dynamics.md, actuation).

Supported: actuators on a hinge or slide joint (``joint`` transmission, any gear; on a
floating-base robot too, whose free and ball joints carry none) whose force is affine in
the control, ``f = gain ctrl + b0 + b1 L + b2 L'`` with ``L = gear q`` (MuJoCo's
``<motor>``, ``<position>``, ``<velocity>``, ``<general>`` with ``gaintype="fixed"`` and
``biastype="none"|"affine"``), with no activation dynamics or an integrator
(``<intvelocity>``). One actuator per joint. Anything else (tendon, site or slider-crank
transmissions, muscles, filters, affine gains, user dynamics) is refused with the
actuator's name: remove the actuators (``load_robot(..., actuation="torque")``) to drive
the joints with the library's torque controller instead.

In joint space an actuator is a servo with stiffness ``kp = -b1 gear^2`` and damping
``kv = -b2 gear^2`` around its set-point: a ``<position>`` servo has ``kp > 0``, a
``<velocity>`` servo ``kv > 0``, a ``<motor>`` neither.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np


class Servos(NamedTuple):
    """The actuators as joint servos; numpy arrays, ``(nu,)`` unless stated."""

    dof: np.ndarray  # int, the joint (dof) each actuator drives
    gear: np.ndarray
    gain: np.ndarray
    bias: np.ndarray  # (nu, 3): b0, b1, b2
    integrator: np.ndarray  # bool: activation integrates ctrl (intvelocity)
    kp: np.ndarray  # (nv,) joint-space stiffness of the servo on each joint (0 if none)
    kv: np.ndarray  # (nv,) joint-space damping of the servo on each joint
    driven: np.ndarray  # (nv,) bool: the joint has an actuator
    qadr: np.ndarray  # int, the joint's position (qpos) address: dof != qadr after a quaternion


def _name(m: mujoco.MjModel, i: int) -> str:
    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"actuator #{i}"


def servos(m: mujoco.MjModel, robot_name: str = "robot") -> Servos:
    """The model's actuators as servos; ``ValueError`` naming the first unsupported one."""
    nu, nv = m.nu, m.nv
    joint_trn = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))
    dyn_ok = (int(mujoco.mjtDyn.mjDYN_NONE), int(mujoco.mjtDyn.mjDYN_INTEGRATOR))
    bias_ok = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))
    fix = "; load it with actuation='torque' to drive the joints with the library's controller"
    dof = np.zeros(nu, int)
    for i in range(nu):
        what = None
        if int(m.actuator_trntype[i]) not in joint_trn:
            what = f"transmission {mujoco.mjtTrn(m.actuator_trntype[i]).name}"
        elif int(m.actuator_dyntype[i]) not in dyn_ok:
            what = f"dynamics {mujoco.mjtDyn(m.actuator_dyntype[i]).name}"
        elif int(m.actuator_gaintype[i]) != int(mujoco.mjtGain.mjGAIN_FIXED):
            what = f"gain {mujoco.mjtGain(m.actuator_gaintype[i]).name}"
        elif int(m.actuator_biastype[i]) not in bias_ok:
            what = f"bias {mujoco.mjtBias(m.actuator_biastype[i]).name}"
        elif m.actuator_gainprm[i, 0] == 0:
            what = "a zero gain (its ctrl moves nothing)"
        elif np.any(m.actuator_gear[i, 1:] != 0):
            what = "a gear with more than one component"
        elif int(m.jnt_type[m.actuator_trnid[i, 0]]) not in (
            int(mujoco.mjtJoint.mjJNT_HINGE),
            int(mujoco.mjtJoint.mjJNT_SLIDE),
        ):
            joint = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0])
            kind = mujoco.mjtJoint(m.jnt_type[m.actuator_trnid[i, 0]]).name[6:].lower()
            what = f"a {kind} joint ('{joint}'), not a hinge or slide"
        if what is not None:
            raise ValueError(
                f"{robot_name}: actuator '{_name(m, i)}' has {what}, which the simulator does not "
                f"support (joint transmissions with affine force only){fix}"
            )
        dof[i] = m.jnt_dofadr[m.actuator_trnid[i, 0]]
    seen: dict[int, int] = {}
    for i, j in enumerate(dof.tolist()):
        if j in seen:
            raise ValueError(
                f"{robot_name}: actuators '{_name(m, seen[j])}' and '{_name(m, i)}' drive the "
                f"same joint; the simulator supports one actuator per joint{fix}"
            )
        seen[j] = i
    gear = m.actuator_gear[:, 0].copy()
    affine = m.actuator_biastype == int(mujoco.mjtBias.mjBIAS_AFFINE)
    bias = np.where(affine[:, None], m.actuator_biasprm[:, :3], 0.0)
    kp, kv, driven = np.zeros(nv), np.zeros(nv), np.zeros(nv, bool)
    kp[dof] = -bias[:, 1] * gear**2
    kv[dof] = -bias[:, 2] * gear**2
    driven[dof] = True
    return Servos(
        dof=dof,
        gear=gear,
        gain=m.actuator_gainprm[:, 0].copy(),
        bias=bias,
        integrator=m.actuator_dyntype == int(mujoco.mjtDyn.mjDYN_INTEGRATOR),
        kp=kp,
        kv=kv,
        driven=driven,
        qadr=m.jnt_qposadr[m.actuator_trnid[:, 0]].copy() if nu else np.zeros(0, int),
    )


def set_points(s: Servos, tau_des, q_ref, qd_ref):
    """The controls that make each actuator apply ``tau_des`` (joint torque) at the reference
    state: ``ctrl = (tau_des / gear - b0 - b1 gear q_ref - b2 gear qd_ref) / gain`` (for an
    integrator actuator, the activation to reach). Its own stiffness and damping then act
    on the error from the reference. Works on numpy or JAX arrays: ``q_ref`` ``(nq,)``
    (``qpos``), ``tau_des`` and ``qd_ref`` ``(nv,)``."""
    g = s.gear
    q, qd = q_ref[s.qadr], qd_ref[s.dof]
    return (
        tau_des[s.dof] / g - s.bias[:, 0] - s.bias[:, 1] * g * q - s.bias[:, 2] * g * qd
    ) / s.gain
