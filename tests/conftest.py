"""Test configuration.

MJX on the CPU needs ``--xla_cpu_use_fusion_emitters=false`` with jaxlib 0.10 (20-100x faster
rollouts, same results; docs/environment.md); it must be set before JAX starts its backend,
so it is set here, at collection, not in the library. Newer jaxlibs (the GPU image's 0.11)
do not know the flag and would refuse to start with it, so it is set for jaxlib < 0.11 only.
"""

import importlib.metadata
import os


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
