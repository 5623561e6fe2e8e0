"""`momobs export` and momobs_jax.export: the ROS 2 parameters file parses (PyYAML, the YAML
1.1 resolver ROS 2 shares) into the exact numbers of the gains file; libfranka's arrays and
C++ snippet hold the calibrated thresholds under the meaning libfranka gives them (the
snippet compiles against the real 8-array signature); bad input is refused before anything
is written."""

import json
import math
import subprocess

import numpy as np
import pytest
import yaml

import momobs_jax as mo
from momobs_jax.apps.cli import main
from momobs_jax.export import (
    ExportError,
    franka_cpp,
    franka_thresholds,
    load_deployment,
    to_c_header,
    to_dict,
    to_json,
    to_ros2,
)

TUNED = "momobs_jax/studies/tuned/arm7_contact_impact.json"
WRENCH = [20.0, 20.0, 25.0, 10.0, 10.0, 8.0]


@pytest.fixture(scope="module")
def tuned():
    with open(TUNED) as f:
        return json.load(f)


def test_ros2_parameters_file(tuned):
    th = [3.0, 3.5, 2.5, 3.0, 1.5, 1.0, 0.5]
    text = to_ros2(TUNED, dt=1e-3, thresholds=th, node="observer", namespace="/panda")
    doc = yaml.safe_load(text)
    assert list(doc) == ["/panda"] and list(doc["/panda"]) == ["observer"]
    params = doc["/panda"]["observer"]["ros__parameters"]
    assert params["observer"] == "SOSML" and params["joints"] == 7 and params["dt"] == 1e-3
    for k in ("S1", "T1", "S2", "T2"):
        got = params["gains"][k]
        assert got == tuned[k]  # exact float round trip
        assert all(type(v) is float for v in got)  # double[] for ROS 2, no int mixed in
    assert params["detection"] == {"enabled": True, "thresholds": th, "threshold_source": "given"}
    assert all(type(v) is float for v in params["detection"]["thresholds"])  # 3.0, not 3
    # no namespace: the node's absolute name is the top key
    doc = yaml.safe_load(to_ros2(TUNED, dt=1e-3))
    assert list(doc) == ["/momobs_observer"]
    assert doc["/momobs_observer"]["ros__parameters"]["detection"] == {"enabled": False}


@pytest.mark.parametrize("node, ns", [("1node", ""), ("my-node", ""), ("n", "/a/"), ("n", "a//b")])
def test_ros2_names_refused(node, ns):
    with pytest.raises(ExportError, match="node name|namespace"):
        to_ros2(TUNED, dt=1e-3, node=node, namespace=ns)


def test_small_numbers_stay_floats_in_yaml():
    g = mo.FirstOrderGains(np.array([1e-05, 3.0, 1.25e3]))
    doc = yaml.safe_load(to_ros2(g, dt=1e-4))
    assert doc["/momobs_observer"]["ros__parameters"]["gains"]["K"] == [1e-05, 3.0, 1250.0]
    assert all(type(v) is float for v in doc["/momobs_observer"]["ros__parameters"]["gains"]["K"])
    assert doc["/momobs_observer"]["ros__parameters"]["dt"] == 1e-4


def test_franka_arrays_and_meaning():
    th = np.linspace(2.0, 5.0, 7)
    t = franka_thresholds(TUNED, thresholds=th, force_thresholds=WRENCH, contact_fraction=0.5,
                          acceleration_factor=2.0)  # fmt: skip
    np.testing.assert_array_equal(t["upper_torque_thresholds_nominal"], th)
    np.testing.assert_array_equal(t["lower_torque_thresholds_nominal"], 0.5 * th)
    np.testing.assert_array_equal(t["upper_torque_thresholds_acceleration"], 2.0 * th)
    np.testing.assert_array_equal(t["lower_torque_thresholds_acceleration"], th)
    np.testing.assert_array_equal(t["upper_force_thresholds_nominal"], WRENCH)
    np.testing.assert_array_equal(t["lower_force_thresholds_acceleration"], WRENCH)
    assert "contact" in t["meaning"]["lower"] and "stops" in t["meaning"]["upper"]
    assert t["units"]["torque"].startswith("N·m")
    json.dumps(t, allow_nan=False)


