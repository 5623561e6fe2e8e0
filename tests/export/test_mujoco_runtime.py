"""The observer from (q, qd, tau) with the dynamics in C (``momobs_mujoco.h``): its terms
equal the library's ``observer_input`` (JAX, MJX) to 1e-12 in float64 on arm7 and on a
Menagerie arm, ``OnlineObserver.step`` on them equals ``observe``, the step is checked (no NaN
or overflow goes out, the state survives a refused sample), and a C program with an
``mjModel`` calls it directly."""

import ctypes
import subprocess
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.export import ExportError, OnlineObserver
from momobs_jax.export import runtime as rt

ROOT = Path(__file__).resolve().parents[2]
KUKA = ROOT / "tests" / "data" / "menagerie" / "kuka_iiwa_14" / "iiwa14.xml"


def _trajectory(robot, n=200, seed=0):
    """A smooth trajectory about the robot's home pose (q, qd consistent), random torques."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None] * robot.dt
    home = robot.mj_model.key_qpos[0] if robot.mj_model.nkey else np.zeros(robot.nv)
    w, a = rng.uniform(1.0, 3.0, robot.nv), rng.uniform(0.2, 0.6, robot.nv)
    q = home + a * np.sin(w * t)
    qd = a * w * np.cos(w * t)
    return q, qd, rng.normal(0.0, 2.0, (n, robot.nv))


def _dynamics(robot):
    lib = rt.load_mujoco_runtime().lib
    dyn = (ctypes.c_double * -(-lib.momobs_sizeof_dynamics() // 8))()
    assert lib.momobs_dynamics_init(ctypes.addressof(dyn), robot.mj_model._address) == 0
    return lib, dyn


@pytest.mark.slow  # (float64 MJX compiles for 20-30 s: the edit loop runs the refusals below)
@pytest.mark.parametrize("name", ["arm7", "iiwa14"])
def test_c_terms_equal_the_librarys_observer_input(name):
    with jax.enable_x64(True):  # the robot's MJX model in float64 too
        robot = mo.load_robot("arm7" if name == "arm7" else str(KUKA))
        q, qd, tau = _trajectory(robot)
        ref = jax.tree.map(np.asarray, robot.observer_input(q, qd, tau))
    lib, dyn = _dynamics(robot)
    out = [np.zeros(robot.nv) for _ in range(3)]
    got = []
    for k in range(len(q)):
        x = [np.ascontiguousarray(a[k]) for a in (q, qd, tau)]
        assert lib.momobs_terms(ctypes.addressof(dyn), *(a.ctypes.data for a in x),
                                *(o.ctypes.data for o in out)) == 0  # fmt: skip
        got.append([o.copy() for o in out])
    lib.momobs_dynamics_free(ctypes.addressof(dyn))
    for i, want in enumerate((ref.tau, ref.beta, ref.p)):
        c = np.array([g[i] for g in got])
        scale = max(1.0, np.abs(want).max())
        np.testing.assert_allclose(c, want, rtol=0, atol=1e-12 * scale)
    # the terms are not trivially equal: beta moves with qd (C^T qd), p with M
    assert np.ptp(ref.beta) > 1.0 and np.ptp(ref.p) > 0.1


@pytest.mark.slow
@pytest.mark.parametrize("gains", [mo.FirstOrderGains(K=25.0),
                                   mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)],
                         ids=["FO", "SOSML"])  # fmt: skip
def test_online_step_from_q_qd_tau_equals_observe(gains):
    robot = mo.load_robot("arm7")
    q, qd, tau = _trajectory(robot, seed=1)
    obs = OnlineObserver(gains, dt=robot.dt, robot=robot, backend="c", thresholds=1.0)
    assert obs.backend == "c" and obs._mujoco  # the terms in C, no JAX per sample
    out = np.array([obs.step(q[k], qd[k], tau[k]).tau_ext for k in range(len(q))])
    with jax.enable_x64(True):
        r64 = mo.load_robot("arm7")
        want = np.asarray(mo.observe(gains, r64.observer_input(q, qd, tau), robot.dt).tau_ext)
    # the FO to round-off; the SOSML until its chattering starts (sign decisions of
    # p~ = 0 flip on one ulp, docs/export.md "How equal")
    upto = len(q) if isinstance(gains, mo.FirstOrderGains) else 20
    np.testing.assert_allclose(out[:upto], want[:upto], rtol=0, atol=1e-10)
    # step with a dt of its own: the same as a run at that period
    obs.reset()
    a = obs.step(q[0], qd[0], tau[0], dt=2e-3).tau_ext
    b = obs.step(q[1], qd[1], tau[1], dt=2e-3).tau_ext
    ref = OnlineObserver(gains, dt=2e-3, robot=robot, backend="c")
    np.testing.assert_array_equal(ref.step(q[0], qd[0], tau[0]).tau_ext, a)
    np.testing.assert_array_equal(ref.step(q[1], qd[1], tau[1]).tau_ext, b)


def test_refused_samples_name_the_input_and_leave_the_state():
    robot = mo.load_robot("arm7")
    q, qd, tau = _trajectory(robot, n=60, seed=2)
    gains = mo.FirstOrderGains(K=25.0)
    clean = OnlineObserver(gains, dt=robot.dt, robot=robot, backend="c")
    want = [clean.step(q[k], qd[k], tau[k]).tau_ext for k in range(60)]
    obs = OnlineObserver(gains, dt=robot.dt, robot=robot, backend="c")
    got = []
    for k in range(60):
        if k == 20:
            with pytest.raises(ExportError, match=r"^qd must be finite: joint 3 is nan"):
                obs.step(q[k], np.where(np.arange(7) == 3, np.nan, qd[k]), tau[k])
            with pytest.raises(ExportError, match=r"^q must be finite: joint 0 is inf"):
                obs.step(np.full(7, np.inf), qd[k], tau[k])
            # finite, but C^T qd (quadratic in qd) is not: refused after the terms
            with pytest.raises(ExportError, match=r"dynamics terms at this q, qd came out NaN"):
                obs.step(q[k], np.full(7, 1e160), tau[k])
            with pytest.raises(ExportError, match=r"tau must hold 7 values"):
                obs.step(q[k], qd[k], 0.0)
            with pytest.raises(ExportError, match=r"dt"):
                obs.step(q[k], qd[k], tau[k], dt=-1.0)
        got.append(obs.step(q[k], qd[k], tau[k]).tau_ext)
    np.testing.assert_array_equal(np.array(got), np.array(want))  # as if nothing happened


def test_the_model_is_checked():
    lib = rt.load_mujoco_runtime().lib
    free = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>"
    )
    dyn = (ctypes.c_double * -(-lib.momobs_sizeof_dynamics() // 8))()
    assert lib.momobs_dynamics_init(ctypes.addressof(dyn), free._address) == -20  # nq != nv
    assert lib.momobs_dynamics_init(ctypes.addressof(dyn), None) == -20
    assert "free or ball joints" in rt.MUJOCO_STATUS[-20]


@pytest.mark.slow
def test_a_c_program_steps_from_an_mjmodel(tmp_path):
    """What a C control loop writes: mj_loadXML, momobs_dynamics_init, momobs_step_mujoco_d
    each sample; its estimates equal the library's observer (float64, 1e-12)."""
    cc = rt.find_compiler()
    assert cc is not None, "a C compiler is part of the test environment"
    robot = mo.load_robot("arm7")
    q, qd, tau = _trajectory(robot, n=100, seed=3)
    data = tmp_path / "samples.bin"
    np.concatenate([q, qd, tau], axis=1).astype("<f8").tofile(data)
    src = tmp_path / "loop.c"
    src.write_text(r"""
#define MOMOBS_IMPLEMENTATION
#include "momobs_mujoco.h"
#include <stdio.h>
int main(int argc, char **argv) {
    char err[300];
    if (argc != 3) return 5;
    mjModel *m = mj_loadXML(argv[1], NULL, err, sizeof err);
    if (!m) { fprintf(stderr, "%s\n", err); return 1; }
    momobs_dynamics dyn;
    if (momobs_dynamics_init(&dyn, m) != MOMOBS_OK) return 2;
    momobs_config_d cfg;
    momobs_config_default_d(&cfg);
    cfg.kind = MOMOBS_FO; cfg.n = m->nv; cfg.dt = m->opt.timestep;
    for (int j = 0; j < m->nv; j++) cfg.K[j] = 25.0;
    momobs_d obs;
    if (momobs_init_d(&obs, &cfg) != MOMOBS_OK) return 3;
    FILE *f = fopen(argv[2], "rb");
    double row[3 * MOMOBS_MAX_JOINTS], out[MOMOBS_MAX_JOINTS];
    int nv = m->nv;
    while (fread(row, sizeof(double), 3 * (size_t)nv, f) == 3 * (size_t)nv) {
        if (momobs_step_mujoco_d(&obs, &dyn, row, row + nv, row + 2 * nv, out, NULL) < 0)
            return 4;
        fwrite(out, sizeof(double), (size_t)nv, stdout);
    }
    fclose(f);
    momobs_dynamics_free(&dyn);
    mj_deleteModel(m);
    return 0;
}
""")
    args = rt._mujoco_build_args(None, None)
    exe = tmp_path / "loop"
    cmd = [cc, *args["flags"], str(src), "-o", str(exe), *args["libs"]]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    model_file = Path(mo.__file__).parent / "robots" / "models" / "arm7.xml"
    run = subprocess.run([str(exe), str(model_file), str(data)], capture_output=True)
    assert run.returncode == 0, run.stderr.decode()
    out = np.frombuffer(run.stdout, "<f8").reshape(-1, 7)
    with jax.enable_x64(True):
        r64 = mo.load_robot("arm7")
        want = mo.observe(mo.FirstOrderGains(K=25.0), r64.observer_input(q, qd, tau),
                          robot.dt).tau_ext  # fmt: skip
    np.testing.assert_allclose(out, np.asarray(want), rtol=0, atol=1e-12)


