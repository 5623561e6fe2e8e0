"""Rigid-body dynamics of a robot through MuJoCo MJX (docs/dynamics.md), fixed or floating base.

    M(q) v' + C(q, v) v + g(q) = tau + tau_e           (1)
    p = M(q) v                                         (3)
    p' = tau + tau_e + C^T(q, v) v - g(q)              (4)

``q`` is MuJoCo's ``qpos`` (``nq`` numbers: a free joint's position and unit quaternion
``w, x, y, z``, a ball joint's quaternion), ``v`` its ``qvel`` (``nv`` numbers: a free joint's
linear velocity of the body's origin in the world frame, then its angular velocity in the
body's frame; a ball joint's angular velocity in the child body's frame). On hinges and slides
``v = q'``. ``M`` (``nv x nv``) is MuJoCo's joint-space inertia with armature, ``C v + g`` is
``qfrc_bias``, ``g`` is ``qfrc_bias`` at ``v = 0``, and ``C^T v = M' v - C v`` with ``M' v``
one forward-mode JVP of ``M`` along the position rate ``q'(q, v)`` (:meth:`Robot.qpos_rate`,
the time derivative of ``mj_integratePos``), unique for every C with ``M' = C + C^T``; no
Coriolis matrix is formed. Known passive forces (``qfrc_passive``: joint damping, springs,
gravity compensation) belong to the known torque; friction loss is a constraint force and
is *not* modelled.

All functions here are single-sample and vmap-able; :meth:`Robot.observer_input` maps one
over a trajectory.
"""

from __future__ import annotations

import copy
import dataclasses
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax._checks import is_concrete
from momobs_jax._mjx import mjx
from momobs_jax.observers.inputs import ObserverInput

#: the shortest trajectory :meth:`Robot.trajectory_terms` compiles for (shorter ones are padded)
TERMS_BUCKET = 1024

