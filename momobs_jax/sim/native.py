"""The closed-loop simulation on MuJoCo's C library: many seeds at once on CPU threads.

:func:`simulate_batch` runs :func:`~momobs_jax.sim.simulate.simulate`'s loop (the same
measurements, controller, servos, friction, forces and ground truth, docs/dynamics.md) for
``B`` noise seeds with MuJoCo's C library (``sim/c/closed_loop.c``, compiled on first use
against the installed ``mujoco`` wheel's own headers and library and cached like the C
runtime, :mod:`momobs_jax._cbuild`), one world per seed spread over threads, and
optionally the observer's inputs at every sample. The noise is drawn by JAX with the very
keys and splits of the MJX path, so both paths simulate the same run: equal to round-off
in float64 (``tests/sim/test_native.py``). It needs no compilation by XLA, which is what
makes it the faster path without an accelerator, and with one on a host of many cores
(``backend="auto"`` in studies and the tuner, :func:`resolve_backend`); MJX stays the path for
gradients through the dynamics and for hosts of few cores beside a GPU.

Always float64 (MuJoCo's ``mjtNum``); results are the same whatever the thread count.
Models it cannot run (tendon armature, flexes) are refused by
:func:`check_native` with the reason, before any compute.
"""

from __future__ import annotations

import copy
import ctypes
import os
from functools import cache, partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from momobs_jax import _cbuild
from momobs_jax.observers.inputs import ObserverInput
from momobs_jax.robots.robot import Robot
from momobs_jax.sim.loop import (
    NO_FRICTION,
    NO_NOISE,
    Controller,
    Disturbance,
    Friction,
    GroundTruth,
    Noise,
    Reference,
    Trajectory,
    _check_finite_run,
    _needs_implicit_correction,
    _servos,
    check_run,
    default_controller,
    place_friction_loss,
)

SOURCE = Path(__file__).with_name("c") / "closed_loop.c"
#: the observer's terms, included by closed_loop.c and by the runtime's momobs_mujoco.h
TERMS = SOURCE.with_name("momobs_terms.h")
ABI = 3
BACKENDS = ("auto", "mujoco", "mjx")

_P, _I = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
_INPUTS = ("q_ref", "qd_ref", "tau_joint", "wrench", "eps_v", "eps_t", "kp", "kd", "viscous",
           "coulomb", "v_c")  # fmt: skip
_OUTPUTS = ("q", "qd", "q_mes", "qd_mes", "tau", "tau_mes", "qacc", "qfrc_constraint", "contact",
            "limit", "friction_loss", "equality", "tau_wrench", "tau_friction", "tau_implicit",
            "ctrl", "in_tau", "in_beta", "in_p")  # fmt: skip


_SIZES = ("nworld", "T", "nv", "nu", "nthread", "body", "integrator", "correct", "shared_ref",
          "shared_dist")  # fmt: skip
#: fields whose offsets the library reports (momobs_sim_offset), to check the mirror
_CHECKED = ("shared_dist", "q_ref", "encoder_resolution", "driven", "gear", "q", "in_p")


class _Args(ctypes.Structure):
    _fields_ = [
        *[(n, ctypes.c_int) for n in _SIZES],
        *[(n, _P) for n in _INPUTS],
        ("encoder_resolution", ctypes.c_double),
        *[(n, _I) for n in ("driven", "pos_fb", "vel_fb", "dof", "integ", "act_adr")],
        *[(n, _P) for n in ("gear", "gain", "bias")],
        *[(n, _P) for n in _OUTPUTS],
    ]


def _make_args(**values) -> _Args:
    """The struct from keywords, each a field (ctypes would take a misspelt one silently)."""
    unknown = set(values) - {field[0] for field in _Args._fields_}
    if unknown:
        raise TypeError(f"momobs_sim_args has no field(s) {sorted(unknown)}")
    return _Args(**values)


