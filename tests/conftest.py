"""Test configuration.

MJX on the CPU needs ``--xla_cpu_use_fusion_emitters=false`` with jaxlib 0.10 (20-100x faster
rollouts, same results; docs/environment.md); it must be set before JAX starts its backend,
so it is set here, at collection, not in the library. Newer jaxlibs (the GPU image's 0.11)
do not know the flag and would refuse to start with it, so it is set for jaxlib < 0.11 only.
"""

import importlib.metadata
import os
import typing


def _jaxlib_older_than(major: int, minor: int) -> bool:
    try:
        version = importlib.metadata.version("jaxlib").split(".")
    except importlib.metadata.PackageNotFoundError:
        return False
    return (int(version[0]), int(version[1])) < (major, minor)


if _jaxlib_older_than(0, 11) and "xla_cpu_use_fusion_emitters" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()

# JAX's persistent compilation cache, shared by this run's xdist workers, the notebook and CLI
# subprocesses, and later runs: most of the suite's time is XLA compiling MJX rollouts, and a
# warm cache halves a compile-bound module's time (same executables, so the same results).
# Set JAX_COMPILATION_CACHE_DIR to choose the folder, or to "" to run without it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache_home = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(_cache_home, "momobs-jax", "jax")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")

# jaxtyping's shape annotations (momobs_jax._types) checked at run time by beartype: the hook
# rewrites momobs_jax's modules as they are imported, so it is installed here, before anything
# imports the package (this file is loaded first, by every xdist worker too). A wrong shape
# fails the call with a jaxtyping.TypeCheckError naming the argument and its dimensions.
# Arguments annotated Validated[...] are left to the function's own check (its one-line
# message is the one users see); PEP 484's numeric tower is on (an int passes for a float).
# Scope: the packages below (the rest of the package is not yet clean under it), or the
# comma-separated module prefixes in MOMOBS_TYPECHECK_SCOPE (e.g. "momobs_jax" for all of it).
TYPECHECKED = os.environ.get(
    "MOMOBS_TYPECHECK_SCOPE",
    "momobs_jax.observers,momobs_jax.theory,momobs_jax.metrics,momobs_jax._checks",
).split(",")


def typechecked(fn):
    """The hook's type checker: beartype on ``fn`` less its ``Validated[...]`` arguments."""
    hints = getattr(fn, "__annotations__", None) or {}
    kept = {name: hint for name, hint in hints.items() if not _validated(hint)}
    if len(kept) < len(hints):
        fn.__annotations__ = kept  # fn is the checking stub jaxtyping generates, not the source
    return _beartype(fn)


def _validated(hint) -> bool:
    # by name: momobs_jax._types may be mid-import (itself under the hook) when this runs
    marks = hint.__metadata__ if typing.get_origin(hint) is typing.Annotated else ()
    return any(f"{type(m).__module__}.{type(m).__name__}" == "momobs_jax._types._Validated"
               for m in marks)  # fmt: skip


import beartype  # noqa: E402
from jaxtyping import install_import_hook  # noqa: E402

_beartype = beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))
install_import_hook(TYPECHECKED, "conftest.typechecked")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (opt-in, scoped to the test)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def strict_promotion():
    """Forbid implicit dtype promotion (equinox's convention), so dtype slips fail loudly."""
    with jax.numpy_dtype_promotion("strict"):
        yield


def euler_momentum(tau_ext, dt, tau=None, p0=0.0):
    """``p_{k+1} = p_k + dt (tau_k + tau_e,k)``: the momentum of a point mass under explicit
    Euler, the plant for which the discrete observers' closed forms hold exactly."""
    tau_ext = np.asarray(tau_ext, dtype=np.float64)
    drive = tau_ext if tau is None else tau_ext + np.asarray(tau, dtype=np.float64)
    p = np.concatenate([np.zeros_like(drive[:1]), np.cumsum(drive[:-1], axis=0) * dt]) + p0
    return p


