"""beta on a Franka (issue 30): momobs_franka.hpp and the libfranka example program against
the library, on arm7 (the Panda's kinematics and identified inertia).

libfranka's ``franka::Model`` gives ``M(q)``, ``C(q, qd) qd`` and ``g(q)``; the observers need
``beta = C^T qd - g = Mdot qd - C qd - g``, with ``Mdot`` from successive mass matrices
(momobs_jax/export/c/momobs_franka.hpp; docs/export.md, "beta on a Franka (libfranka)").

What stands in for libfranka: MuJoCo's C library evaluates arm7 along an analytic smooth
motion ``q = q0 + a (1 - cos 2 pi f t)`` (``qd``, ``qdd`` analytic) and gives the Model's three
outputs (``mj_fullM``; ``qfrc_bias`` at ``qd`` minus at 0; ``qfrc_bias`` at 0).
``tests/data/franka/include/franka/`` declares the libfranka calls the example makes (their
upstream signatures, nothing else) and ``tests/data/franka/franka_stub.cpp`` defines them by
replaying that table. References, independent of the header's time differences:

- fast lane: ``C^T qd - g`` with ``Mdot qd`` by a five-point central difference of
  ``mj_fullM`` along ``qd`` in configuration space (step 5e-4 in ``s`` of ``q + s qd``):
  within 9e-12 N·m of the library's beta here (measured when written; the library's terms
  equal MuJoCo C's to 1e-12, tests/export/test_mujoco_runtime.py, so no slow lane repeats
  that comparison through reverse-mode MJX).

The tolerance on beta is the finite-difference error's leading term, computed from ``M(q(t))``
sampled around each instant (``-(h^2/3) M''' qd`` for the second-order difference,
``-(h/2) M'' qd`` for the backward one), and the order is measured by halving the period.
"""

import shutil
import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.export import to_c_header
from momobs_jax.export.runtime import C_DIR