class NativeUnavailable(RuntimeError, ValueError):
    """The MuJoCo C path cannot run here (no compiler, a build failure) or on this model: a
    ``ValueError`` too (the choice ``"mujoco"`` is a bad value here; CLIs print it as one
    line)."""


class MujocoError(RuntimeError, ValueError):
    """MuJoCo stopped a run on the C threads (``mju_error``: e.g. the model's arena is too
    small for its contacts, where a Python call would raise ``mujoco.FatalError``); the
    message names the seed and says MuJoCo's reason on one line. A ``ValueError`` too (the
    model is the bad input; CLIs print it as one line). No result of that call is kept."""


def _raise_for(so: ctypes.CDLL, status: int, what: str) -> None:
    """A C call's status: 0 fine, 1 out of memory, 2 a MuJoCo error in one of its worlds."""
    if status == 1:
        raise MemoryError(f"the MuJoCo C {what} ran out of memory")
    if status == 2:
        world, _, msg = so.momobs_last_error().decode(errors="replace").partition(": ")
        reason = "; ".join(line.strip() for line in msg.splitlines() if line.strip())
        seed = world.removeprefix("world ")
        where = (
            "could not start a thread's MuJoCo data" if seed == "-1" else f"stopped at seed {seed}"
        )
        raise MujocoError(f"the MuJoCo C {what} {where}: MuJoCo error: {reason}")
    if status != 0:
        raise RuntimeError(f"the MuJoCo C {what} returned status {status}")


def _mujoco_paths() -> tuple[Path, Path]:
    root = Path(mujoco.__file__).parent
    libs = sorted(root.glob("libmujoco.so*")) + sorted(root.glob("libmujoco*.dylib"))
    if not libs or not (root / "include" / "mujoco" / "mujoco.h").is_file():
        raise NativeUnavailable(
            f"the mujoco package at {root} ships no libmujoco or headers; use simulator = "
            "'mjx' (backend='mjx')"
        )
    return root, libs[0]


@cache
def _library(cc: str | None = None) -> ctypes.CDLL:
    root, lib = _mujoco_paths()
    flags = ["-std=c11", "-O2", "-Wall", "-ffp-contract=off", "-D_POSIX_C_SOURCE=200809L",
             "-pthread", f"-DMOMOBS_MUJOCO_VERSION={mujoco.__version__}", "-I",
             str(root / "include")]  # fmt: skip
    libs = [str(lib), f"-Wl,-rpath,{root}", "-lm", "-pthread"]
    try:
        so, path = _cbuild.load_cached(
            "momobs_closed_loop", [SOURCE], flags,
            depends=[root / "include/mujoco/mujoco.h", TERMS],
            libs=libs, cc=cc, missing="use simulator = 'mjx' (backend='mjx')",
        )  # fmt: skip
    except _cbuild.CompilerError as err:  # not CacheError: an unsafe cache is no fallback
        raise NativeUnavailable(str(err)) from None
    if so.momobs_sim_abi() != ABI:
        raise NativeUnavailable(f"{path}: ABI {so.momobs_sim_abi()}, expected {ABI}")
    so.momobs_sim_sizeof_args.restype = ctypes.c_size_t
    so.momobs_sim_offset.restype, so.momobs_sim_offset.argtypes = ctypes.c_size_t, [ctypes.c_int]
    offsets = [so.momobs_sim_offset(i) for i in range(len(_CHECKED))]
    if so.momobs_sim_sizeof_args() != ctypes.sizeof(_Args) or offsets != [
        getattr(_Args, f).offset for f in _CHECKED
    ]:
        raise NativeUnavailable(f"{path}: momobs_sim_args layout differs from Python's mirror")
    so.momobs_sim_run.argtypes = [ctypes.c_void_p] * 3 + [ctypes.POINTER(_Args)]
    so.momobs_sim_run.restype = ctypes.c_int
    args: list[Any] = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, *[_P] * 6, ctypes.c_int]
    so.momobs_inputs_run.argtypes = args
    so.momobs_inputs_run.restype = ctypes.c_int
    so.momobs_accel_run.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, *[_P] * 4,
                                    ctypes.c_int]  # fmt: skip
    so.momobs_accel_run.restype = ctypes.c_int
    so.momobs_last_error.restype = ctypes.c_char_p
    return so


