"""Rigid-body dynamics of a fixed-base robot through MuJoCo MJX (docs/dynamics.md).

    M(q) qdd + C(q, qd) qd + g(q) = tau + tau_e        (1)
    p = M(q) qd                                        (3)
    p' = tau + tau_e + C^T(q, qd) qd - g(q)            (4)

``M`` is MuJoCo's joint-space inertia with armature, ``C qd + g`` is ``qfrc_bias``, ``g`` is
``qfrc_bias`` at ``qd = 0``, and ``C^T qd = d/dq [1/2 qd^T M(q) qd] = M' qd - C qd`` by
autodiff through MJX (unique for every C with ``M' = C + C^T``; no Coriolis matrix is
formed). Known passive forces (``qfrc_passive``: joint damping, springs, gravity
compensation) belong to the known torque; friction loss is a constraint force and is *not*
modelled.

All functions here are single-sample and vmap-able; :meth:`Robot.observer_input` maps one
over a trajectory.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from momobs_jax._checks import is_concrete
from momobs_jax._mjx import mjx
from momobs_jax.observers.inputs import ObserverInput

#: the shortest trajectory :meth:`Robot.trajectory_terms` compiles for (shorter ones are padded)
TERMS_BUCKET = 1024

_SUPPORTED_JOINTS = {
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
}


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A fixed-base robot with hinge and slide joints, its dynamics evaluated by MJX.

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
        ``ValueError`` naming any free or ball joint."""
        bad = [
            (mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint #{j}", t)
            for j, t in enumerate(mj_model.jnt_type.tolist())
            if t not in _SUPPORTED_JOINTS
        ]
        if bad:
            kinds = {
                int(mujoco.mjtJoint.mjJNT_FREE): "free",
                int(mujoco.mjtJoint.mjJNT_BALL): "ball",
            }
            names = ", ".join(f"'{n}' ({kinds.get(t, t)})" for n, t in bad)
            raise ValueError(
                f"{name}: unsupported joint(s) {names}; momobs-jax supports fixed-base robots "
                "with hinge and slide joints only (floating bases are not supported yet): "
                "remove the joint or weld the base to the world"
            )
        if mj_model.nv == 0:
            raise ValueError(f"{name}: the model has no degrees of freedom")
        # on this process's device: MJX's default is jax.devices()[0], another process's
        # device under jax.distributed
        model = mjx.put_model(mj_model, device=jax.local_devices()[0])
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
        """Number of joints (degrees of freedom); ``nq == nv`` for supported models."""
        return int(self.mj_model.nv)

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
        """``(n, n)`` joint-space inertia ``M(q)``, armature included."""
        d = mjx.crb(self.model, self._data(q))
        return mjx.full_m(self.model, d).astype(jnp.result_type(q))

    def bias(self, q, qd):
        """``(n,)`` ``C(q, qd) qd + g(q)``: MuJoCo's ``qfrc_bias``."""
        d = mjx.com_vel(self.model, self._data(q, qd))
        return mjx.rne(self.model, d).qfrc_bias.astype(jnp.result_type(q))

    def gravity(self, q):
        """``(n,)`` gravity torque ``g(q)`` (``qfrc_bias`` at ``qd = 0``)."""
        return self.bias(q, jnp.zeros_like(jnp.asarray(q)))

    def coriolis_transpose(self, q, qd):
        """``(n,)`` ``C(q, qd)^T qd = d/dq [1/2 qd^T M(q) qd]``, by autodiff through MJX."""
        qd = jnp.asarray(qd)
        return jax.grad(lambda q_: 0.5 * qd @ self.mass_matrix(q_) @ qd)(jnp.asarray(q))

    def passive(self, q, qd):
        """``(n,)`` MuJoCo's ``qfrc_passive``: joint springs, damping, gravity compensation."""
        d = mjx.com_vel(self.model, self._data(q, qd))
        if self.model.ntendon:
            d = mjx.tendon(self.model, d)
        return mjx.passive(self.model, d).qfrc_passive.astype(jnp.result_type(q))

    def mass_matrix_dot_qd(self, q, qd):
        """``(n,)`` ``M'(q, qd) qd`` with ``M' = dM/dq . qd`` (a JVP of ``M`` along ``qd``)."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        return jax.jvp(self.mass_matrix, (q,), (qd,))[1] @ qd

    def jacobian(self, q, body: int, point=None):
        """``(6, n)`` Jacobian ``[J_p; J_r]`` of a point on ``body`` (world frame).

        ``point`` is the world-frame point (default: the body's centre of mass)."""
        d = self._data(q)
        point = d.xipos[body] if point is None else point
        jacp, jacr = mjx.jac(self.model, d, point, body)
        return jnp.concatenate([jacp.T, jacr.T]).astype(jnp.result_type(q))

    def site_jacobian(self, q, site: int):
        """``(6, n)`` Jacobian of a site's origin, and the site's world position ``(3,)``."""
        d = self._data(q)
        pos = d.site_xpos[site]
        jacp, jacr = mjx.jac(self.model, d, pos, self.model.site_bodyid[site])
        return jnp.concatenate([jacp.T, jacr.T]).astype(jnp.result_type(q)), pos

    def momentum(self, q, qd):
        """``(n,)`` generalised momentum ``p = M(q) qd`` (eq. 3)."""
        return self.mass_matrix(q) @ jnp.asarray(qd)

    def beta(self, q, qd):
        """``(n,)`` ``beta = C^T qd - g`` (docs/dynamics.md)."""
        return self.coriolis_transpose(q, qd) - self.gravity(q)

    def terms(self, q, qd) -> RobotTerms:
        """Every term the observers and eq. (9) need at one sample.

        ``M`` and ``M' qd`` come from one forward-mode JVP of ``M`` along ``qd``, ``C qd + g``
        and ``g`` from MuJoCo's ``rne``, and ``C^T qd = M' qd - C qd`` (the identity
        ``M' = C + C^T``; it equals ``d/dq [1/2 qd^T M qd]``, which :meth:`coriolis_transpose`
        takes by reverse mode): a smaller program to compile than reverse mode through MJX."""
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        M, M_dot = jax.jvp(self.mass_matrix, (q,), (qd,))
        m_dot_qd = M_dot @ qd
        d = mjx.com_vel(self.model, self._data(q, qd))
        bias = mjx.rne(self.model, d).qfrc_bias.astype(q.dtype)
        if self.model.ntendon:
            d = mjx.tendon(self.model, d)
        passive = mjx.passive(self.model, d).qfrc_passive.astype(q.dtype)
        d0 = mjx.com_vel(self.model, d.replace(qvel=jnp.zeros_like(d.qvel)))
        g = mjx.rne(self.model, d0).qfrc_bias.astype(q.dtype)
        return RobotTerms(M, g, m_dot_qd - (bias - g), passive, m_dot_qd)

    def trajectory_terms(self, q, qd) -> RobotTerms:
        """:meth:`terms` at every sample of ``(T, n)`` ``q``, ``qd`` (fields ``(T, ...)``):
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
        """``ValueError`` unless ``q``, ``qd``, ``tau`` are each ``(T, n)`` for this robot."""
        for name, x in (("q", q), ("qd", qd), ("tau", tau)):
            if jnp.ndim(x) != 2 or jnp.shape(x)[1] != self.nv:
                raise ValueError(
                    f"{name} must be (T, {self.nv}) for {self.name} (samples, joints), got shape "
                    f"{jnp.shape(x)}"
                )
        if not jnp.shape(q) == jnp.shape(qd) == jnp.shape(tau):
            raise ValueError(
                f"q, qd and tau must have the same (T, n) shape, got {jnp.shape(q)}, "
                f"{jnp.shape(qd)}, {jnp.shape(tau)}"
            )

    def observer_input(self, q, qd, tau) -> ObserverInput:
        """The observer's inputs along a measured trajectory (vmapped over samples).

        Args:
          q, qd: ``(T, n)`` measured joint positions and velocities.
          tau: ``(T, n)`` motor torques; ``qfrc_passive`` is added to form the known torque.

        Returns:
          ``ObserverInput(tau + qfrc_passive, C^T qd - g, M qd)``, each ``(T, n)``.
        """
        self.check_measurements(q, qd, tau)
        return inputs_from_terms(self.trajectory_terms(q, qd), qd, tau)


class RobotTerms(NamedTuple):
    """Dynamics terms at one sample (docs/dynamics.md); from
    :meth:`Robot.trajectory_terms` each field has a leading ``(T,)``."""

    M: jax.Array  # (n, n) inertia, armature included
    gravity: jax.Array  # (n,) g(q)
    coriolis_transpose: jax.Array  # (n,) C^T qd
    passive: jax.Array  # (n,) qfrc_passive
    mass_matrix_dot_qd: jax.Array  # (n,) M' qd (eq. 9)


jax.tree_util.register_dataclass(
    Robot, data_fields=["model"], meta_fields=["name", "mj_model", "source", "spec"]
)


@jax.jit
def _trajectory_terms(robot: Robot, q, qd) -> RobotTerms:
    return jax.vmap(robot.terms)(q, qd)


@jax.jit
def inputs_from_terms(terms: RobotTerms, qd, tau) -> ObserverInput:
    """``ObserverInput(tau + qfrc_passive, C^T qd - g, M qd)`` of ``(T, ...)`` terms."""
    return ObserverInput(
        tau=jnp.asarray(tau) + terms.passive,
        beta=terms.coriolis_transpose - terms.gravity,
        p=jnp.einsum("tij,tj->ti", terms.M, jnp.asarray(qd)),
    )