_FREE, _BALL = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
_SUPPORTED_JOINTS = {
    _FREE: "free",
    _BALL: "ball",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
}


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A robot with hinge, slide, ball and free joints (a fixed or a floating base), its
    dynamics evaluated by MJX.

    A pytree: ``model`` (the ``mjx.Model``) is its one leaf-holding field, so a robot can be
    passed through ``jit`` and its parameters perturbed and vmapped.

    Attributes:
      name: a label (model name or file).
      mj_model: the ``mujoco.MjModel`` (for the C library and for simulation set-up).
      model: the ``mjx.Model`` placed on the default device (its dtype is float64 only if
        float64 was enabled when the robot was loaded).
      source: the model's file path or XML text; empty if unknown.
      spec: the ``mujoco.MjSpec`` the model was compiled from (or None): model edits
        (``momobs_jax.robots.edit``) start from a copy of it with the compiled model's
        current values copied back, so edits compose whatever the robot came from.
    """

    name: str
    mj_model: mujoco.MjModel
    model: mjx.Model
    source: str = ""
    spec: mujoco.MjSpec | None = None

    @staticmethod
    def from_mj_model(
        mj_model: mujoco.MjModel,
        name: str = "robot",
        source: str = "",
        spec: mujoco.MjSpec | None = None,
    ) -> Robot:
        """Wrap an ``MjModel`` (and the ``MjSpec`` it was compiled from, if known);
        ``ValueError`` naming any joint of a type MuJoCo added after free, ball, slide and
        hinge."""
        bad = [
            (mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint #{j}", t)
            for j, t in enumerate(mj_model.jnt_type.tolist())
            if t not in _SUPPORTED_JOINTS
        ]
        if bad:
            names = ", ".join(f"'{n}' (type {t})" for n, t in bad)
            raise ValueError(
                f"{name}: unsupported joint(s) {names}; momobs-jax supports free, ball, slide "
                "and hinge joints"
            )
        if mj_model.nv == 0:
            raise ValueError(f"{name}: the model has no degrees of freedom")
        # on this process's device: MJX's default is jax.devices()[0], another process's
        # device under jax.distributed
        model = _put_model(mj_model, name)
        return Robot(name=name, mj_model=mj_model, model=model, source=source, spec=spec)

    @staticmethod
    def from_spec(spec: mujoco.MjSpec, name: str | None = None, source: str = "") -> Robot:
        """Compile an ``MjSpec`` into a robot that keeps the spec for later edits."""
        return Robot.from_mj_model(spec.compile(), name or spec.modelname or "robot", source, spec)

    def with_model(self, mj_model: mujoco.MjModel, name: str | None = None) -> Robot:
        """The same robot (name, source, spec) with another compiled ``MjModel`` of the same
        structure (e.g. with edited parameters: they are copied back into the spec by the
        next MjSpec edit)."""
        return Robot.from_mj_model(mj_model, name or self.name, self.source, self.spec)

    # --- sizes and names -------------------------------------------------------------
    @property
    def nv(self) -> int:
        """Number of degrees of freedom: the size of ``v`` (``qvel``), of ``p``, ``beta``,
        ``tau`` and of ``M``'s rows; a free joint has 6, a ball joint 3."""
        return int(self.mj_model.nv)

    @property
    def nq(self) -> int:
        """Size of ``q`` (``qpos``): ``nv`` plus one per free or ball joint (quaternions)."""
        return int(self.mj_model.nq)

    @property
    def floating_base(self) -> bool:
        """Whether the model has a free joint (a floating base: its six dofs, in MuJoCo's
        convention, are the base's world-frame linear and body-frame angular velocity;
        docs/dynamics.md)."""
        return bool(np.isin(self.mj_model.jnt_type, (_FREE,)).any())

    @property
    def _quaternions(self) -> bool:
        """Whether a free or ball joint holds a quaternion (``nq != nv``: ``q`` is not the
        integral of ``v``; see :meth:`qpos_rate` and :meth:`integrate`)."""
        return self.nq != self.nv

    @property
    def joint_names(self) -> tuple[str, ...]:
        m = self.mj_model
        return tuple(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}" for j in range(m.njnt)
        )

    @property
    def dt(self) -> float:
        """The model's simulation timestep (``opt.timestep``), seconds."""
        return float(self.mj_model.opt.timestep)

    @property
    def end_body(self) -> str:
        """Name of :attr:`end_body_id` (``body<i>`` if it has none)."""
        b = self.end_body_id
        return mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"

    @property
    def end_body_id(self) -> int:
        """Id of the body a tool or a load sits on: walking from the base, the last body of the
        unbranched chain of bodies with joints below them. The walk stops before a branching,
        so on an arm with a gripper it is the hand, not a finger; on a serial arm, the last
        link. ``ValueError`` if the base itself branches (several robots in one model)."""
        m = self.mj_model
        has_dof = m.body_dofnum.astype(bool).copy()
        for b in range(m.nbody - 1, 0, -1):  # children come after their parents
            has_dof[m.body_parentid[b]] |= has_dof[b]
        b = 0
        while True:
            kids = [c for c in range(1, m.nbody) if m.body_parentid[c] == b and has_dof[c]]
            if len(kids) != 1:
                break
            b = kids[0]
        if b == 0:
            raise ValueError(
                f"{self.name}: several chains start at the world; name the body (wrench_body=)"
            )
        return b

    def body_id(self, name: str) -> int:
        """Id of a body by name; ``ValueError`` listing the bodies if there is none."""
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            bodies = [
                mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, b)
                for b in range(1, self.mj_model.nbody)
            ]
            raise ValueError(f"{self.name} has no body '{name}'; its bodies are {bodies}")
        return i

    def site_id(self, name: str) -> int:
        """Id of a site by name; ``ValueError`` listing the sites if there is none."""
        i = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, name)
        if i < 0:
            sites = [
                mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, s)
                for s in range(self.mj_model.nsite)
            ]
            raise ValueError(f"{self.name} has no site '{name}'; its sites are {sites}")
        return i

    # --- single-sample dynamics ------------------------------------------------------
    def _data(self, q, qd=None):
        q = jnp.asarray(q)
        d = mjx.make_data(self.model)
        d = d.replace(qpos=q.astype(d.qpos.dtype))
        if qd is not None:
            d = d.replace(qvel=jnp.asarray(qd).astype(d.qvel.dtype))
        d = mjx.kinematics(self.model, d)
        return mjx.com_pos(self.model, d)

    def mass_matrix(self, q):
        """``(nv, nv)`` joint-space inertia ``M(q)``, armature included; ``q`` is ``(nq,)``."""
        d = mjx.crb(self.model, self._data(q))
        return mjx.full_m(self.model, d).astype(jnp.result_type(q))

    def bias(self, q, qd):
        """``(nv,)`` ``C(q, v) v + g(q)``: MuJoCo's ``qfrc_bias``."""
        d = mjx.com_vel(self.model, self._data(q, qd))
        return mjx.rne(self.model, d).qfrc_bias.astype(jnp.result_type(q))

    def gravity(self, q):
        """``(nv,)`` gravity torque ``g(q)`` (``qfrc_bias`` at ``v = 0``)."""
        q = jnp.asarray(q)
        return self.bias(q, jnp.zeros(self.nv, jnp.result_type(q)))

    def coriolis_transpose(self, q, qd):
        """``(nv,)`` ``C(q, v)^T v = M' v - C v`` (see :meth:`terms`)."""
        return self.terms(q, qd).coriolis_transpose

    def passive(self, q, qd):
        """``(nv,)`` MuJoCo's ``qfrc_passive``: joint springs, damping, gravity compensation."""
        d = mjx.com_vel(self.model, self._data(q, qd))
        if self.model.ntendon:
            d = mjx.tendon(self.model, d)
        return mjx.passive(self.model, d).qfrc_passive.astype(jnp.result_type(q))

    def mass_matrix_dot_qd(self, q, qd):
        """``(nv,)`` ``M'(q, v) v`` with ``M' = d/dt M(q(t))`` along ``q' = qpos_rate(q, v)``
        (a JVP of ``M``; ``dM/dq . v`` on hinges and slides)."""
        return self.terms(q, qd).mass_matrix_dot_qd

    def qpos_rate(self, q, qd):
        """``(nq,)`` the time derivative ``q'`` of the positions ``q`` (``(nq,)``) moving at the
        velocity ``v = qd`` (``(nv,)``): the derivative of :meth:`integrate` at ``dt = 0``.

        Hinges and slides: ``q' = v``. A free joint: position rate = its linear velocity
        (world frame, of the body's origin), quaternion rate ``q' = 1/2 quat * (0, w)`` with
        ``w`` its angular velocity in the body's frame (MuJoCo's ``qvel``); a ball joint: the
        same quaternion rate."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        dtype = jnp.result_type(q, qd)
        if not self._quaternions:
            return qd.astype(dtype)
        parts = []
        for t, a, v in self._joint_addresses():
            if t == _FREE:
                parts += [qd[v : v + 3], _quat_rate(q[a + 3 : a + 7], qd[v + 3 : v + 6])]
            elif t == _BALL:
                parts.append(_quat_rate(q[a : a + 4], qd[v : v + 3]))
            else:
                parts.append(qd[v : v + 1])
        return jnp.concatenate([x.astype(dtype) for x in parts])

    def _joint_addresses(self):
        """``(type, qpos address, qvel address)`` of each joint, in the order of ``qpos``."""
        m = self.mj_model
        return zip(m.jnt_type.tolist(), m.jnt_qposadr.tolist(), m.jnt_dofadr.tolist(), strict=True)

    def integrate(self, q, qd, dt):
        """``(nq,)`` the positions after moving at ``v = qd`` for ``dt`` seconds: MuJoCo's
        ``mj_integratePos`` (``q + dt v`` on hinges and slides; a free joint's position
        ``+ dt`` times its world-frame linear velocity; quaternions ``quat * exp(dt w / 2)``,
        normalised, with ``w`` in the body's frame)."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        dtype = jnp.result_type(q, qd, dt)
        if not self._quaternions:
            return (q + dt * qd).astype(dtype)
        parts = []
        for t, a, v in self._joint_addresses():
            if t == _FREE:
                parts += [
                    q[a : a + 3] + dt * qd[v : v + 3],
                    _quat_integrate(q[a + 3 : a + 7], qd[v + 3 : v + 6], dt),
                ]
            elif t == _BALL:
                parts.append(_quat_integrate(q[a : a + 4], qd[v : v + 3], dt))
            else:
                parts.append(q[a : a + 1] + dt * qd[v : v + 1])
        return jnp.concatenate([x.astype(dtype) for x in parts])

    def difference(self, q1, q2, dt=1.0):
        """``(nv,)`` the velocity that moves ``q1`` to ``q2`` (``(nq,)`` each) in ``dt``
        seconds: MuJoCo's ``mj_differentiatePos``, the inverse of :meth:`integrate`
        (``(q2 - q1)/dt`` on hinges and slides; quaternions by the rotation vector of
        ``conj(quat1) * quat2``, in the body's frame, the shorter way round). A position
        error on a floating base, or a velocity from measured positions."""
        q1, q2 = jnp.asarray(q1), jnp.asarray(q2)
        dtype = jnp.result_type(q1, q2, dt)
        if not self._quaternions:
            return ((q2 - q1) / dt).astype(dtype)
        parts = []
        for t, a, _ in self._joint_addresses():
            if t == _FREE:
                parts += [
                    (q2[a : a + 3] - q1[a : a + 3]) / dt,
                    _quat_difference(q1[a + 3 : a + 7], q2[a + 3 : a + 7]) / dt,
                ]
            elif t == _BALL:
                parts.append(_quat_difference(q1[a : a + 4], q2[a : a + 4]) / dt)
            else:
                parts.append((q2[a : a + 1] - q1[a : a + 1]) / dt)
        return jnp.concatenate([x.astype(dtype) for x in parts])

    def jacobian(self, q, body: int, point=None):
        """``(6, nv)`` Jacobian ``[J_p; J_r]`` of a point on ``body`` (world frame).

        ``point`` is the world-frame point (default: the body's centre of mass)."""
        d = self._data(q)
        point = d.xipos[body] if point is None else point
        jacp, jacr = mjx.jac(self.model, d, point, body)
        return jnp.concatenate([jacp.T, jacr.T]).astype(jnp.result_type(q))

    def site_jacobian(self, q, site: int):
        """``(6, nv)`` Jacobian of a site's origin, and the site's world position ``(3,)``."""
        d = self._data(q)
        pos = d.site_xpos[site]
        jacp, jacr = mjx.jac(self.model, d, pos, self.model.site_bodyid[site])
        return jnp.concatenate([jacp.T, jacr.T]).astype(jnp.result_type(q)), pos

    def momentum(self, q, qd):
        """``(nv,)`` generalised momentum ``p = M(q) v`` (eq. 3)."""
        return self.mass_matrix(q) @ jnp.asarray(qd)

    def beta(self, q, qd):
        """``(nv,)`` ``beta = C^T v - g`` (docs/dynamics.md)."""
        t = self.terms(q, qd)
        return t.coriolis_transpose - t.gravity

    def terms(self, q, qd) -> RobotTerms:
        """Every term the observers and eq. (9) need at one sample (``q``: ``(nq,)``,
        ``qd``: ``(nv,)``).

        ``M`` and ``M' v`` come from one forward-mode JVP of ``M`` along the position rate
        ``q' = qpos_rate(q, v)`` (``= v`` on a fixed base), ``C v + g`` and ``g`` from
        MuJoCo's ``rne``, and ``C^T v = M' v - C v`` (the identity ``M' = C + C^T``). On a
        fixed base it equals ``d/dq [1/2 v^T M v]``; with quaternions it does not (``v`` is
        not ``q'``), and ``M' v - C v`` is the one that makes ``p' = tau + tau_e + C^T v - g``
        hold (docs/dynamics.md, "Floating bases")."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)

        def inertia(q_):  # M and the kinematics it came from (their tangents are unused)
            d = self._data(q_, qd)
            return mjx.full_m(self.model, mjx.crb(self.model, d)).astype(q.dtype), d

        rate = self.qpos_rate(q, qd).astype(q.dtype)
        (M, d), (M_dot, _) = jax.jvp(inertia, (q,), (rate,))
        m_dot_qd = M_dot @ qd

        def forces(vel):  # rne (and passive) at v and at 0 in one traced program: less to compile
            dv = mjx.com_vel(self.model, d.replace(qvel=vel.astype(d.qvel.dtype)))
            bias = mjx.rne(self.model, dv).qfrc_bias
            if self.model.ntendon:
                dv = mjx.tendon(self.model, dv)
            return bias, mjx.passive(self.model, dv).qfrc_passive

        (bias, g), (passive, _) = jax.vmap(forces)(jnp.stack([qd, jnp.zeros_like(qd)]))
        bias, g, passive = (x.astype(q.dtype) for x in (bias, g, passive))
        return RobotTerms(M, g, m_dot_qd - (bias - g), passive, m_dot_qd)

    def trajectory_terms(self, q, qd) -> RobotTerms:
        """:meth:`terms` at every sample of ``(T, nq)`` ``q`` and ``(T, nv)`` ``qd`` (fields
        ``(T, ...)``):
        one compiled program per robot, dtype and length bucket, shared by
        :meth:`observer_input` and :func:`momobs_jax.estimate`. Outside ``jit``, ``T`` is
        padded (repeating the last sample) to :data:`TERMS_BUCKET` samples or the next power
        of two above, so that trajectories of similar length reuse one program."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        T = q.shape[0]
        size = max(TERMS_BUCKET, 1 << max(T - 1, 0).bit_length())
        if size == T or T == 0 or not (is_concrete(q) and is_concrete(qd)):
            return _trajectory_terms(self, q, qd)
        pad = ((0, size - T), (0, 0))
        terms = _trajectory_terms(self, jnp.pad(q, pad, mode="edge"), jnp.pad(qd, pad, mode="edge"))
        return jax.tree.map(lambda x: x[:T], terms)

    # --- trajectories ---------------------------------------------------------------
    def check_measurements(self, q, qd, tau) -> None:
        """``ValueError`` unless ``q`` is ``(T, nq)`` and ``qd``, ``tau`` are ``(T, nv)`` for this
        robot, with one ``T``."""
        for name, x, n, what in (
            ("q", q, self.nq, "positions: qpos" if self._quaternions else "joints"),
            ("qd", qd, self.nv, "velocities: qvel" if self._quaternions else "joints"),
            ("tau", tau, self.nv, "generalised forces" if self._quaternions else "joints"),
        ):
            if jnp.ndim(x) != 2 or jnp.shape(x)[1] != n:
                raise ValueError(
                    f"{name} must be (T, {n}) for {self.name} (samples, {what}), got shape "
                    f"{jnp.shape(x)}"
                )
        if not jnp.shape(q)[0] == jnp.shape(qd)[0] == jnp.shape(tau)[0]:
            raise ValueError(
                f"q, qd and tau must have the same number of samples, got {jnp.shape(q)}, "
                f"{jnp.shape(qd)}, {jnp.shape(tau)}"
            )

    def observer_input(self, q, qd, tau) -> ObserverInput:
        """The observer's inputs along a measured trajectory (vmapped over samples).

        Args:
          q: ``(T, nq)`` measured positions (``qpos``; ``nq = nv`` on a fixed base).
          qd: ``(T, nv)`` measured velocities (``qvel``, MuJoCo's convention).
          tau: ``(T, nv)`` motor torques (generalised forces; zero on a free joint's six
            unactuated dofs unless known wrenches act there); ``qfrc_passive`` is added to
            form the known torque.

        Returns:
          ``ObserverInput(tau + qfrc_passive, C^T v - g, M v)``, each ``(T, nv)``.
        """
        self.check_measurements(q, qd, tau)
        return inputs_from_terms(self.trajectory_terms(q, qd), qd, tau)


class RobotTerms(NamedTuple):
    """Dynamics terms at one sample (docs/dynamics.md); from
    :meth:`Robot.trajectory_terms` each field has a leading ``(T,)``."""

    M: jax.Array  # (nv, nv) inertia, armature included
    gravity: jax.Array  # (nv,) g(q)
    coriolis_transpose: jax.Array  # (nv,) C^T v = M' v - C v
    passive: jax.Array  # (nv,) qfrc_passive
    mass_matrix_dot_qd: jax.Array  # (nv,) M' v along q' = qpos_rate(q, v) (eq. 9)


jax.tree_util.register_dataclass(
    Robot, data_fields=["model"], meta_fields=["name", "mj_model", "source", "spec"]
)


@jax.jit
def _trajectory_terms(robot: Robot, q, qd) -> RobotTerms:
    return jax.vmap(robot.terms)(q, qd)


@jax.jit
def inputs_from_terms(terms: RobotTerms, qd, tau) -> ObserverInput:
    """``ObserverInput(tau + qfrc_passive, C^T v - g, M v)`` of ``(T, ...)`` terms."""
    return ObserverInput(
        tau=jnp.asarray(tau) + terms.passive,
        beta=terms.coriolis_transpose - terms.gravity,
        p=jnp.einsum("tij,tj->ti", terms.M, jnp.asarray(qd)),
    )


def _put_model(mj_model: mujoco.MjModel, name: str) -> mjx.Model:
    """``mjx.put_model`` on this process's device (MJX's default is ``jax.devices()[0]``,
    another process's device under jax.distributed).

    MJX cannot collide some geom pairs that MuJoCo C can: type pairs it has no function for
    (cylinder-box: the Menagerie's Go2 and H1 as shipped) and contacts of ``condim = 1`` under
    an elliptic cone (Go2); it refuses such a model. Dynamics do not depend on contacts, so
    the MJX model is then built from a copy in which a few geoms (a greedy cover of those
    pairs) no longer collide with the robot's other links: they keep their contacts with the
    geoms fixed to the world (floor, obstacles) where MJX supports those and they were
    possible before, else they lose every contact in MJX. One warning names them;
    ``mj_model`` (MuJoCo C) keeps every pair."""
    device = jax.local_devices()[0]
    bad = _mjx_unsupported_pairs(mj_model)
    if not bad:
        return mjx.put_model(mj_model, device=device)
    m = mj_model
    cover: list[int] = []
    left = [pair for pair, _ in bad]
    while left:  # greedy vertex cover: the geom in most remaining pairs first
        counts: dict[int, int] = {}
        for pair in left:
            for g in pair:
                counts[g] = counts.get(g, 0) + 1
        g = max(sorted(counts), key=counts.__getitem__)
        cover.append(g)
        left = [pair for pair in left if g not in pair]
    ct, ca = m.geom_contype, m.geom_conaffinity
    fixed = m.body_weldid[m.geom_bodyid] == 0
    world = np.flatnonzero(fixed & ((ct | ca) != 0))
    used = int(np.bitwise_or.reduce(np.concatenate([ct, ca])))
    spare = [b for b in range(31) if not used >> b & 1]
    # a spare bit as the covered geoms' contype and in the world geoms' conaffinity: they
    # touch the world's geoms and nothing else (not each other), exactly the contacts with
    # the world that were possible before if each covered geom could touch each world geom
    keep_world = bool(spare) and all(
        not fixed[g] and all((ct[g] & ca[w]) | (ct[w] & ca[g]) for w in world) for g in cover
    )
    c = copy.copy(m)  # MjModel's copy copies its arrays
    for bit in ([1 << spare[0]] if keep_world else []) + [0]:  # 0: no contacts at all
        c.geom_contype[cover] = bit
        c.geom_conaffinity[cover] = 0
        c.geom_conaffinity[world] = ca[world] | bit
        if not _mjx_unsupported_pairs(c):
            break
    else:
        raise AssertionError("unreachable: a geom without contype/conaffinity collides")
    reasons = sorted({why for _, why in bad})
    names = [
        f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f'#{g}'} on "
        f"{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])}"
        for g in cover
    ]
    warnings.warn(
        f"{name}: MJX cannot collide {len(bad)} geom pair(s) ({'; '.join(reasons)}): in the "
        f"MJX model, {len(cover)} geom(s) {names} no longer collide with the robot's other "
        "links"
        + (" (they keep their contacts with the world)" if bit else " (nor with the world)")
        + "; MuJoCo C (mj_model) keeps every pair, and the dynamics are unaffected",
        UserWarning,
        stacklevel=4,
    )
    return mjx.put_model(c, device=device)