def test_franka_thresholds_from_calibration_file(tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"thresholds": [4.0] * 7, "wrench_thresholds": WRENCH}))
    t = franka_thresholds(TUNED, calibration=cal)
    assert t["upper_torque_thresholds_nominal"] == [4.0] * 7
    assert t["upper_force_thresholds_nominal"] == WRENCH
    assert str(cal) in t["mapping"]["upper"]


def test_franka_refuses_missing_or_wrong():
    with pytest.raises(ExportError, match="needs calibrated joint thresholds"):
        franka_thresholds(TUNED)
    with pytest.raises(ExportError, match="needs Cartesian thresholds"):
        franka_thresholds(TUNED, thresholds=3.0)
    with pytest.raises(ExportError, match="contact_fraction must be"):
        franka_thresholds(TUNED, thresholds=3.0, force_thresholds=WRENCH, contact_fraction=1.5)
    with pytest.raises(ExportError, match="takes 7 joint thresholds"):
        franka_thresholds(mo.FirstOrderGains(np.ones(3)), thresholds=3.0, force_thresholds=WRENCH)
    with pytest.raises(ExportError, match="wrench_thresholds has 5 entries"):
        franka_thresholds(TUNED, thresholds=3.0, force_thresholds=WRENCH[:5])


_FRANKA_STUB = """
#include <array>
#include <cstdio>
namespace franka {
struct Robot {
  // libfranka's 8-array overload, as declared in franka/robot.h
  void setCollisionBehavior(const std::array<double, 7>& lower_torque_thresholds_acceleration,
                            const std::array<double, 7>& upper_torque_thresholds_acceleration,
                            const std::array<double, 7>& lower_torque_thresholds_nominal,
                            const std::array<double, 7>& upper_torque_thresholds_nominal,
                            const std::array<double, 6>& lower_force_thresholds_acceleration,
                            const std::array<double, 6>& upper_force_thresholds_acceleration,
                            const std::array<double, 6>& lower_force_thresholds_nominal,
                            const std::array<double, 6>& upper_force_thresholds_nominal) {
    for (auto* a : {&lower_torque_thresholds_acceleration, &upper_torque_thresholds_acceleration,
                    &lower_torque_thresholds_nominal, &upper_torque_thresholds_nominal})
      for (double v : *a) std::printf("%.17g\\n", v);
    for (auto* a : {&lower_force_thresholds_acceleration, &upper_force_thresholds_acceleration,
                    &lower_force_thresholds_nominal, &upper_force_thresholds_nominal})
      for (double v : *a) std::printf("%.17g\\n", v);
  }
};
}  // namespace franka
"""


def test_franka_cpp_snippet_compiles_and_passes_the_arrays(tmp_path):
    """The snippet against a header declaring libfranka's real signature (argument order and
    types): it compiles, and the values it passes are the JSON's, in libfranka's order."""
    th = np.linspace(2.0, 5.0, 7).tolist()
    kw = dict(thresholds=th, force_thresholds=WRENCH, contact_fraction=0.8)
    (tmp_path / "franka").mkdir()
    (tmp_path / "franka" / "robot.h").write_text(_FRANKA_STUB)
    (tmp_path / "snippet.h").write_text(franka_cpp(TUNED, **kw))
    (tmp_path / "main.cpp").write_text(
        '#include "snippet.h"\nint main() { franka::Robot r; momobs_set_collision_behavior(r); }\n'
    )
    exe = tmp_path / "main"
    subprocess.run(["c++", "-std=c++14", "-Wall", "-Wextra", "-Werror", "-I", tmp_path,
                    tmp_path / "main.cpp", "-o", exe], check=True)  # fmt: skip
    out = [float(x) for x in subprocess.run([exe], capture_output=True, text=True).stdout.split()]
    t = franka_thresholds(TUNED, **kw)
    order = ["lower_torque_thresholds_acceleration", "upper_torque_thresholds_acceleration",
             "lower_torque_thresholds_nominal", "upper_torque_thresholds_nominal",
             "lower_force_thresholds_acceleration", "upper_force_thresholds_acceleration",
             "lower_force_thresholds_nominal", "upper_force_thresholds_nominal"]  # fmt: skip
    assert out == [v for k in order for v in t[k]]


