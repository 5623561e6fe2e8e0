"""``OnlineObserver``: the deployed observer one sample at a time, from Python.

The same recursion as ``momobs_jax.observe`` (docs/observers.md), fed one sample per call, as
a robot's control loop does. Two interchangeable backends with the same arithmetic in the
same order, hence the same numbers: the C runtime (``momobs_observer.h``, compiled and cached
on first use, called through ``ctypes``) and numpy. ``backend="auto"`` takes C when a
compiler is available.

The dynamics terms come either from a ``Robot`` (``step(q, qd, tau)``: ``M qd``, ``C^T qd -
g`` and MuJoCo's passive torque at each sample; on the C backend in float64 by MuJoCo's C
library in the same call as the step, ``momobs_mujoco.h``, no JAX per sample; else by the
robot's single-sample functions under ``jax.jit``) or from the caller (``step_terms(tau,
beta, p)``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import weakref
from typing import NamedTuple

import numpy as np

from momobs_jax.export import runtime as _rt
from momobs_jax.export.deploy import Deployment, ExportError, load_deployment, require
from momobs_jax.observers.registry import c_runtime


class OnlineEstimate(NamedTuple):
    """One sample's output."""

    tau_ext: np.ndarray  # (n,) external torque estimate at this sample, N·m (N)
    flags: np.ndarray  # (n,) bool: |tau_ext| > threshold (all False without thresholds)


def c_config(dep: Deployment, dtype: str = "float64", runtime: _rt.Runtime | None = None):
    """The runtime's ``momobs_config_d``/``_f`` struct of a deployment (ctypes)."""
    runtime = runtime or _rt.load_runtime()
    if dep.n > runtime.max_joints:
        raise ExportError(
            f"{dep.n} joints, but the C runtime holds {runtime.max_joints}; compile it with "
            f"-DMOMOBS_MAX_JOINTS={dep.n}"
        )
    cfg = runtime.config[dtype]()
    kind, fields = c_runtime(dep.observer)  # the observers' registry
    cfg.kind, cfg.n, cfg.dt = _rt.KINDS[kind], dep.n, dep.dt
    for name, field in fields.items():
        getattr(cfg, field)[: dep.n] = getattr(dep.gains, name).tolist()
    if dep.thresholds is not None:
        cfg.use_thresholds = 1
        cfg.threshold[: dep.n] = dep.thresholds.tolist()
    if dep.friction is not None:
        cfg.use_friction = 1
        for field, values in dep.friction._asdict().items():
            getattr(cfg, field)[: dep.n] = values.tolist()
    rule = dep.state_thresholds
    if rule is not None:
        cfg.use_state_thresholds = 1
        for field, values in (("threshold_qd", rule.qd_gain), ("threshold_qdd", rule.qdd_gain),
                              ("threshold_tau", rule.tau_gain)):  # fmt: skip
            getattr(cfg, field)[: dep.n] = np.asarray(values).tolist()
        cfg.qdd_cutoff = rule.qdd_cutoff
    return cfg


def c_rollout(dep: Deployment, tau, beta, p, qd=None, dtype: str = "float64", runtime=None):
    """Run the C runtime over a whole ``(T, n)`` trajectory; ``(tau_ext, flags)``."""
    runtime = runtime or _rt.load_runtime()
    np_dtype = np.dtype(dtype)
    arrays = [np.ascontiguousarray(x, np_dtype) for x in (tau, beta, p)]
    T = arrays[0].shape[0]
    if qd is not None:
        qd = np.ascontiguousarray(qd, np_dtype)
    out = np.empty((T, dep.n), np_dtype)
    flags = np.empty((T, dep.n), np.intc)
    cfg = c_config(dep, dtype, runtime)
    fn = getattr(runtime.lib, f"momobs_rollout_{'d' if dtype == 'float64' else 'f'}")
    status = fn(
        ctypes.addressof(cfg),
        T,
        *(a.ctypes.data for a in arrays),
        None if qd is None else qd.ctypes.data,
        out.ctypes.data,
        flags.ctypes.data,
    )
    if status != 0:
        raise ExportError(f"C runtime: {_rt.status_string(runtime, status)} (code {status})")
    return out, flags.astype(bool)