def _mjx_unsupported_pairs(m: mujoco.MjModel) -> list[tuple[tuple[int, int], str]]:
    """The geom pairs MuJoCo would test for contact that MJX cannot, each with the reason."""
    from mujoco.mjx._src import collision_driver as cd  # type: ignore[import-untyped]

    # with contacts off MJX allocates none (no condim check) but still checks the type pairs
    contacts = not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    elliptic = contacts and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    out = []
    for g1, g2, ip in cd.geom_pairs(m):
        t1, t2 = (mujoco.mjtGeom(int(t)) for t in m.geom_type[[g1, g2]])
        if not cd.has_collision_fn(t1, t2):
            out.append(((int(g1), int(g2)), f"{t1.name[7:].lower()}-{t2.name[7:].lower()}"))
            continue
        if ip >= 0:
            dim = m.pair_dim[ip]
        elif m.geom_priority[g1] != m.geom_priority[g2]:
            dim = m.geom_condim[g1 if m.geom_priority[g1] > m.geom_priority[g2] else g2]
        else:
            dim = max(m.geom_condim[g1], m.geom_condim[g2])
        if elliptic and dim == 1:
            out.append(((int(g1), int(g2)), "condim 1 with an elliptic cone"))
    return out


def _quat_mul(a, b):
    """Hamilton product of ``w, x, y, z`` quaternions (MuJoCo's ``mju_mulQuat``)."""
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return jnp.concatenate([(aw * bw - av @ bv)[None], aw * bv + bw * av + jnp.cross(av, bv)])