def test_json_export_round_trip(tuned):
    d = json.loads(to_json(TUNED, dt=1e-3, thresholds=3.0))
    assert d["gains"] == {k: tuned[k] for k in ("S1", "T1", "S2", "T2")}
    # tuned under the certificate: proven on every joint, though outside Theorem 1
    assert d["certified"] is True and d["theorem1"]["delta"][1] == [50.0] * 7
    assert d["thresholds"] == [3.0] * 7 and d["source_sha256"]
    fo = to_dict(TUNED, observer="FO", dt=1e-3)
    assert fo["gains"]["K"] == tuned["first_order"]["K_after"]


def test_c_header_numbers_round_trip(tuned):
    text = to_c_header(TUNED, dt=1e-3)
    line = next(s for s in text.splitlines() if s.startswith("#define MOMOBS_GAINS_S1 "))
    values = [float(x) for x in line.split("{")[1].rstrip("}").split(",")]
    assert values == tuned["S1"]
    assert "#define MOMOBS_GAINS_HAS_THRESHOLDS 0" in text


def test_unproven_gains_refused_unless_forced():
    """Set 1 is outside Theorem 1 for every L (T1 > 2 sqrt S1) but certified up to about 50
    N/s: exported at 10 N/s, refused at 100 N/s (neither proof holds) unless forced."""
    set1 = mo.PAPER_GAINS[1]["SOSML"]
    ok = to_dict(set1, dt=1e-3, delta=(0, 10.0, 0, 0))
    assert ok["certified"] is True and ok["theorem1"]["ok"] is False
    with pytest.raises(ExportError, match=r"neither certified .* nor within Theorem 1 at "
                       r"joint\(s\) \[0\].*--force"):  # fmt: skip
        to_json(set1, dt=1e-3, delta=(0, 100.0, 0, 0))
    forced = to_dict(set1, dt=1e-3, delta=(0, 100.0, 0, 0), force=True)
    assert forced["theorem1"]["ok"] is False and forced["certified"] is False
    assert any(n.startswith("FORCED: the SOSML gains are neither certified") for n in
               forced["notes"])  # fmt: skip
    with pytest.raises(ExportError, match="explicit Euler at dt = 0.001 s is unstable"):
        to_json(mo.FirstOrderGains(2500.0), dt=1e-3)


def test_nan_and_nonpositive_gains_refused_even_forced(tmp_path, tuned):
    for bad in (math.nan, -1.0, 0.0):
        data = dict(tuned, S2=[bad] + tuned["S2"][1:])
        f = tmp_path / "g.json"
        f.write_text(json.dumps(data))
        with pytest.raises(ExportError, match=r"SOSML.S2"):
            load_deployment(f, dt=1e-3, force=True)


def test_robot_of_another_joint_count_or_name_refused(tmp_path, tuned):
    point_mass = "momobs_jax/studies/tuned/point_mass.json"
    with pytest.raises(ExportError, match="gains for 1 joints, but robot arm7 has 7"):
        load_deployment(point_mass, robot="arm7", force=True)
    f = tmp_path / "g.json"
    f.write_text(json.dumps(dict(tuned, joint_names=[f"j{i}" for i in range(7)])))
    with pytest.raises(ExportError, match=r"joints \['j0'.*vs the robot's"):
        load_deployment(f, robot="arm7")
    dep = load_deployment(f, robot="arm7", force=True)
    assert dep.joint_names == tuple(mo.load_robot("arm7").joint_names)
    ok = load_deployment(TUNED, robot="arm7")  # the file's robot: dt and names from it
    assert ok.dt == mo.load_robot("arm7").dt and len(ok.joint_names) == 7


