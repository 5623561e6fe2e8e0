"""The MuJoCo C simulator (sim/native.py) beyond its equality with MJX
(tests/sim/test_simulation.py, tests/robots/test_robot_files.py): thread counts, shared and
per-seed inputs, bad input, a machine without a compiler, and its cached build."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax import _cbuild
from momobs_jax.sim import native


@pytest.fixture(scope="module")
def arm_run():
    robot = mo.load_robot("arm7")
    n = 300
    ref = mo.sinusoid_reference(robot.mj_model.key_qpos[0], 0.2, 1.0, n, robot.dt)
    w = np.zeros((n, 6))
    w[100:, 2] = -5.0
    dist = mo.Disturbance(jnp.zeros((n, 7)), jnp.asarray(w))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(5))
    return robot, ref, dist, keys


def test_results_do_not_depend_on_threads_or_on_sharing_the_inputs(arm_run):
    robot, ref, dist, keys = arm_run
    noise = mo.Noise(velocity_power=50e-9, torque_std=0.01)
    one, inputs1 = native.simulate_batch(robot, ref, dist, keys, noise=noise, observer=robot,
                                         threads=1)  # fmt: skip
    three, inputs3 = native.simulate_batch(robot, ref, dist, keys, noise=noise, observer=robot,
                                           threads=3)  # fmt: skip
    # inputs for the runs afterwards, on (B, T, n) arrays: those computed in the loop
    after = native.observer_inputs(robot, one.q_mes, one.qd_mes, one.tau_mes, threads=2)
    for a, b in zip(after, inputs1, strict=True):
        np.testing.assert_array_equal(a, b)
    pairs = zip(jax.tree.leaves((one, inputs1)), jax.tree.leaves((three, inputs3)), strict=True)
    for a, b in pairs:
        np.testing.assert_array_equal(a, b)
    assert one.q.shape == (5, 300, 7) and one.t.shape == (5, 300)
    # the seeds differ (their noise), and each seed is the run a batch of one gives
    assert not np.array_equal(one.qd_mes[0], one.qd_mes[1])
    solo, _ = native.simulate_batch(robot, ref, dist, keys[2:3], noise=noise)
    np.testing.assert_array_equal(solo.qd[0], one.qd[2])
    typed = jax.random.wrap_key_data(keys[2:3])  # new-style typed keys: the same runs
    np.testing.assert_array_equal(native.simulate_batch(robot, ref, dist, typed, noise=noise)[0].qd,
                                  solo.qd)  # fmt: skip
    # per-seed copies of the reference and disturbance: the same runs as shared ones
    per = jax.tree.map(lambda x: jnp.broadcast_to(x, (5, *x.shape)), (ref, dist))
    each, _ = native.simulate_batch(robot, *per, keys, noise=noise, threads=2)
    np.testing.assert_array_equal(each.tau_ext, one.tau_ext)
    # and a different load on one seed changes that seed only
    loads = per[1]._replace(wrench=per[1].wrench.at[4, 100:, 2].set(-8.0))
    moved, _ = native.simulate_batch(robot, per[0], loads, keys, noise=noise)
    np.testing.assert_array_equal(moved.q[:4], one.q[:4])
    assert np.abs(moved.q[4] - one.q[4]).max() > 1e-4


def test_bad_input_is_refused_before_compute(arm_run):
    robot, ref, dist, keys = arm_run
    cases = [
        (dict(keys=keys[0]), ValueError, r"keys must be \(B, 2\)"),
        (dict(threads=0), ValueError, "threads must be a whole number"),
        (dict(noise=mo.Noise(velocity_power=jnp.ones(2))), ValueError,
         "noise.velocity_power must be one number"),
        (dict(observer=mo.point_mass(1.0)), ValueError, "observer point_mass.* 1 joints"),
        (dict(reference=ref._replace(q=ref.q.at[3, 2].set(jnp.nan))), ValueError, "reference.q"),
        (dict(disturbance=jax.tree.map(lambda x: jnp.broadcast_to(x, (2, *x.shape)), dist)),
         ValueError, "disturbance has 2 worlds but keys has 5 seeds"),
    ]  # fmt: skip
    for change, err, match in cases:
        kw = {"reference": ref, "disturbance": dist, "keys": keys, **change}
        with pytest.raises(err, match=match):
            native.simulate_batch(robot, kw.pop("reference"), kw.pop("disturbance"),
                                  kw.pop("keys"), **kw)  # fmt: skip
    q = np.zeros((10, 7))
    with pytest.raises(ValueError, match=r"qd must be \(T, 7\) or \(B, T, 7\)"):
        native.observer_inputs(robot, q, q[:, :6], q)
    with pytest.raises(ValueError, match="tau holds NaN"):
        native.observer_inputs(robot, q, q, q + np.nan)
    with pytest.raises(ValueError, match="threads must be a whole number"):
        native.observer_inputs(robot, q, q, q, threads=0)
    with pytest.raises(ValueError, match="MOMOBS_SIM_THREADS must be"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("MOMOBS_SIM_THREADS", "many")
            native.default_threads()


def test_unsupported_models_are_named_and_auto_falls_back_to_mjx():
    spec = mujoco.MjSpec.from_string(
        """<mujoco><worldbody><body name="a"><joint name="j1" axis="0 1 0"/>
        <geom fromto="0 0 0 0.3 0 0" size="0.02" type="capsule"/>
        <body name="b" pos="0.3 0 0"><joint name="j2" axis="0 1 0"/>
        <geom fromto="0 0 0 0.3 0 0" size="0.02" type="capsule"/></body></body></worldbody>
        <tendon><fixed name="t" armature="0.1"><joint joint="j1" coef="1"/>
        <joint joint="j2" coef="-1"/></fixed></tendon></mujoco>"""
    )
    geared = mo.Robot.from_spec(spec, name="geared")
    with pytest.raises(native.NativeUnavailable, match="geared.*tendon armature.*mjx"):
        native.check_native(geared)
    assert native.resolve_backend("auto", [geared]) == "mjx"
    with pytest.raises(native.NativeUnavailable, match="tendon armature"):
        native.resolve_backend("mujoco", [geared])
    assert native.resolve_backend("auto", [mo.point_mass(1.0)]) == "mujoco"  # CPU-only JAX
    assert native.resolve_backend("mjx") == "mjx"
    # beside an accelerator: C threads from AUTO_THREADS_WITH_ACCELERATOR cores on
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(native.jax, "default_backend", lambda: "gpu")
        mp.setenv("MOMOBS_SIM_THREADS", "4")
        assert native.resolve_backend("auto", [mo.point_mass(1.0)]) == "mjx"
        mp.setenv("MOMOBS_SIM_THREADS", str(native.AUTO_THREADS_WITH_ACCELERATOR))
        assert native.resolve_backend("auto", [mo.point_mass(1.0)]) == "mujoco"
    with pytest.raises(ValueError, match="backend must be one of"):
        native.resolve_backend("c")


def test_no_compiler_means_mjx(tmp_path, monkeypatch):
    monkeypatch.setenv("MOMOBS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    native._library.cache_clear()
    try:
        assert not native.available()
        assert native.resolve_backend("auto") == "mjx"
        with pytest.raises(native.NativeUnavailable, match="no C compiler.*backend='mjx'"):
            native.resolve_backend("mujoco")
    finally:
        native._library.cache_clear()


def test_a_cached_library_is_checked_before_use(tmp_path):
    src = tmp_path / "f.c"
    src.write_text("int forty_two(void) { return 42; }\n")
    flags = ["-O1"]
    first = _cbuild.build_cached("f", [src], flags, directory=tmp_path)
    stamp = first.stat().st_mtime_ns
    assert _cbuild.build_cached("f", [src], flags, directory=tmp_path) == first
    assert first.stat().st_mtime_ns == stamp  # reused
    first.write_bytes(b"not a library")  # corrupted: rebuilt, not loaded
    again = _cbuild.build_cached("f", [src], flags, directory=tmp_path)
    assert again == first and again.read_bytes() != b"not a library"
    import ctypes

    assert ctypes.CDLL(str(again)).forty_two() == 42
    src.write_text("int forty_two(void) { return 43; }\n")  # edited source: another key
    assert _cbuild.build_cached("f", [src], flags, directory=tmp_path) != first
    src.write_text("int forty_two(void) { return }\n")
    with pytest.raises(_cbuild.CompilerError, match="compiling f.c failed"):
        _cbuild.build_cached("f", [src], flags, directory=tmp_path)


@pytest.mark.slow  # CLI studies on both simulators
def test_the_cli_chooses_the_simulator_and_says_why_it_cannot(tmp_path, monkeypatch, capsys):
    from momobs_jax.apps import cli

    config = tmp_path / "tiny.toml"
    config.write_text(
        '[study]\nrobot = "point_mass"\nduration = 0.3\nseeds = 2\nchunk = 2\nsettle = 0.1\n'
        'track_after = 0.05\n[[scenarios]]\nname = "bump"\ntype = "joint_bump"\n'
        "amplitude = 2.0\nwidth = 0.05\nt0 = 0.15\n[gains.FO]\nK = 25.0\n"
    )
    for sim in ("mujoco", "mjx"):
        out = tmp_path / sim
        assert cli.main(["study", str(config), "--out", str(out), "--simulator", sim,
                         "--quiet"]) == 0  # fmt: skip
        assert json.loads((out / "manifest.json").read_text())["simulator"] == sim
    monkeypatch.setenv("MOMOBS_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    native._library.cache_clear()
    try:
        rc = cli.main(["study", str(config), "--out", str(tmp_path / "c"), "--simulator",
                       "mujoco", "--quiet"])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, err
        assert "no C compiler" in err[0] and "simulator = 'mjx'" in err[0]
        assert not (tmp_path / "c").exists()  # refused before any compute or output
    finally:
        native._library.cache_clear()


def test_a_mujoco_error_on_the_threads_is_one_python_exception(tmp_path, arm_run):
    """MuJoCo's errors (mju_error) on the C threads once went to MuJoCo's default handler,
    which prints and exits the process; now they are a MujocoError naming the seed and
    MuJoCo's reason, the process goes on, and the Python bindings' errors are unchanged."""
    from momobs_jax.sim.simulate import default_controller

    robot, ref, dist, keys = arm_run
    text = (Path(mo.__file__).parent / "robots/models/arm7.xml").read_text()
    small = tmp_path / "arm7_small_arena.xml"
    small.write_text(text.replace("<compiler", '<size memory="3K"/>\n  <compiler', 1))
    tight = mo.load_robot(small)  # enough for the arm alone (load_robot runs mj_forward)
    assert tight.mj_model.narena == 3072
    scene = mo.with_obstacle(tight, [0.0, 0.0, 0.5], radius=0.5)  # every link in contact
    ctl = default_controller(robot)  # the plant's own set-up would fail in Python first
    with pytest.raises(native.MujocoError, match=r"stopped at seed 0: MuJoCo error: "
                       r"mj_stackAlloc: out of memory.*increase <size memory") as err:  # fmt: skip
        native.simulate_batch(scene, ref, dist, keys, controller=ctl, threads=2)
    assert "\n" not in str(err.value) and isinstance(err.value, ValueError)
    with pytest.raises(mujoco.FatalError, match="mj_stackAlloc"):  # the bindings' own errors
        mujoco.mj_forward(scene.mj_model, mujoco.MjData(scene.mj_model))
    again, _ = native.simulate_batch(robot, ref, dist, keys[:2], threads=2)  # and runs go on
    assert np.all(np.isfinite(again.q))


def test_a_failed_allocation_on_the_threads_is_one_python_exception(arm_run):
    """mj_makeData reports a failed allocation through mju_error: on a C thread it once
    reached MuJoCo's default handler (print and exit) because the data were made before
    the thread's escape was set. Injected with MuJoCo's own allocator hook
    (``mju_user_malloc``), failing every allocation off the calling thread: one
    MujocoError, and the next run goes on."""
    import ctypes
    import threading

    robot, ref, dist, keys = arm_run
    _, lib = native._mujoco_paths()
    hook = ctypes.c_void_p.in_dll(ctypes.CDLL(str(lib)), "mju_user_malloc")
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    caller = threading.get_ident()

    @ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_size_t)
    def fail_off_the_caller(size):
        return libc.malloc(size) if threading.get_ident() == caller else None

    assert hook.value is None
    hook.value = ctypes.cast(fail_off_the_caller, ctypes.c_void_p).value
    try:
        with pytest.raises(native.MujocoError, match=r"could not start a thread's MuJoCo data: "
                           r"MuJoCo error: Could not allocate memory") as err:  # fmt: skip
            native.simulate_batch(robot, ref, dist, keys[:2], threads=2)
    finally:
        hook.value = None
    assert "\n" not in str(err.value)
    again, _ = native.simulate_batch(robot, ref, dist, keys[:2], threads=2)
    assert np.all(np.isfinite(again.q))


MESH_BOX = """
<mujoco model="meshbox">
  <option timestep="0.001" integrator="Euler"><flag eulerdamp="disable"/></option>
  <asset>
    <mesh name="cube" vertex="-.05 -.05 -.05  .05 -.05 -.05  -.05 .05 -.05  .05 .05 -.05
                             -.05 -.05 .05  .05 -.05 .05  -.05 .05 .05  .05 .05 .05"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 .1"/>
    <body name="slider" pos="0 0 .06">
      <joint name="z" type="slide" axis="0 0 1" damping="0.5"/>
      <geom name="box" type="mesh" mesh="cube" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.slow