def step_signal(n_samples, dt, amplitude, t_step, n_joints=1):
    """``(T, n)`` step of ``amplitude`` from ``t_step`` on."""
    t = np.arange(n_samples) * dt
    return np.repeat(np.where(t >= t_step - dt / 2, amplitude, 0.0)[:, None], n_joints, axis=1)


def load_and_bump(robot, n: int = 800):
    """arm7's test motion: a sinusoid from the first keyframe, a mass-spring load (1 kg,
    1.8 Hz) hanging from link 7 from t = 0.1 s (a wrench on ``link7``), and a smooth 2 N·m
    bump on joint 4 at 0.5 s. Returns ``(reference, disturbance)``."""
    import jax.numpy as jnp

    import momobs_jax as mo

    dt = robot.dt
    t = np.arange(n) * dt
    q0 = robot.mj_model.key_qpos[0]
    ref = mo.sinusoid_reference(q0, np.array([0.3, 0.2, 0, 0.2, 0, 0, 0]), 0.5, n, dt)
    w = np.zeros((n, 6))
    w[:, 2] = np.where(t >= 0.1, mo.profiles.mass_spring(t - 0.1, 1.0, 1.8, 0.01), 0.0)
    tau_j = np.zeros((n, 7))
    tau_j[:, 3] = mo.profiles.smooth_bump(t, 0.5, 0.2, 2.0)
    return ref, mo.Disturbance(jnp.asarray(tau_j), jnp.asarray(w))


def assert_same_run(native, mjx, rtol=1e-9, inputs=None, mjx_inputs=None):
    """The MuJoCo C simulator's run (``sim.native.simulate_batch``, one seed) equals the MJX
    scan's field by field, to ``rtol`` of each field's largest magnitude (float64); and the
    observer inputs, if given. Returns the fields that are not identically zero."""

    def fields(traj):
        out = {f: getattr(traj, f) for f in traj._fields if f != "truth"}
        out.update({f"truth.{f}": getattr(traj.truth, f) for f in traj.truth._fields})
        return out

    live = []
    pairs = list(zip(fields(native).items(), fields(mjx).values(), strict=True))
    if inputs is not None:
        pairs += [
            ((f"inputs.{f}", a), b)
            for f, a, b in zip(inputs._fields, inputs, mjx_inputs, strict=True)
        ]
    for (name, a), b in pairs:
        a, b = np.asarray(a)[0], np.asarray(b)
        assert a.shape == b.shape, (name, a.shape, b.shape)
        scale = np.max(np.abs(b)) if b.size else 0.0
        np.testing.assert_allclose(a, b, rtol=0, atol=rtol * max(scale, 1e-12), err_msg=name)
        if scale > 0:
            live.append(name)
    return live


# Module-scoped fixtures that are cheap to build twice: a test that needs only these may run
# on any xdist worker.
CHEAP_SHARED = {"float64", "arm7", "robot"}


def _shares_expensive_fixture(item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(
        defs and defs[-1].scope in ("module", "package", "session") and name not in CHEAP_SHARED
        for name, defs in info.name2fixturedefs.items()
    )


def pytest_collection_modifyitems(config, items):
    """Marks and, under pytest-xdist (`make test`: `-n 2 --dist loadgroup`), scheduling:

    - tests that share an expensive module-scoped fixture (a simulated run, a study) are one
      xdist group per module, so that fixture is built, and its functions compiled, once;
    - every other test is scheduled on its own (the notebooks run two at a time);
    - slow tests are sent first, so the long ones do not end up last on one worker.
    """
    if not hasattr(config, "workerinput"):  # not an xdist worker: collection order
        return
    for item in items:
        if _shares_expensive_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="module")
def sim():
    """The simulated arm7 log of the log tests (tests/robot_log.py), once per module."""
    from robot_log import simulated_log

    return simulated_log()


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The tiny study of tests/cases.py, uninterrupted: the reference every recovery of a
    study folder must reproduce."""
    from cases import tiny

    from momobs_jax.studies.runner import check_study_config, run_study

    out = tmp_path_factory.mktemp("whole") / "study"
    return run_study(check_study_config(tiny()), out, progress=False), out