def available() -> bool:
    """Whether the MuJoCo C path can run here (a C compiler, the mujoco wheel's headers)."""
    try:
        _library()
    except NativeUnavailable:
        return False
    return True


def check_native(robot: Robot, what: str = "plant") -> None:
    """``NativeUnavailable`` naming why the C path cannot run ``robot``, if it cannot."""
    m = robot.mj_model
    why = None  # (ball and free joints: Robot refuses them already)
    if m.ntendon and np.any(m.tendon_armature != 0):
        why = "tendon armature (a configuration-dependent inertia the C path does not derive)"
    elif getattr(m, "nflex", 0):
        why = "flexible bodies"
    if why is not None:
        raise NativeUnavailable(
            f"{robot.name} ({what}): the MuJoCo C simulator does not support {why}; use "
            "simulator = 'mjx' (backend='mjx')"
        )


#: with an accelerator, ``"auto"`` simulates on MuJoCo C from this many CPU threads on: on an
#: H100 host's 16 cores the Monte Carlo of benchmarks/RESULTS.md simulated faster on C threads
#: than on the GPU warm (3.2 s against 4.4 s) and without MJX's 40 s of compiling
AUTO_THREADS_WITH_ACCELERATOR = 8


def resolve_backend(backend: str, robots=()) -> str:
    """``"mujoco"`` or ``"mjx"``: ``"auto"`` takes MuJoCo C when the C path is available,
    supports every robot of ``robots``, and either JAX has no accelerator or this process
    has at least :data:`AUTO_THREADS_WITH_ACCELERATOR` CPU threads; an explicit choice is
    checked (``NativeUnavailable`` with the reason). A cache folder others could write to
    raises :class:`~momobs_jax._cbuild.CacheError` under ``"auto"`` too: it is no reason to
    fall back quietly, but one to fix."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "mjx":
        return "mjx"
    if backend == "auto":
        if jax.default_backend() != "cpu" and default_threads() < AUTO_THREADS_WITH_ACCELERATOR:
            return "mjx"
        try:
            _library()
            for r in robots:
                check_native(r)
        except NativeUnavailable:
            return "mjx"
        return "mujoco"
    _library()
    for r in robots:
        check_native(r)
    return "mujoco"


def default_threads() -> int:
    """``$MOMOBS_SIM_THREADS`` if set, else the CPU cores this process may use."""
    env = os.environ.get("MOMOBS_SIM_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"MOMOBS_SIM_THREADS must be a whole number >= 1, got {env!r}")
        return n
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@partial(jax.jit, static_argnames=("n_samples", "nv", "dtype"))
def _draws(keys, velocity_power, torque_std, *, n_samples: int, nv: int, dtype):
    """The MJX path's noise, key for key: per sample ``key, k_v, k_t = split(key, 3)``."""
    sigma_v = jnp.sqrt(jnp.asarray(velocity_power, dtype))
    std_t = jnp.asarray(torque_std, dtype)

    def one(key):
        def step(key, _):
            key, k_v, k_t = jax.random.split(key, 3)
            v = sigma_v * jax.random.normal(k_v, (nv,), dtype)
            return key, (v, std_t * jax.random.normal(k_t, (nv,), dtype))

        return jax.lax.scan(step, key, None, length=n_samples)[1]

    return jax.vmap(one)(keys)