CXX = next((c for c in (shutil.which(n) for n in ("g++", "c++", "clang++")) if c), None)
pytestmark = pytest.mark.skipif(CXX is None, reason="no C++ compiler (g++, c++, clang++) found")
CXXFLAGS = ["-std=c++17", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off"]
FRANKA = Path(__file__).parents[1] / "data" / "franka"

# the motion: q0 = arm7's first keyframe, per-joint amplitude (rad) and frequency (Hz)
AMPLITUDE = np.array([0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6])
FREQ = np.array([0.5, 0.7, 0.6, 0.9, 0.8, 1.0, 1.1])
T_END = 1.0  # s
FO = mo.FirstOrderGains(np.linspace(30.0, 80.0, 7))
THRESHOLD = 1.5  # N·m
OK, WARMING_UP, BAD_TIME, NON_FINITE = 0, 1, -1, -2  # momobs::FrankaBetaStatus


def motion(q0, t):
    """``q, qd, qdd`` of ``q0 + a (1 - cos w t)`` at times ``t``, each ``(T, 7)``."""
    w, t = 2 * np.pi * FREQ, np.asarray(t, float)[:, None]
    return (q0 + AMPLITUDE * (1 - np.cos(w * t)), AMPLITUDE * w * np.sin(w * t),
            AMPLITUDE * w**2 * np.cos(w * t))  # fmt: skip


def external_torque(t):
    """A 4 N·m smooth push on joint 4 at 0.3 s and -3 N·m on joint 2 at 0.55 s (sin^2, 0.3 s)."""
    out = np.zeros((len(t), 7))
    for j, t0, amp in ((3, 0.3, 4.0), (1, 0.55, -3.0)):
        s = np.clip((t - t0) / 0.3, 0.0, 1.0)
        out[:, j] = amp * np.sin(np.pi * s) ** 2
    return out


class Arm7C:
    """arm7 through MuJoCo's C library: what libfranka's Model returns, and the references."""

    def __init__(self, m):
        self.m, self.d = m, mujoco.MjData(m)

    def _forward(self, q, qd):
        self.d.qpos[:], self.d.qvel[:] = q, qd
        mujoco.mj_forward(self.m, self.d)
        return self.d.qfrc_bias.copy()

    def mass(self, q):
        self._forward(q, np.zeros(7))
        M = np.zeros((7, 7))
        mujoco.mj_fullM(self.m, self.d, M)
        return M

    def franka(self, q, qd):
        """``mass``, ``coriolis`` (= C qd) and ``gravity`` as libfranka gives them, (T, ...)."""
        M = np.array([self.mass(x) for x in q])
        g = np.array([self._forward(x, np.zeros(7)) for x in q])
        c = np.array([self._forward(x, v) for x, v in zip(q, qd, strict=True)]) - g
        return M, c, g

    def beta_reference(self, q, qd, c, g, s=5e-4):
        """``C^T qd - g = Mdot qd - C qd - g``, ``Mdot qd`` by the five-point central difference
        of ``M(q + s' qd) qd`` in ``s'`` (independent of the header's differences in time)."""
        out = []
        for x, v, ck, gk in zip(q, qd, c, g, strict=True):
            Ms = [self.mass(x + k * s * v) for k in (-2, -1, 1, 2)]
            m_dot = (Ms[0] - 8 * Ms[1] + 8 * Ms[2] - Ms[3]) / (12 * s)
            out.append(m_dot @ v - ck - gk)
        return np.array(out)

    def mass_derivatives(self, q0, t, delta=1e-3):
        """``M''(t)`` and ``M'''(t)`` of ``M(q(t))`` along the motion by central differences in
        time of step ``delta`` (errors ~(w delta)^2 relative: ~5e-5 here)."""
        f = {k: np.array([self.mass(x) for x in motion(q0, t + k * delta)[0]])
             for k in (-2, -1, 0, 1, 2)}  # fmt: skip
        d2 = (-f[2] + 16 * f[1] - 30 * f[0] + 16 * f[-1] - f[-2]) / (12 * delta**2)
        d3 = (f[2] - 2 * f[1] + 2 * f[-1] - f[-2]) / (2 * delta**3)
        return d2, d3


@pytest.fixture(scope="module")
def arm7_c():
    return Arm7C(mo.load_robot("arm7").mj_model)


def sampled(arm7_c, dt):
    """The motion sampled at period ``dt``: times, q, qd, qdd, the Model's outputs, the
    reference beta and the leading terms of both schemes' errors."""
    q0 = arm7_c.m.key_qpos[0].copy()
    t = np.arange(round(T_END / dt)) * dt
    q, qd, qdd = motion(q0, t)
    M, c, g = arm7_c.franka(q, qd)
    d2, d3 = arm7_c.mass_derivatives(q0, t)
    return {
        "t": t, "q": q, "qd": qd, "qdd": qdd, "M": M, "c": c, "g": g,
        "beta": arm7_c.beta_reference(q, qd, c, g),
        "lead": {"bdf2": -(dt**2 / 3) * np.einsum("kij,kj->ki", d3, qd),
                 "backward": -(dt / 2) * np.einsum("kij,kj->ki", d2, qd)},
    }  # fmt: skip


@pytest.fixture(scope="module")
def runs(arm7_c):
    return {rate: sampled(arm7_c, 1.0 / rate) for rate in (1000, 2000)}


def compile_cxx(sources, exe, include=()):
    flags = [*CXXFLAGS, "-I", str(C_DIR), *(f"-I{d}" for d in include)]
    res = subprocess.run([CXX, *flags, *map(str, sources), "-o", str(exe)], capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    return exe


@pytest.fixture(scope="module")
def beta_replay(tmp_path_factory):
    exe = tmp_path_factory.mktemp("franka") / "beta_replay"
    return compile_cxx([FRANKA / "beta_replay.cpp"], exe)


def replay(exe, scheme, t, M, c, g, qd, folder):
    """momobs_franka.hpp on rows (t, M column-major, c, g, qd): status, beta, p, Mdot qd."""
    mass = np.transpose(M, (0, 2, 1)).reshape(len(t), 49)  # column-major, as libfranka
    np.concatenate([t[:, None], mass, c, g, qd], axis=1).astype("=f8").tofile(folder / "in.bin")
    subprocess.run([exe, scheme, folder / "in.bin", folder / "out.bin"], check=True)
    out = np.fromfile(folder / "out.bin", "=f8").reshape(len(t), 22)
    return out[:, 0].astype(int), out[:, 1:8], out[:, 8:15], out[:, 15:22]


@pytest.mark.parametrize(("scheme", "order"), [("bdf2", 2), ("backward", 1)])
def test_beta_error_is_the_predicted_one_and_of_its_order(beta_replay, runs, tmp_path, scheme,
                                                          order):  # fmt: skip
    """At 1 and 2 kHz: the first ``order`` samples warm up (beta NaN, p valid), then beta's
    error is the leading term of the difference's error to 5 % of its size, and halving the
    period divides the largest error by 2^order."""
    worst = {}
    for rate, r in runs.items():
        status, beta, p, _ = replay(beta_replay, scheme, r["t"], r["M"], r["c"], r["g"], r["qd"],
                                    tmp_path)  # fmt: skip
        assert status[:order].tolist() == [WARMING_UP] * order and (status[order:] == OK).all()
        assert np.isnan(beta[:order]).all()
        np.testing.assert_allclose(p, np.einsum("kij,kj->ki", r["M"], r["qd"]), atol=1e-12)
        err, lead = beta[order:] - r["beta"][order:], r["lead"][scheme][order:]
        assert np.max(np.abs(err - lead)) <= 0.05 * np.max(np.abs(lead)) + 1e-10, rate
        worst[rate] = np.max(np.abs(err))
    ratio = worst[1000] / worst[2000]
    assert 0.9 * 2**order <= ratio <= 1.1 * 2**order, (worst, ratio)
    # the size of it, as docs/export.md and momobs_franka.hpp state it
    expected = {"bdf2": (5.5e-5, 1.4e-5), "backward": (1.3e-2, 6.5e-3)}[scheme]
    np.testing.assert_allclose([worst[1000], worst[2000]], expected, rtol=0.05)


def test_lost_packets_gaps_bad_times_and_non_finite_samples(beta_replay, runs, tmp_path):
    """Lost packets (a 2 and a 3 ms step) are differenced with the unequal-step formula, whose
    error is its own leading term ``-(h1 (h1 + h2) / 6) M''' qd``; a step over max_step (10 ms)
    restarts the history (two samples warm up); a repeated time and a NaN are refused
    (beta and p NaN) and leave the history as it was."""
    r = runs[1000]
    keep = np.ones(len(r["t"]), bool)
    keep[[300, 500, 501]] = False  # lost packets
    keep[700:720] = False  # a 21 ms gap
    src = np.flatnonzero(keep)  # the sample each row is
    bad = int(np.searchsorted(src, 850))
    rows = np.r_[np.arange(bad + 1), bad, bad, np.arange(bad + 1, len(src))]
    t, M, c, g, qd = (r[k][src][rows].copy() for k in ("t", "M", "c", "g", "qd"))
    c[bad + 2, 2] = np.nan  # rows bad + 1 (the same time again) and bad + 2 (a NaN): refused
    status, beta, p, _ = replay(beta_replay, "bdf2", t, M, c, g, qd, tmp_path)

    assert status[bad + 1] == BAD_TIME and status[bad + 2] == NON_FINITE
    assert np.isnan(beta[bad + 1 : bad + 3]).all() and np.isnan(p[bad + 1 : bad + 3]).all()
    accepted = np.r_[np.arange(bad + 1), np.arange(bad + 3, len(rows))]
    st, b, sample = status[accepted], beta[accepted], src[rows[accepted]]
    restart = int(np.searchsorted(sample, 720))
    expected = np.full(len(st), OK)
    expected[[0, 1, restart, restart + 1]] = WARMING_UP
    np.testing.assert_array_equal(st, expected)
    ts = r["t"][sample]
    h1, h2 = ts[2:] - ts[1:-1], ts[1:-1] - ts[:-2]
    ok = st[2:] == OK
    lead = r["lead"]["bdf2"][sample[2:]] * (h1 * (h1 + h2) / 2e-6)[:, None]  # h^2/3 rescaled
    err = b[2:] - r["beta"][sample[2:]]
    assert np.max(np.abs(err[ok] - lead[ok])) <= 0.05 * np.max(np.abs(lead[ok])) + 1e-10
    assert np.isclose(h1[ok].max(), 3e-3)  # the long steps are in, with their larger errors
    assert np.max(np.abs(lead[ok])) > 2 * np.max(np.abs(r["lead"]["bdf2"]))


T0_MS = 123456  # the robot's clock at the first sample (libfranka: ms since robot start)
RUN_S = 0.9  # the example's SECONDS: it returns MotionFinished at the sample where 0.9 s passed


@pytest.fixture(scope="module")
def example(runs, tmp_path_factory):
    """franka_example.cpp compiled with -Werror against the declared libfranka calls and the
    stub, run on arm7's 1 kHz motion with tau_J = M qdd + C qd + g - tau_e; its log."""
    folder = tmp_path_factory.mktemp("franka_example")
    header = to_c_header(FO, dt=1e-3, thresholds=THRESHOLD, force=True)
    (folder / "momobs_gains.h").write_text(header)
    exe = compile_cxx([C_DIR / "franka_example.cpp", FRANKA / "franka_stub.cpp"],
                      folder / "franka_example", include=[folder, FRANKA / "include"])  # fmt: skip
    r = runs[1000]
    T = len(r["t"])
    tau_e = external_torque(r["t"])
    tau_j = np.einsum("kij,kj->ki", r["M"], r["qdd"]) + r["c"] + r["g"] - tau_e
    mass = np.transpose(r["M"], (0, 2, 1)).reshape(T, 49)
    ms = (T0_MS + np.arange(T, dtype=float))[:, None]
    table = np.concatenate([ms, r["q"], r["qd"], tau_j, mass, r["c"], r["g"]], axis=1)
    table.astype("=f8").tofile(folder / "arm7.bin")
    res = subprocess.run([exe, folder / "arm7.bin", str(RUN_S), folder / "log.bin"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert res.returncode == 0, res.stderr
    log = np.fromfile(folder / "log.bin", "=f8").reshape(-1, 30)
    return {"stdout": res.stdout, "time": log[:, 0], "status": log[:, 1].astype(int),
            "beta": log[:, 2:9], "p": log[:, 9:16], "tau_ext": log[:, 16:23],
            "flags": log[:, 23:30].astype(bool), "tau_j": tau_j, "tau_e": tau_e}  # fmt: skip


def library_fo(tau, beta, p):
    """``momobs_jax.observe`` with the FO gains, jitted, float64."""
    with jax.enable_x64(True):
        x = mo.ObserverInput(*(jnp.asarray(a, jnp.float64) for a in (tau, beta, p)))
        return np.asarray(jax.jit(mo.observe, static_argnums=2)(FO, x, 1e-3).tau_ext)


def fo_bound(beta_error):
    """The largest change of the FO's estimate that a change of beta can make: per joint,
    d r_{k+1} = (1 - K dt) d r_k - K dt d beta_k from d r_0 = 0, so |d r| <= max |d beta|
    for 0 < K dt < 1 (the same p: libfranka's M and the library's agree to ~1e-15)."""
    assert np.all(np.asarray(FO.K) * 1e-3 < 1)
    return np.max(np.abs(beta_error), axis=0) + 1e-10


def test_example_program_on_arm7(example, runs):
    """The example's loop: two samples warm up, then beta within the second-order
    difference's predicted error of C^T qd - g, p = M qd, and tau_ext within the bound that
    beta's error implies on the library's FO (started at the same sample); MotionFinished
    after RUN_S; the flags are |tau_ext| > threshold, on the two pushed joints only."""
    r, ex = runs[1000], example
    n = len(ex["time"])
    assert n == round(RUN_S * 1000) + 1 and ex["stdout"].startswith(f"{n} samples, 0 refused")
    np.testing.assert_allclose(ex["time"], (T0_MS + np.arange(n)) / 1e3, rtol=0, atol=1e-9)
    assert ex["status"][:2].tolist() == [WARMING_UP, WARMING_UP] and (ex["status"][2:] == OK).all()
    assert np.all(ex["tau_ext"][:2] == 0) and not ex["flags"][:2].any()
    np.testing.assert_allclose(ex["p"], np.einsum("kij,kj->ki", r["M"], r["qd"])[:n], atol=1e-12)

    err = ex["beta"][2:] - r["beta"][2:n]
    lead = r["lead"]["bdf2"][2:n]
    assert np.max(np.abs(err - lead)) <= 0.05 * np.max(np.abs(lead)) + 1e-10
    wrong = r["c"][2:n] - r["g"][2:n] - r["beta"][2:n]  # coriolis taken for C^T qd
    assert np.max(np.abs(wrong)) > 1e4 * np.max(np.abs(lead))

    tau_j = ex["tau_j"][2:n]
    # the runtime was driven with the example's own inputs: the library's FO on them equals it
    own = library_fo(tau_j, ex["beta"][2:], ex["p"][2:])
    np.testing.assert_allclose(ex["tau_ext"][2:], own, rtol=0, atol=1e-12)
    # and on the exact beta it differs by no more than beta's error allows
    ref = library_fo(tau_j, r["beta"][2:n], np.einsum("kij,kj->ki", r["M"], r["qd"])[2:n])
    assert np.all(np.max(np.abs(ex["tau_ext"][2:] - ref), axis=0) <= fo_bound(err))

    np.testing.assert_array_equal(ex["flags"], np.abs(ex["tau_ext"]) > THRESHOLD)
    assert ex["flags"][:, [1, 3]].any(axis=0).all() and not ex["flags"][:, [0, 2, 4, 5, 6]].any()
    peak = np.max(np.abs(ex["tau_ext"]), axis=0)
    assert peak[3] > 0.8 * 4.0 and peak[1] > 0.8 * 3.0