def test_simulate_takes_the_c_path_for_mesh_contacts_on_a_cpu(tmp_path, monkeypatch):
    """A body with a colliding mesh geom, pressed onto the floor: on a CPU ``simulate``
    (simulator="auto") runs it on MuJoCo C, equal to simulator="mujoco" and, to the float32
    of MJX, to the MJX run; without the C path it warns with the time to expect and names
    with_contact_geometry; a model without meshes stays on MJX."""
    from momobs_jax.sim import simulate as sim_module

    path = tmp_path / "meshbox.xml"
    path.write_text(MESH_BOX)
    robot = mo.load_robot(str(path))
    assert sim_module.colliding_meshes(robot) == 1
    n = 80
    ref = mo.hold_reference(jnp.asarray([-0.03]), n)  # the servo presses the box 2 cm down
    dist = mo.Disturbance(jnp.zeros((n, 1)), jnp.zeros((n, 6)))
    key = jax.random.PRNGKey(0)
    calls = []
    real = native.simulate_batch
    monkeypatch.setattr(native, "simulate_batch", lambda *a, **k: calls.append(1) or real(*a, **k))
    auto = mo.simulate(robot, ref, dist, key)
    assert calls == [1]  # the C path
    c = mo.simulate(robot, ref, dist, key, simulator="mujoco")
    for a, b in zip(auto, c, strict=True):
        np.testing.assert_array_equal(a, b)
    assert auto.q.dtype == jnp.float32
    mjx = mo.simulate(robot, ref, dist, key, simulator="mjx")
    assert calls == [1, 1]
    np.testing.assert_allclose(auto.tau_ext, mjx.tau_ext, atol=2e-3 * np.abs(mjx.tau_ext).max())
    assert np.abs(np.asarray(auto.truth.contact)).max() > 1.0  # it lands: a real contact
    monkeypatch.setattr(native, "available", lambda: False)
    with pytest.warns(sim_module.SimulationWarning, match=r"1 colliding mesh geoms; MJX on a CPU "
                      r"takes about 0\.025 s per step.*with_contact_geometry"):  # fmt: skip
        mo.simulate(robot, ref, dist, key)
    with pytest.raises(ValueError, match=r"simulator must be one of"):
        mo.simulate(robot, ref, dist, key, simulator="c")