def _unconstrained(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``m`` whose forward position/velocity stages skip collisions and
    constraints (the observer's terms need neither)."""
    out = copy.copy(m)
    off = mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    out.opt.disableflags |= int(off)
    return out


def _trajectories(robot: Robot, names, values, threads):
    """``(arrays as (B, T, n) float64, their leading shape, threads)``, checked: each
    ``(T, n)`` or ``(B, T, n)`` for the robot, like the first, finite."""
    arrays = [np.asarray(x, dtype=np.float64) for x in values]
    for name, a in zip(names, arrays, strict=True):
        if a.ndim not in (2, 3) or a.shape[-1] != robot.nv or a.shape != arrays[0].shape:
            raise ValueError(
                f"{name} must be (T, {robot.nv}) or (B, T, {robot.nv}) for {robot.name}, like "
                f"{names[0]}; got {a.shape}"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds NaN or inf; clean the signal first")
    threads = default_threads() if threads is None else threads
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a whole number >= 1, got {threads!r}")
    lead = arrays[0].shape[:-2]
    return [np.ascontiguousarray(a.reshape(-1, *a.shape[-2:])) for a in arrays], lead, threads


def observer_inputs(robot: Robot, q, qd, tau, *, threads: int | None = None) -> ObserverInput:
    """``robot.observer_input(q, qd, tau)`` on MuJoCo's C library (float64 numpy; the same
    terms to round-off, ``C^T qd`` from the com Jacobians' derivatives): ``(T, n)`` arrays,
    or ``(B, T, n)`` (the runs spread over threads). No XLA compilation: what a log or a
    run simulated for another model needs on a CPU.

    Raises:
      ValueError: shapes that are not the robot's, or NaN/inf; NativeUnavailable: see
        :func:`check_native`.
    """
    (q3, qd3, tau3), lead, threads = _trajectories(robot, ("q", "qd", "tau"), (q, qd, tau),
                                                   threads)  # fmt: skip
    check_native(robot, "observer")
    so = _library()
    n_world, n_samples = q3.shape[0], q3.shape[1]
    outs = [np.empty_like(q3) for _ in range(3)]
    model = _unconstrained(robot.mj_model)
    ptr = lambda a: a.ctypes.data_as(_P)  # noqa: E731
    status = so.momobs_inputs_run(model._address, n_world, n_samples, ptr(q3), ptr(qd3),
                                  ptr(tau3), *map(ptr, outs), threads)  # fmt: skip
    _raise_for(so, status, "observer inputs")
    shape = (*lead, n_samples, robot.nv)
    tau_in, beta, p = (o.reshape(shape) for o in outs)
    return ObserverInput(tau_in, beta, p)  # type: ignore[arg-type]  # numpy fields


def accelerations(robot: Robot, q, qd, p_hat_dot, *, threads: int | None = None) -> np.ndarray:
    """Eq. (9)'s joint accelerations ``M(q)^-1 (p_hat_dot - M'(q, qd) qd)`` on MuJoCo's C
    library (float64 numpy, ``(T, n)`` or ``(B, T, n)`` like ``q``): what
    :func:`momobs_jax.estimate` computes through MJX, without XLA compilation.

    Raises:
      ValueError: shapes that are not the robot's, or NaN/inf; NativeUnavailable: see
        :func:`check_native`.
    """
    (q3, qd3, phd3), lead, threads = _trajectories(
        robot, ("q", "qd", "p_hat_dot"), (q, qd, p_hat_dot), threads
    )
    check_native(robot, "observer")
    so = _library()
    out = np.empty_like(q3)
    model = _unconstrained(robot.mj_model)
    ptr = lambda a: a.ctypes.data_as(_P)  # noqa: E731
    status = so.momobs_accel_run(model._address, q3.shape[0], q3.shape[1], ptr(q3), ptr(qd3),
                                 ptr(phd3), ptr(out), threads)  # fmt: skip
    _raise_for(so, status, "accelerations")
    return out.reshape(*lead, q3.shape[1], robot.nv)


def _f64(x, shape=None) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float64))
    return np.ascontiguousarray(np.broadcast_to(a, shape)) if shape is not None else a


def _i32(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.int32))