def _quat_rate(quat, w):
    """``1/2 quat * (0, w)``: the rate of a unit quaternion turning at ``w`` (local frame).
    Tangent to the unit sphere, so MuJoCo's normalisation of ``quat`` does not change it."""
    return 0.5 * _quat_mul(quat, jnp.concatenate([jnp.zeros_like(w[:1]), w]))


def _quat_difference(quat1, quat2):
    """The rotation vector ``r`` (local frame) with ``quat1 * exp(r / 2) = quat2`` up to sign,
    the angle in ``[-pi, pi]`` (``mju_subQuat``); both normalised first. Safe where the two
    are equal (the limit ``2 / w`` of ``angle / sin(angle / 2)`` there)."""
    quat1 = quat1 / jnp.sqrt(quat1 @ quat1)
    quat2 = quat2 / jnp.sqrt(quat2 @ quat2)
    conj = quat1 * jnp.array([1.0, -1.0, -1.0, -1.0], quat1.dtype)
    dq = _quat_mul(conj, quat2)
    w, v = dq[0], dq[1:]
    s2 = v @ v
    pos = s2 > 0
    s = jnp.sqrt(jnp.where(pos, s2, 1.0))
    angle = 2.0 * jnp.arctan2(s, w)
    angle = jnp.where(angle > jnp.pi, angle - 2.0 * jnp.pi, angle)
    return jnp.where(pos, angle / s, 2.0 / w) * v


def _quat_integrate(quat, w, dt):
    """``quat * exp(dt w / 2)``, normalised (``mju_quatIntegrate``); safe at ``w = 0``: the
    norm is taken where it is positive only, so gradients stay finite there."""
    half = 0.5 * dt * w
    n2 = half @ half
    pos = n2 > 0
    n = jnp.sqrt(jnp.where(pos, n2, 1.0))
    sinc = jnp.where(pos, jnp.sin(n) / n, 1.0)
    cos = jnp.where(pos, jnp.cos(n), 1.0)
    out = _quat_mul(quat, jnp.concatenate([cos[None], sinc * half]))
    return out / jnp.sqrt(out @ out)