def test_wrench_in_c_equals_the_librarys(x64):
    """OnlineObserver.wrench (momobs_wrench_d, in C) against momobs_jax.wrench (MJX, float64)
    rotated into the site's frame, at random configurations and torques."""
    robot = mo.load_robot("arm7")
    obs = OnlineObserver(mo.FirstOrderGains(K=25.0), dt=robot.dt, robot=robot, backend="c")
    rng = np.random.default_rng(4)
    q = robot.mj_model.key_qpos[0] + rng.normal(0, 0.4, (6, 7))
    tau = rng.normal(0, 5.0, (6, 7))
    site = robot.site_id("ee")
    world = np.asarray(mo.wrench(robot, q, tau, site="ee", damping=0.01))
    data = mujoco.MjData(robot.mj_model)
    for i in range(6):
        w = obs.wrench(q[i], tau[i], site=site, damping=0.01)
        data.qpos[:] = q[i]
        mujoco.mj_kinematics(robot.mj_model, data)
        R = data.site_xmat[site].reshape(3, 3)
        scale = np.abs(world).max()
        np.testing.assert_allclose(R @ w[:3], world[i, :3], atol=1e-9 * scale)
        np.testing.assert_allclose(R @ w[3:], world[i, 3:], atol=1e-9 * scale)
    with pytest.raises(ExportError, match="wrench: the model"):
        obs.wrench(q[0], tau[0], body=99)
    with pytest.raises(ExportError, match=r"q and tau_ext must be \(7,\)"):
        obs.wrench(q[0][:3], tau[0])