def _scalar(name: str, x) -> float:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim:
        raise ValueError(
            f"noise.{name} must be one number for the MuJoCo C path, got shape {a.shape}; vmap "
            "over noise levels runs on backend='mjx'"
        )
    return float(a)


def simulate_batch(
    plant: Robot,
    reference: Reference,
    disturbance: Disturbance,
    keys,
    *,
    controller: Controller | None = None,
    noise: Noise = NO_NOISE,
    friction: Friction = NO_FRICTION,
    wrench_body: str | None = None,
    friction_loss: str = "apart",
    observer: Robot | None = None,
    threads: int | None = None,
) -> tuple[Trajectory, ObserverInput | None]:
    """``B`` seeds of :func:`~momobs_jax.sim.simulate.simulate` on MuJoCo's C library.

    Args:
      plant, controller, noise, friction, wrench_body, friction_loss: as for ``simulate``
        (``noise`` fields one number each).
      reference, disturbance: ``(T, n)``/``(T, 6)`` arrays shared by every seed, or with a
        leading ``(B, ...)`` axis (one per seed).
      keys: ``(B, 2)`` PRNG keys, one per seed (``jax.random.PRNGKey``, ``fold_in``).
      observer: a robot whose observer inputs (``robot.observer_input(q_mes, qd_mes,
        tau_mes)``) to compute along every run at the measured states, in C too (the
        observer's own model: e.g. perturbed inertia); None: none.
      threads: CPU threads (default :func:`default_threads`).

    Returns:
      ``(trajectory, inputs)``: a :class:`Trajectory` whose fields are float64 numpy arrays
      with a leading seed axis (``(B, T, n)``; ``t`` ``(B, T)``), and the observer's
      float64 :class:`ObserverInput` (``(B, T, n)``) or None.

    Raises:
      ValueError, TypeError: what ``simulate`` refuses, bad keys or threads.
      NativeUnavailable: no compiler, or a model this path does not support.
    """
    n_samples = check_run(plant, reference, disturbance, friction_loss, batched=True)
    keys = jnp.asarray(keys)
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):  # typed keys (jax.random.key)
        keys = jax.random.key_data(keys)
    if keys.ndim != 2 or keys.shape[0] < 1:
        raise ValueError(
            f"keys must be (B, 2) PRNG keys, one per seed, got shape {keys.shape}; stack "
            "single keys with jnp.stack or build them with jax.vmap(jax.random.fold_in)"
        )
    n_world, nv = int(keys.shape[0]), plant.nv
    per_ref, per_dist = np.ndim(reference.q) == 3, np.ndim(disturbance.joint_torque) == 3
    for name, x, per in (("reference", reference.q, per_ref),
                         ("disturbance", disturbance.joint_torque, per_dist)):  # fmt: skip
        if per and np.shape(x)[0] != n_world:
            raise ValueError(f"{name} has {np.shape(x)[0]} worlds but keys has {n_world} seeds")
    threads = default_threads() if threads is None else threads
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a whole number >= 1, got {threads!r}")
    check_native(plant)
    if observer is not None:
        check_native(observer, "observer")
        if observer.nv != nv:
            raise ValueError(
                f"observer {observer.name} has {observer.nv} joints, the plant {plant.name} {nv}"
            )
    so = _library()
    controller = default_controller(plant) if controller is None else controller
    body = plant.end_body_id if wrench_body is None else plant.body_id(wrench_body)
    dtype = jnp.result_type(plant.model.body_mass)
    vpow = _scalar("velocity_power", noise.velocity_power)
    tstd = _scalar("torque_std", noise.torque_std)
    res = _scalar("encoder_resolution", noise.encoder_resolution)
    eps_v, eps_t = _draws(keys, vpow, tstd, n_samples=n_samples, nv=nv, dtype=dtype)

    lr, ld = ((n_world,) if per_ref else ()), ((n_world,) if per_dist else ())
    arrays = {
        "q_ref": _f64(reference.q, (*lr, n_samples, nv)),
        "qd_ref": _f64(reference.qd, (*lr, n_samples, nv)),
        "tau_joint": _f64(disturbance.joint_torque, (*ld, n_samples, nv)),
        "wrench": _f64(disturbance.wrench, (*ld, n_samples, 6)),
        "eps_v": _f64(eps_v),
        "eps_t": _f64(eps_t),
        "kp": _f64(controller.kp, (nv,)),
        "kd": _f64(controller.kd, (nv,)),
        "viscous": _f64(friction.viscous, (nv,)),
        "coulomb": _f64(friction.coulomb, (nv,)),
        "v_c": _f64(friction.v_c, (nv,)),
    }
    m = plant.mj_model
    nu = int(m.nu)
    sv = _servos(plant)
    if sv is not None:
        integ = sv.integrator
        servo = {
            "driven": _i32(sv.driven), "pos_fb": _i32(sv.kp != 0), "vel_fb": _i32(sv.kv != 0),
            "dof": _i32(sv.dof), "integ": _i32(integ),
            "act_adr": _i32(np.where(integ, m.actuator_actadr, 0)),
            "gear": _f64(sv.gear), "gain": _f64(sv.gain), "bias": _f64(sv.bias),
        }  # fmt: skip
    else:
        servo = {}
    shape = (n_world, n_samples, nv)
    # numpy arrays in the Trajectory/ObserverInput fields (annotated jax.Array: both work)
    outs: dict[str, Any] = {name: np.empty(shape) for name in _OUTPUTS if name != "ctrl"}
    outs["ctrl"] = np.empty((n_world, n_samples, nu))
    if observer is None:
        for name in ("in_tau", "in_beta", "in_p"):
            del outs[name]

    args = _make_args(
        nworld=n_world, T=n_samples, nv=nv, nu=nu, nthread=threads, body=body,
        integrator=int(m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST),
        correct=int(_needs_implicit_correction(m)), shared_ref=int(not per_ref),
        shared_dist=int(not per_dist),
        encoder_resolution=res,
    )  # fmt: skip
    for name, a in {**arrays, **servo, **outs}.items():
        if a.size:
            assert hasattr(_Args, name), name
            setattr(args, name, a.ctypes.data_as(_I if a.dtype == np.int32 else _P))
    ctl = m  # the controller's g(q_mes): kinematics and RNE only, on its own data
    obs_model = _unconstrained(observer.mj_model) if observer is not None else None
    status = so.momobs_sim_run(
        m._address, ctl._address, obs_model._address if obs_model is not None else None,
        ctypes.byref(args),
    )  # fmt: skip
    _raise_for(so, status, "simulator")

    tau_joint: Any = np.broadcast_to(arrays["tau_joint"], shape)
    truth = GroundTruth(
        outs["contact"], outs["limit"], outs["friction_loss"], outs["equality"],
        outs["tau_wrench"], tau_joint, outs["tau_friction"],
    )  # fmt: skip
    tau_ext = truth.contact + truth.limit + truth.equality + truth.wrench + tau_joint
    tau_ext = tau_ext + truth.friction
    t: Any = np.broadcast_to(np.arange(n_samples) * float(m.opt.timestep), (n_world, n_samples))
    traj = Trajectory(
        t, outs["q"], outs["qd"], outs["q_mes"], outs["qd_mes"], outs["tau"], outs["tau_mes"],
        outs["qacc"], tau_ext, outs["qfrc_constraint"], outs["tau_wrench"], tau_joint,
        outs["tau_friction"], outs["tau_implicit"], outs["ctrl"], truth,
    )  # fmt: skip
    _check_finite_run(plant, traj, controller)
    traj = place_friction_loss(traj, friction_loss)
    inputs = None
    if observer is not None:
        tau_in = outs["in_tau"]
        if friction_loss == "known":
            tau_in = tau_in + truth.friction_loss
        inputs = ObserverInput(tau_in, outs["in_beta"], outs["in_p"])
    return traj, inputs