class OnlineObserver:
    """A deployed observer fed one sample at a time.

    Args:
      gains: a gains.json path, a gain pytree or a :class:`Deployment`; any other
        ``load_deployment`` argument (``thresholds``, ``calibration``, ``friction``,
        ``force``, ...) can be given as a keyword.
      dt: sample period (s); default the deployment's (the file's, or the robot's timestep).
      robot: a ``Robot`` (or a name/path): enables :meth:`step` from ``(q, qd, tau)``.
      backend: ``"auto"`` (C if a compiler is found, else numpy), ``"c"`` or ``"numpy"``.
      dtype: ``"float64"`` (default) or ``"float32"`` (the runtime's ``_f`` functions).

    Example:
      >>> import momobs_jax as mo
      >>> from momobs_jax.export import OnlineObserver
      >>> obs = OnlineObserver(mo.FirstOrderGains(K=25.0), dt=1e-3, thresholds=3.0)
      >>> est = obs.step_terms(tau=[0.0], beta=[0.0], p=[0.0])
      >>> est.tau_ext.tolist(), est.flags.tolist()
      ([0.0], [False])
    """

    def __init__(self, gains, dt=None, *, robot=None, backend: str = "auto",
                 dtype: str = "float64", **kwargs):  # fmt: skip
        if backend not in ("auto", "c", "numpy"):
            raise ExportError(f"backend must be 'auto', 'c' or 'numpy', got {backend!r}")
        if dtype not in ("float64", "float32"):
            raise ExportError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
        dep = load_deployment(gains, robot=robot, dt=dt, **kwargs)
        require(dep, "dt", "OnlineObserver")
        require(dep, "explicit", "OnlineObserver")
        self.deployment = dep
        self.n = dep.n
        self.dtype = np.dtype(dtype)
        self._robot = None
        self._reads_qd = _step_reads_qd(dep)
        self._fast: tuple | None = None  # the C backend's buffers and call (see _pick)
        self._mujoco = False  # step(q, qd, tau)'s terms in C (momobs_mujoco.h)
        if robot is not None:
            from momobs_jax.robots.load import load_robot
            from momobs_jax.robots.robot import Robot

            self._robot = robot if isinstance(robot, Robot) else load_robot(robot)
            self._terms = _terms_fn(self._robot)
        self.backend = self._pick(backend)
        self.reset()

    # -- backends ---------------------------------------------------------------------
    def _pick(self, backend: str) -> str:
        if backend == "numpy":
            return "numpy"
        try:
            runtime = self._mujoco_runtime() or _rt.load_runtime()
        except _rt.CompilerError:
            if backend == "c":
                raise
            return "numpy"
        dep, sfx = self.deployment, "d" if self.dtype == np.float64 else "f"
        self._runtime = runtime
        self._cfg = c_config(dep, str(self.dtype), runtime)
        words = -(-runtime.observer_size[str(self.dtype)] // 8)
        self._obs = (ctypes.c_double * words)()  # 8-byte aligned storage for momobs_d / _f
        status = getattr(runtime.lib, f"momobs_init_{sfx}")(
            ctypes.addressof(self._obs), ctypes.addressof(self._cfg)
        )
        if status != 0:
            raise ExportError(f"C runtime init: {_rt.status_string(runtime, status)}")
        self._c_reset = getattr(runtime.lib, f"momobs_reset_{sfx}")
        self._c_error_joint = getattr(runtime.lib, f"momobs_error_joint_{sfx}")
        self._buf = {k: np.zeros(dep.n, self.dtype) for k in ("tau", "beta", "p", "qd", "out")}
        self._flags = np.zeros(dep.n, np.bool_)  # the runtime writes bytes 0/1
        self._ptr = {k: v.ctypes.data for k, v in self._buf.items()}
        self._ptr["flags"] = self._flags.ctypes.data
        self._ptr["obs"] = ctypes.addressof(self._obs)
        size = getattr(runtime.lib, f"momobs_sizeof_bound_{sfx}")()
        self._bound = (ctypes.c_double * -(-size // 8))()
        # qd is bound always; the runtime reads it only with friction compensation on
        getattr(runtime.lib, f"momobs_bind_{sfx}")(
            ctypes.addressof(self._bound),
            *(self._ptr[k] for k in ("obs", "tau", "beta", "p", "qd", "out", "flags")),
        )
        self._bound_ref = ctypes.c_void_p(ctypes.addressof(self._bound))
        self._c_bound_step = getattr(runtime.lib, f"momobs_step_bound_{sfx}")  # (bound, dt)
        self._c_step_cfg = getattr(runtime.lib, f"momobs_step_bound_cfg_{sfx}")  # (bound)
        self._c_step_at = getattr(runtime.lib, f"momobs_step_bound_at_{sfx}")  # (bound)
        self._dt_cell = np.zeros(1, self.dtype)  # the dt momobs_step_bound_at reads
        getattr(runtime.lib, f"momobs_bind_dt_{sfx}")(
            ctypes.addressof(self._bound), self._dt_cell.ctypes.data
        )
        self._views = tuple(self._buf[k] for k in ("tau", "beta", "p", "qd", "out"))
        # step_terms' fast path, one attribute to read per call
        # (a reused byref(): ctypes passes it on without a conversion, the cheapest argument)
        self._fast = (*self._views, self._flags, dep.n, self._c_step_cfg, ctypes.byref(self._bound))
        if self._mujoco:
            self._bind_mujoco(runtime)
        return "c"

    def _mujoco_runtime(self):
        """The runtime with the terms in C (momobs_mujoco.h), where step(q, qd, tau) can use
        it: a robot, float64; None otherwise (then the JAX terms feed the plain runtime)."""
        self._mujoco = False
        if self._robot is None or self.dtype != np.float64:
            return None
        try:
            runtime = _rt.load_mujoco_runtime()
        except _rt.CompilerError:
            return None  # (no MuJoCo headers: the JAX terms)
        self._mujoco = True
        return runtime

    def _bind_mujoco(self, runtime) -> None:
        """The model's copy and workspace (momobs_dynamics_init), and step()'s bound call."""
        lib = runtime.lib
        self._dyn = (ctypes.c_double * -(-lib.momobs_sizeof_dynamics() // 8))()
        assert self._robot is not None
        status = lib.momobs_dynamics_init(ctypes.addressof(self._dyn),
                                          self._robot.mj_model._address)  # fmt: skip
        if status != 0:
            raise ExportError(f"C runtime dynamics: {_rt.status_string(runtime, status)}")
        weakref.finalize(self, lib.momobs_dynamics_free, self._dyn)  # (holds the buffer)
        self._mj_in = {k: np.zeros(self.n, np.float64) for k in ("q", "qd", "tau")}
        self._mj_bound = (ctypes.c_double * -(-lib.momobs_sizeof_bound_mujoco() // 8))()
        lib.momobs_bind_mujoco(
            ctypes.addressof(self._mj_bound), self._ptr["obs"], ctypes.addressof(self._dyn),
            *(self._mj_in[k].ctypes.data for k in ("q", "qd", "tau")), self._ptr["out"],
            self._ptr["flags"], self._dt_cell.ctypes.data,
        )  # fmt: skip
        self._mj_fast = (self._mj_in["q"], self._mj_in["qd"], self._mj_in["tau"],
                         lib.momobs_step_bound_mujoco, lib.momobs_step_bound_mujoco_at,
                         ctypes.byref(self._mj_bound))  # fmt: skip

    @property
    def inputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The ``(n,)`` input buffers ``(tau, beta, p, qd)`` that :meth:`step_inputs` reads:
        write a sample into them in place (``obs.inputs[0][:] = tau``), then step. On the C
        backend :meth:`step_terms` copies its arguments into these same buffers."""
        if self.backend == "c":
            return self._views[0], self._views[1], self._views[2], self._views[3]
        return self._np_in

    def step_inputs(self, dt=None) -> OnlineEstimate:
        """One sample from :attr:`inputs`, without copying anything: the fastest call from
        Python. The estimate's arrays are the observer's own output buffers, **reused**:
        overwritten by the next step (copy them to keep them). A sample with a NaN or
        infinite input, or one whose update would make the state or the estimate non-finite
        (a value too large: p = 1e308), raises :class:`ExportError` and leaves the state
        unchanged."""
        if self.backend == "c":
            if dt is None:
                status = self._c_step_cfg(self._bound_ref)
            else:
                _check_dt(dt)
                self._dt_cell[0] = dt
                status = self._c_step_at(self._bound_ref)
            if status < 0:
                self._raise_c(status, dt)
            return _new(OnlineEstimate, (self._views[4], self._flags))
        if dt is not None:
            _check_dt(dt)
        tau, beta, p, qd = self._np_in
        reads = self._reads_qd or self.deployment.friction is not None
        return self._numpy_step(tau, beta, p, qd if reads else None, dt)

    @property
    def offsets(self) -> np.ndarray:
        """The compensated torque offsets, ``(n,)`` in the runtime's sign (subtracted from
        the known torque, ``ObserverFriction.offset``); zeros without friction compensation."""
        fr = self.deployment.friction
        return np.zeros(self.n) if fr is None else np.asarray(fr.offset, np.float64).copy()

    def set_offsets(self, offset) -> None:
        """Compensate these torque offsets from now on (``(n,)`` or one for all, the
        runtime's sign: e.g. :class:`momobs_jax.export.OffsetTracker`'s estimate), keeping
        the friction as it was; the observer restarts at the next sample (its estimate
        starts from 0, free of the old bias). A non-finite value raises, naming it."""
        from momobs_jax.export.deploy import ObserverFriction, _finite_list

        o = _finite_list("offset", offset, self.n, positive=False)
        fr = self.deployment.friction  # (load_deployment's: every field (n,) already)
        if fr is None:
            zero = np.zeros(self.n)
            fr = ObserverFriction(viscous=zero, coulomb=zero, v_c=np.full(self.n, 1e-2), offset=o)
        self.deployment = self.deployment._replace(friction=fr._replace(offset=o))
        self._reads_qd = _step_reads_qd(self.deployment)
        self._fast = None
        self.backend = self._pick(self.backend)
        self.reset()

    def reset(self) -> None:
        """Forget the state: the next sample is sample 0 again."""
        if self.backend == "c":
            self._c_reset(self._ptr["obs"])
        self._started = False
        if not hasattr(self, "_np_in"):
            z = [np.zeros(self.n, self.dtype) for _ in range(4)]
            self._np_in = (z[0], z[1], z[2], z[3])
        self._x = np.zeros(self.n, self.dtype)
        self._y = np.zeros(self.n, self.dtype)
        self._z = np.zeros(self.n, self.dtype)  # FFO, DOB: f_(k-1); MO2: r_k (the C z)
        zero = np.zeros(self.n, self.dtype)
        self._P = (zero, zero, zero)  # KF: the predicted covariance (the C P11, P12, P22)
        self._qdd = zero  # state thresholds: the filtered acceleration (the C qdd)
        self._qd_prev = zero  # and the last accepted qd (the C qd_prev)

    # -- one sample -------------------------------------------------------------------
    def step(self, q, qd, tau, dt=None) -> OnlineEstimate:
        """One sample from measured ``q``, ``qd`` and motor torque ``tau`` (each ``(n,)``):
        the robot gives ``tau + qfrc_passive``, ``beta = C^T qd - g`` and ``p = M qd``.

        On the C backend in float64 the terms and the step are one C call (MuJoCo's C
        library on a copy of the robot's model, ``momobs_mujoco.h``; ``benchmarks/
        c_runtime.py``); otherwise the terms come from the robot under ``jax.jit``. A NaN
        or infinite ``q``, ``qd`` or ``tau`` raises :class:`ExportError` naming it, as does
        a sample whose terms or update would not be finite; the state is left as it was."""
        if self._robot is None:
            raise ExportError(
                "step(q, qd, tau) needs a robot (OnlineObserver(..., robot=...)); without one "
                "call step_terms(tau, beta, p)"
            )
        if self.backend == "c" and self._mujoco:
            b_q, b_qd, b_tau, call, call_at, ref = self._mj_fast
            for name, x, buf in (("q", q, b_q), ("qd", qd, b_qd), ("tau", tau, b_tau)):
                try:  # len(): a scalar or an (n, k) array must not broadcast into the buffer
                    ok = len(x) == self.n
                    if ok:
                        buf[...] = x
                except (TypeError, ValueError):
                    ok = False
                if not ok:
                    buf[...] = self._sample(name, x)  # names the argument and the shape
            if dt is None:
                status = call(ref)
            else:
                if type(dt) is not float:
                    _check_dt(dt)
                self._dt_cell[0] = dt
                status = call_at(ref)
            if status < 0:
                self._raise_mujoco(status, dt)
            return _new(OnlineEstimate, (self._views[4].copy(), self._flags.copy()))
        tau_known, beta, p = self._terms(np.asarray(q), np.asarray(qd), np.asarray(tau))
        return self.step_terms(tau_known, beta, p, qd=qd, dt=dt)

    def wrench(self, q, tau_ext, *, body: int = -1, site: int = -1, damping: float = 1e-3):
        """``(6,)`` force (N) and torque (N·m) on the robot that explain ``tau_ext`` at
        ``site``'s origin or ``body``'s centre of mass at configuration ``q``, in that site's
        or body's axes, the torque about its origin (``momobs_wrench_d`` of
        ``momobs_mujoco.h``: the damped least squares of :func:`momobs_jax.sim.estimation.
        wrench`, in C). Needs the C terms (a robot, the C backend, float64); ``body`` and
        ``site`` are ids (``site`` >= 0 takes precedence)."""
        if not self._mujoco or self.backend != "c":
            raise ExportError("wrench() needs step(q, qd, tau) on the C backend in float64")
        q = np.ascontiguousarray(q, np.float64)
        tau = np.ascontiguousarray(tau_ext, np.float64)
        if tau.shape != (self.n,) or q.shape != (self.n,):
            raise ExportError(f"q and tau_ext must be ({self.n},), got {q.shape}, {tau.shape}")
        out = np.empty(6)
        status = self._runtime.lib.momobs_wrench_d(
            ctypes.addressof(self._dyn), q.ctypes.data, body, site, tau.ctypes.data, damping,
            out.ctypes.data,
        )  # fmt: skip
        if status != 0:
            raise ExportError(f"wrench: {_rt.status_string(self._runtime, status)}")
        return out

    def _raise_mujoco(self, status: int, dt=None):
        """The C (q, qd, tau) step's refusal, as an ExportError naming what was wrong."""
        if status == _rt.STATUS_DT and dt is not None:
            _check_dt(dt)
        names = ("q", "qd", "tau")
        if status == _rt.STATUS_INPUT:
            for name in names:
                _check_finite(name, self._mj_in[name])
            raise ExportError(
                "sample refused: the dynamics terms at this q, qd came out NaN or infinite "
                f"(q {self._mj_in['q'].tolist()}); the observer's state is unchanged"
            )
        if status == _rt.STATUS_OVERFLOW:
            joint = self._c_error_joint(self._ptr["obs"])
            tau, beta, p = (np.zeros(self.n) for _ in range(3))
            self._runtime.lib.momobs_dynamics_last(
                ctypes.addressof(self._dyn), tau.ctypes.data, beta.ctypes.data, p.ctypes.data
            )
            raise _overflow(joint, tau, beta, p, self._mj_in["qd"] if self._reads_qd else None)
        raise ExportError(f"C runtime step: {_rt.status_string(self._runtime, status)}")

    def step_terms(self, tau, beta, p, qd=None, dt=None) -> OnlineEstimate:
        """One sample from the known torque, ``beta = C^T qd - g`` and ``p = M qd`` (each
        ``(n,)``: n numbers, one per joint); ``qd`` is needed with friction compensation (and
        ignored without it); ``dt`` (s) is the period the update after this sample covers
        (default the configured one).

        The estimate's arrays are fresh copies, the caller's to keep (:meth:`step_inputs`
        returns the reused buffers instead). Input of the wrong size, NaN or infinite values,
        or a ``dt`` that is not finite and > 0 raise :class:`ExportError` naming the argument;
        a finite sample whose update would make the state or the estimate NaN or infinite
        (p = 1e308, or 3e38 in float32) raises it naming the joint and the sample's values;
        either way the state is left as it was, on both backends. On the C backend, ``(n,)``
        arrays take the fast path: three n-element copies into :attr:`inputs` and one ctypes
        call of one argument (a ``dt`` of its own is written into a cell the runtime reads),
        the finite checks done in C (``benchmarks/c_runtime.py``: under 5 us per 7-joint
        step); other shapes holding n values are converted first.
        """
        fast = self._fast
        if fast is not None:
            b_tau, b_beta, b_p, b_qd, out, flags, n, call, ref = fast
            try:
                # len() is the cheap half of the shape check: an (n, k) array fails the
                # assignment into an (n,) buffer below, and a (1,) or () one fails len()
                ready = len(tau) == n and len(beta) == n and len(p) == n
                if ready:
                    ready = len(qd) == n if qd is not None else not self._reads_qd
                if ready:
                    b_tau[...] = tau
                    b_beta[...] = beta
                    b_p[...] = p
                    if qd is not None:
                        b_qd[...] = qd
                    elif self.deployment.friction is not None:  # offsets alone: qd unused
                        b_qd[...] = 0.0
            except (AttributeError, TypeError, ValueError):
                ready = False  # not (n,) arrays of numbers: the general path says what is wrong
            if ready:
                if dt is None:
                    status = call(ref)
                else:
                    if type(dt) is not float:  # a float's finite and > 0 checks are in C
                        _check_dt(dt)
                    self._dt_cell[0] = dt
                    status = self._c_step_at(ref)
                if status < 0:
                    self._raise_c(status, dt)
                return _new(OnlineEstimate, (out.copy(), flags.copy()))
        return self._step_general(tau, beta, p, qd, dt)

    def _step_general(self, tau, beta, p, qd, dt) -> OnlineEstimate:
        # any input step_terms accepts: validated and converted here, then either backend
        if dt is None:
            dt = self.deployment.dt
        else:
            _check_dt(dt)
        tau, beta, p = self._sample("tau", tau), self._sample("beta", beta), self._sample("p", p)
        if qd is not None:
            qd = self._sample("qd", qd)
        elif self._reads_qd:
            raise ExportError(_NEEDS_QD)
        elif self.deployment.friction is not None:  # offsets alone: the runtime reads a qd
            qd = np.zeros(self.n, self.dtype)
        if self.backend == "c":
            b_tau, b_beta, b_p, b_qd, out = self._views
            b_tau[...] = tau
            b_beta[...] = beta
            b_p[...] = p
            if qd is not None:
                b_qd[...] = qd
            status = self._c_bound_step(self._bound_ref, dt)
            if status < 0:
                self._raise_c(status)
            return _new(OnlineEstimate, (out.copy(), self._flags.copy()))
        return self._numpy_step(tau, beta, p, qd, dt)

    def _sample(self, name: str, x) -> np.ndarray:
        try:
            a = np.asarray(x, self.dtype)
        except (TypeError, ValueError) as err:
            raise ExportError(f"{name} must be {self.n} numbers (one per joint): {err}") from None
        if a.size != self.n:
            raise ExportError(
                f"{name} must hold {self.n} values (one per joint, shape ({self.n},)), got "
                f"shape {a.shape}"
            )
        return a if a.shape == (self.n,) else a.reshape(self.n)

    def _raise_c(self, status: int, dt=None):
        if status == _rt.STATUS_DT and dt is not None:
            _check_dt(dt)  # names the value
        if status == _rt.STATUS_INPUT:  # the C step refused a non-finite sample: which one
            names = ("tau", "beta", "p", "qd") if self._reads_qd else ("tau", "beta", "p")
            for name, buf in zip(names, self._views, strict=False):
                _check_finite(name, buf)
        if status == _rt.STATUS_OVERFLOW:  # the joint the C step refused the sample at
            joint = self._c_error_joint(self._ptr["obs"])
            tau, beta, p, qd = self._views[:4]
            raise _overflow(joint, tau, beta, p, qd if self._reads_qd else None)
        raise ExportError(f"C runtime step: {_rt.status_string(self._runtime, status)}")

    def _numpy_step(self, tau, beta, p, qd, dt) -> OnlineEstimate:
        # the C runtime's arithmetic, element for element and in its order, and its checks:
        # a non-finite input, or an update that would leave the state or the estimate
        # non-finite, is refused before the state is touched
        dep, f = self.deployment, self.dtype.type
        dt = f(dep.dt if dt is None else dt)
        _check_finite("tau", tau)
        _check_finite("beta", beta)
        _check_finite("p", p)
        t = tau
        if self._reads_qd:
            if qd is None:
                raise ExportError(_NEEDS_QD)
            _check_finite("qd", qd)
        if dep.friction is not None:
            fr = dep.friction
            v, c, vc, o = (np.asarray(a, self.dtype) for a in fr)
            # libm's tanh (tanhf in float32), as the C runtime calls it (numpy's SIMD tanh,
            # or a double tanh rounded to float, may round otherwise)
            tanh = math.tanh if self.dtype == np.float64 else _tanhf()
            th = np.array([tanh(float(x)) for x in qd / vc], self.dtype)
            with np.errstate(over="ignore", invalid="ignore"):
                t = tau - ((v * qd + c * th) + o)
        x, y, z = self._x, self._y, self._z
        P11, P12, P22 = self._P
        momentum = dep.observer in ("SOSM", "SOSML", "ESO", "DOB", "KFSS", "KF")  # x: p_0
        g = {k: np.asarray(v, self.dtype) for k, v in dep.gains._asdict().items()}
        if not self._started:  # init(gains, first sample) of the library
            zero = np.zeros(self.n, self.dtype)
            x, y, z = (p.copy(), zero, zero) if momentum else (zero, p.copy(), zero)
            if dep.observer == "KF":  # the prior: variance R on p_0, Q x 1 s on d = 0
                P11, P12, P22 = g["R"].copy(), zero, g["Q"].copy()
        nz, nP = z, (P11, P12, P22)
        with np.errstate(over="ignore", invalid="ignore"):
            if dep.observer in ("FO", "FFO"):
                out = g["K"] * ((p - y) - x)
                nx, ny = x + dt * ((t + beta) + out), y
                if dep.observer == "FFO":  # the low-pass of r
                    out = nz = z + (g["W"] * dt) * (out - z)
            elif dep.observer == "KFSS":  # update with p_k, then predict
                innovation = p - x
                p_now = x + g["L1"] * innovation
                out = ny = y + g["L2"] * innovation
                nx = p_now + dt * ((t + beta) + out)
            elif dep.observer == "KF":  # update with p_k (gains P C^T / S), then predict
                S = P11 + g["R"]
                k1, k2 = P11 / S, P12 / S
                innovation = p - x
                p_now = x + k1 * innovation
                a11, a12 = P11 * (g["R"] / S), P12 * (g["R"] / S)
                a22 = P22 - k2 * P12  # the updated covariance
                out = ny = y + k2 * innovation
                nx = p_now + dt * ((t + beta) + out)
                two = self.dtype.type(2)
                nP = (a11 + dt * (two * a12 + dt * a22), a12 + dt * a22, a22 + g["Q"] * dt)
            elif dep.observer == "DOB":
                out = nz = z + (g["G"] * (p - x) - (g["G"] * dt) * (y + z))
                nx, ny = p.copy(), t + beta
            elif dep.observer == "ESO":
                e = p - x
                w = g["W0"]
                out = ny = y + dt * ((w * w) * e)
                nx = x + dt * (((t + beta) + y) + (self.dtype.type(2) * w) * e)
            elif dep.observer == "MO2":
                e = (p - y) - x
                out = nz = z + dt * (g["K1"] * (g["K2"] * e - z))
                nx, ny = x + dt * ((t + beta) + z), y
            else:
                S1, T1 = (g["S1"], g["T1"]) if "S1" in g else (g["S"], g["T"])
                zero = np.zeros(self.n, self.dtype)
                S2, T2 = (g["S2"], g["T2"]) if "S2" in g else (zero, zero)
                e = x - p
                s = np.sign(e)
                root = s * np.sqrt(np.abs(e))
                p_hat_dot = (((t + beta) - T1 * root) - T2 * e) + y
                sigma_dot = (-S1) * s - S2 * e
                out = y
                nx, ny = x + dt * p_hat_dot, y + dt * sigma_dot
        bad = ~(np.isfinite(nx) & np.isfinite(ny) & np.isfinite(nz))  # and so the estimate
        bad |= ~(np.isfinite(nP[0]) & np.isfinite(nP[1]) & np.isfinite(nP[2]))
        if bad.any():
            raise _overflow(int(np.argmax(bad)), tau, beta, p,
                            qd if dep.friction is not None else None)  # fmt: skip
        rule = dep.state_thresholds
        if rule is not None:  # the C runtime's (and momobs_jax.detection's) rule
            assert qd is not None
            lam = f(1.0 - math.exp(-2.0 * math.pi * float(f(rule.qdd_cutoff)) * float(dt)))
            with np.errstate(over="ignore", invalid="ignore"):
                if self._started:
                    a = self._qdd + lam * ((qd - self._qd_prev) / dt - self._qdd)
                else:
                    a = np.zeros(self.n, self.dtype)
                k = [np.asarray(x, self.dtype) for x in (rule.base, rule.qd_gain, rule.qdd_gain,
                                                          rule.tau_gain)]  # fmt: skip
                h = ((k[0] + k[1] * np.abs(qd)) + k[2] * np.abs(a)) + k[3] * np.abs(tau)
            bad = ~(np.isfinite(a) & np.isfinite(h))
            if bad.any():
                raise _overflow(int(np.argmax(bad)), tau, beta, p, qd)
            self._qdd, self._qd_prev = a, qd.copy()
        self._x, self._y, self._z, self._P, self._started = nx, ny, nz, nP, True
        if dep.thresholds is None:
            flags = np.zeros(self.n, bool)
        elif rule is not None:
            flags = np.abs(out) > h
        else:
            flags = np.abs(out) > dep.thresholds.astype(self.dtype)
        return OnlineEstimate(np.array(out, self.dtype), flags)


def _step_reads_qd(dep: Deployment) -> bool:
    """Whether a step needs qd: state-dependent thresholds, or friction with a viscous or
    Coulomb part (offsets alone do not)."""
    fr = dep.friction
    moving = fr is not None and bool(np.any(fr.viscous) or np.any(fr.coulomb))
    return moving or dep.state_thresholds is not None


_NEEDS_QD = "friction compensation and state-dependent thresholds need qd (step_terms(..., qd=...))"
_new = tuple.__new__  # OnlineEstimate(a, b) without NamedTuple's Python-level __new__


@functools.cache
def _tanhf():
    """libm's ``tanhf`` (what the C runtime's float32 step calls), or the double ``tanh``
    where no C math library can be loaded (then within an ulp of it)."""
    name = ctypes.util.find_library("m")
    try:
        f = ctypes.CDLL(name).tanhf if name else None
    except (OSError, AttributeError):
        f = None
    if f is None:
        return math.tanh
    f.argtypes, f.restype = [ctypes.c_float], ctypes.c_float
    return f


def _check_dt(dt) -> None:
    real = isinstance(dt, (int, float, np.integer, np.floating)) and not isinstance(dt, bool)
    if not (real and math.isfinite(dt) and dt > 0):
        raise ExportError(f"dt must be finite and > 0 (s), got {dt!r}")


def _check_finite(name: str, x: np.ndarray) -> None:
    if all(map(math.isfinite, x.tolist())):  # a fifth of np.isfinite's cost on 7 values
        return
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise ExportError(
            f"{name} must be finite: joint {bad[0]} is {x[bad[0]]} (sample refused, the "
            "observer's state is unchanged)"
        )


def _overflow(joint: int, tau, beta, p, qd) -> ExportError:
    """The refusal of a finite sample whose update would leave the state non-finite (both
    backends: one message)."""
    values = f"tau {tau[joint]:.6g}, beta {beta[joint]:.6g}, p {p[joint]:.6g}"
    if qd is not None:
        values += f", qd {qd[joint]:.6g}"
    return ExportError(
        f"sample refused: it would make the observer's state or estimate NaN or infinite at "
        f"joint {joint} ({values}: a value too large); the observer's state is unchanged"
    )


def _terms_fn(robot):
    """``(q, qd, tau) -> (tau + passive, C^T qd - g, M qd)`` at one sample, jitted, as numpy."""
    import jax

    @jax.jit
    def terms(q, qd, tau):
        t = robot.terms(q, qd)
        return tau + t.passive, t.coriolis_transpose - t.gravity, t.M @ qd

    def call(q, qd, tau):
        out = terms(q, qd, tau)
        return tuple(np.asarray(x, np.float64) for x in out)

    return call