def test_bad_files_named(tmp_path):
    f = tmp_path / "g.json"
    f.write_text("{not json")
    with pytest.raises(ExportError, match="not valid JSON"):
        load_deployment(f)
    f.write_text(json.dumps({"observer": "XYZ"}))
    with pytest.raises(ExportError, match="not a gains.json"):
        load_deployment(f)
    with pytest.raises(ExportError, match="does not exist"):
        load_deployment(tmp_path / "missing.json")
    with pytest.raises(ExportError, match="needs the sample period"):
        to_c_header(TUNED)
    with pytest.raises(ExportError, match="thresholds holds NaN"):
        load_deployment(TUNED, thresholds=[3.0, math.nan, 3, 3, 3, 3, 3])


def test_cli_writes_and_refuses(tmp_path, capsys):
    out = tmp_path / "params.yaml"
    assert main(["export", TUNED, "--to", "ros2", "--dt", "0.001", "--thresholds", "3",
                 "--node", "obs", "--out", str(out)]) == 0  # fmt: skip
    assert yaml.safe_load(out.read_text())["/obs"]["ros__parameters"]["detection"]["enabled"]
    assert main(["export", TUNED, "--to", "franka", "--thresholds", "3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("momobs export: error: libfranka export needs Cartesian thresholds")
    assert main(["export", TUNED, "--to", "c", "--robot", "arm7", "--thresholds", "3"]) == 0
    assert "#define MOMOBS_GAINS_N 7" in capsys.readouterr().out


@pytest.mark.slow
def test_thresholds_calibrated_from_noise_scale_as_eq_11():
    """Calibrated from simulated contact-free runs: the FO's noise floor is K M eps (eq. 11),
    so the thresholds double with K and with the noise's standard deviation (power x 4),
    and the record says how they were made."""
    from momobs_jax.export import calibrate_from_noise

    robot = mo.point_mass(2.0)
    kw = dict(seeds=4, duration=0.6, settle=0.2, margin=1.5)
    a = calibrate_from_noise(mo.FirstOrderGains(10.0), robot, 5e-8, **kw)
    b = calibrate_from_noise(mo.FirstOrderGains(20.0), robot, 5e-8, **kw)
    c = calibrate_from_noise(mo.FirstOrderGains(10.0), robot, 2e-7, **kw)
    ta, tb, tc = (np.asarray(r["thresholds"]) for r in (a, b, c))
    np.testing.assert_allclose(tb / ta, 2.0, rtol=0.05)
    np.testing.assert_allclose(tc / ta, 2.0, rtol=1e-4)  # linear in eps, same seeds
    # the order of magnitude of eq. 11: margin x a few sigma of K M eps
    sigma = 10.0 * 2.0 * np.sqrt(5e-8)
    assert 1.5 * 2 * sigma < ta[0] < 1.5 * 5 * sigma
    assert a["how"]["velocity_power"] == 5e-8 and a["how"]["seeds"] == 4
    dep = load_deployment(mo.FirstOrderGains(10.0), dt=robot.dt, calibration=a)
    assert dep.threshold_source.startswith("calibrated from noise (velocity_power=5e-08")
    with pytest.raises(ExportError, match="margin is out of range"):
        calibrate_from_noise(mo.FirstOrderGains(10.0), robot, 5e-8, margin=1.0)


def test_scalar_gains_need_a_joint_count():
    dep = load_deployment(mo.SOSMLGains(80.0, 10.0, 7e4, 80.0), dt=1e-3, joints=7)
    assert dep.n == 7 and dep.gains.S1.tolist() == [80.0] * 7
    with pytest.raises(ExportError, match="joints = 3, but the gains"):
        load_deployment(mo.FirstOrderGains(np.ones(7)), dt=1e-3, joints=3)
