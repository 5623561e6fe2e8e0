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


# --- text from the input cannot break out of what it is written into --------------------

#: strings that try to end a C/C++ comment or literal, splice a line, open a YAML key, block
#: or document; each is escaped, never dropped
HOSTILE = [
    "arm7x */\nint momobs_injected = 42;\n/* ",
    "arm7x */\r\nint momobs_injected = 42;\r\n/* ",
    "x\u2028int momobs_injected = 42;\u2029/\x85",
    "ends in a splice \\",
    "ends in a spliced space \\  ",
    "trigraph ??/",
    "trigraph then a space ??/ ",
    "nul \x00 byte, tab \t, bell \x07, del \x7f",
    '"double" and \'single\' quotes, \\" escaped',
    "# not a comment: key: value",
    "\n---\n/evil:\n  ros__parameters:\n    injected: 1\n...\n",
    "*/",
    "/*",
    "/",
    "*",
    "??=??(??)??'??<??>??!??-",
    "unicode: é ü 字 😀 \ufeff",
    "hex digits after an escape: \x00beef é1fa",
]
INJECTED = "momobs_injected"


def _names(tmp_path, hostile: str):
    """A folder whose path holds ``hostile`` (no NUL in a path; '/' makes subfolders)."""
    folder = tmp_path.joinpath(*[p for p in hostile.replace("\x00", "0").split("/") if p])
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _decode(escaped: str) -> str:
    """An escaped comment read back (Python's own decoder, not ours); the exporters' own
    fixed text (units in N·m) is not escaped, and left as it is."""
    if not escaped.isascii():
        return escaped
    return escaped.encode("ascii").decode("unicode_escape")


def test_escapers_hold_every_hostile_string_for_the_compilers(tmp_path):
    """Each hostile string in a C and a C++ block comment, line comment and string literal:
    with -Werror (a splice or a '/*' in a comment warns) and ISO modes (trigraphs on), both
    compile; every marker line after a comment survives, no injected symbol exists, and each
    literal holds exactly the string's UTF-8 bytes (printed by the compiled program)."""
    from momobs_jax.export._format import c_comment, c_string, yaml_comment

    for h in HOSTILE:
        for text in (c_comment(h), yaml_comment(h)):
            assert text.isascii() and text.isprintable() and _decode(text) == h
        # no comment can open or close across the caller's own '*' or '/' either side
        for left, right in (("*", ""), ("", "*"), ("/", ""), ("", "/")):
            assert "*/" not in left + c_comment(h) + right
            assert "/*" not in left + c_comment(h) + right
    lines = []
    for i, h in enumerate(HOSTILE):
        lines += [f"/* {c_comment(h)} */", f"int ok_block_{i};", f"// {c_comment(h)}",
                  f"int ok_line_{i};", f"static const char s_{i}[] = {c_string(h)};"]  # fmt: skip
    body = "\n".join(lines) + "\nint main(void) {\n"
    body += "".join(
        f"    fwrite(s_{i}, 1, sizeof s_{i} - 1, stdout); fputc(0x1e, stdout);\n"
        for i in range(len(HOSTILE))
    )
    body += "    return 0;\n}\n"
    expected = b"".join(h.encode() + b"\x1e" for h in HOSTILE)
    for cc, std, ext in (("cc", "-std=c99", "c"), ("c++", "-std=c++14", "cpp")):
        src = tmp_path / f"escaped.{ext}"
        src.write_text("#include <stdio.h>\n" + body)
        exe = tmp_path / f"escaped_{ext}"
        subprocess.run([cc, std, "-pedantic", "-Wall", "-Wextra", "-Werror", src, "-o", exe],
                       check=True)  # fmt: skip
        symbols = subprocess.run(["nm", exe], capture_output=True, text=True, check=True).stdout
        assert INJECTED not in symbols
        for i in range(len(HOSTILE)):
            assert f"ok_block_{i}" in symbols and f"ok_line_{i}" in symbols
        assert subprocess.run([exe], capture_output=True, check=True).stdout == expected


def _hostile_file(tmp_path, tuned, **changes):
    path = _names(tmp_path, HOSTILE[0]) / "gains.json"
    data = json.loads(json.dumps(tuned))
    data["config"]["problem"]["robot"] = "".join(HOSTILE)
    data.update(changes)
    path.write_text(json.dumps(data))
    return path


def _hostile_calibration(tmp_path):
    cal = _names(tmp_path, HOSTILE[1] + "/" + HOSTILE[9]) / "cal #: ---.json"
    cal.write_text(json.dumps({"thresholds": [3.0] * 7, "wrench_thresholds": WRENCH}))
    return cal


def test_c_header_of_hostile_names_compiles_without_them(tmp_path, tuned):
    """The issue's attack: the robot's name (a note, forced) and the file's path (the
    provenance line, unforced) end the comment and declare a symbol; escaped, the header
    compiles with -Werror, declares nothing injected, and its comments read back as the
    names."""
    from momobs_jax.export import C_DIR

    gains = _hostile_file(tmp_path, tuned)
    cal = _hostile_calibration(tmp_path)
    out = tmp_path / "momobs_gains.h"
    args = ["--robot", "arm7", "--force", "--thresholds", "3", "--calibration", str(cal)]
    assert main(["export", str(gains), "--to", "c", *args, "--out", str(out)]) == 0
    text = out.read_text()
    assert text.isascii()
    (tmp_path / "main.c").write_text(
        '#define MOMOBS_IMPLEMENTATION\n#include "momobs_gains.h"\n'
        "int main(void) { momobs_config_d c; momobs_gains_config_d(&c); return c.n != 7; }\n"
    )
    exe = tmp_path / "main"
    subprocess.run(["cc", "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-I", C_DIR,
                    "-I", tmp_path, tmp_path / "main.c", "-o", exe, "-lm"], check=True)  # fmt: skip
    assert INJECTED not in subprocess.run(["nm", exe], capture_output=True, text=True).stdout
    subprocess.run([exe], check=True)
    dep = load_deployment(gains, robot="arm7", force=True, thresholds=3.0, calibration=cal)
    comments = [_decode(s[3:]) for s in text.splitlines() if s.startswith(" * ")]
    assert f"note: {dep.notes[0]}" in comments and any(str(gains) in c for c in comments)
    assert any(str(cal) in c for c in comments)
    assert any(f"tuned for robot {''.join(HOSTILE)!r}" in c for c in comments)


@pytest.mark.parametrize("given", [[], ["--thresholds", "3"]])
def test_franka_cpp_of_hostile_names_compiles_without_them(tmp_path, tuned, given):
    """The calibration's path in the mapping line, or (thresholds given) in a note."""
    gains = _hostile_file(tmp_path, tuned)
    cal = _hostile_calibration(tmp_path)
    (tmp_path / "franka").mkdir()
    (tmp_path / "franka" / "robot.h").write_text(_FRANKA_STUB)
    out = tmp_path / "snippet.h"
    assert main(["export", str(gains), "--to", "franka", "--cpp", "--robot", "arm7", "--force",
                 "--calibration", str(cal), *given, "--out", str(out)]) == 0  # fmt: skip
    text = out.read_text()
    assert not set(text) & set("\r\x00\x85\u2028\u2029")  # one line each, nothing raw
    comments = "\n".join(_decode(s[3:]) for s in text.splitlines() if s.startswith("// "))
    assert str(cal) in comments and str(gains) in comments
    (tmp_path / "main.cpp").write_text(
        '#include "snippet.h"\nint main() { franka::Robot r; momobs_set_collision_behavior(r); }\n'
    )
    exe = tmp_path / "main"
    subprocess.run(["c++", "-std=c++14", "-pedantic", "-Wall", "-Wextra", "-Werror", "-I",
                    tmp_path, tmp_path / "main.cpp", "-o", exe], check=True)  # fmt: skip
    assert INJECTED not in subprocess.run(["nm", "-C", exe], capture_output=True, text=True).stdout
    assert len(subprocess.run([exe], capture_output=True, text=True).stdout.split()) == 52


def _params(doc, node="/momobs_observer"):
    assert list(doc) == [node] and list(doc[node]) == ["ros__parameters"]
    return doc[node]["ros__parameters"]


def test_ros2_file_of_hostile_names_parses_to_exactly_its_keys(tmp_path, tuned):
    """Hostile joint names (values), a hostile calibration path (a value) and gains path and
    robot name (comments): one YAML document, exactly the expected keys at every level, the
    strings read back as values; the comments decode to the provenance and notes."""
    names = HOSTILE[:7]
    gains = _hostile_file(tmp_path, tuned, joint_names=names)
    cal = _hostile_calibration(tmp_path)
    text = to_ros2(gains, dt=1e-3, calibration=cal)
    assert not set(text) & set("\r\x00\x85\u2028\u2029")
    docs = list(yaml.safe_load_all(text))
    assert len(docs) == 1
    p = _params(docs[0])
    assert set(p) == {"observer", "discretization", "joints", "joint_names", "dt", "gains",
                      "detection"}  # fmt: skip
    assert p["joint_names"] == names and all(type(s) is str for s in p["joint_names"])
    assert set(p["gains"]) == {"S1", "T1", "S2", "T2"} and p["gains"]["S1"] == tuned["S1"]
    assert set(p["detection"]) == {"enabled", "thresholds", "threshold_source"}
    assert p["detection"]["threshold_source"] == f"calibration file {cal}"
    comments = [_decode(s[2:]) for s in text.splitlines() if s.startswith("# ")]
    assert any(str(gains) in c for c in comments)
    # the robot's name reaches the notes when forced against another robot
    text = to_ros2(gains, robot="arm7", force=True, dt=1e-3, thresholds=3.0)
    p = _params(yaml.safe_load(text))
    assert set(p) == {"observer", "discretization", "joints", "joint_names", "dt", "gains",
                      "detection"}  # fmt: skip
    assert p["joint_names"] == list(mo.load_robot("arm7").joint_names)
    dep = load_deployment(gains, robot="arm7", force=True, dt=1e-3, thresholds=3.0)
    notes = [_decode(s[8:]) for s in text.splitlines() if s.startswith("# note: ")]
    assert notes == list(dep.notes) and "FORCED: joints" in notes[0]


def test_yaml_string_round_trips_every_hostile_string():
    from momobs_jax.export._format import yaml_string

    for h in HOSTILE + ["".join(HOSTILE), "", "null", "true", "1e3", "0x10", "~", "- a"]:
        doc = yaml.safe_load(f"key: {yaml_string(h)}  # c\nother: [{yaml_string(h)}]\n")
        assert doc == {"key": h, "other": [h]}


def test_json_export_keeps_hostile_names_as_values(tmp_path, tuned):
    gains = _hostile_file(tmp_path, tuned, joint_names=HOSTILE[:7])
    d = json.loads(to_json(gains, dt=1e-3))
    assert d["robot"] == "".join(HOSTILE) and d["joint_names"] == HOSTILE[:7]
    assert d["source"] == str(gains)


@pytest.mark.parametrize("bad", ["obs\n", "obs\nx: 1", "ob s"])
def test_identifiers_with_a_final_newline_refused(bad):
    """fullmatch, not '^...$' (which lets a final newline through)."""
    with pytest.raises(ExportError, match="node name"):
        to_ros2(TUNED, dt=1e-3, node=bad)
    with pytest.raises(ExportError, match="namespace"):
        to_ros2(TUNED, dt=1e-3, namespace=f"/{bad}/x")
    with pytest.raises(ExportError, match="prefix must be"):
        to_c_header(TUNED, dt=1e-3, prefix=bad.lower())
    with pytest.raises(ExportError, match="function must be"):
        franka_cpp(TUNED, thresholds=3.0, force_thresholds=WRENCH, function=bad)


# --- the sample period: the file's, the robot's, or --dt; never a silent choice -----------


def test_file_dt_against_robot_timestep_refused_naming_both(tmp_path, tuned, capsys):
    f = tmp_path / "g.json"
    f.write_text(json.dumps(dict(tuned, dt=0.0005)))
    message = (r"tuned at dt = 0.0005 s, but robot 'arm7' has timestep 0.001 s; choose: --dt "
               r"0.0005 .* or --dt 0.001 --force")  # fmt: skip
    with pytest.raises(ExportError, match=message):
        load_deployment(f, robot="arm7")
    with pytest.raises(ExportError, match="tuned at dt = 0.0005"):
        load_deployment(f, robot="arm7", force=True)  # force does not choose
    out = tmp_path / "g.h"
    assert main(["export", str(f), "--to", "c", "--robot", "arm7", "--out", str(out)]) == 2
    assert "timestep 0.001 s" in capsys.readouterr().err and not out.exists()
    assert load_deployment(f, robot="arm7", dt=0.0005).dt == 0.0005  # chosen, consistent
    assert load_deployment(f).dt == 0.0005  # the file's alone
    assert load_deployment(TUNED, robot="arm7").dt == 0.001  # the robot's alone
    with pytest.raises(ExportError, match=r"dt = 0.001 s, but .* was tuned at dt = 0.0005 s"):
        load_deployment(f, robot="arm7", dt=0.001)
    forced = load_deployment(f, robot="arm7", dt=0.001, force=True)
    assert forced.dt == 0.001 and any(n.startswith("FORCED: dt = 0.001") for n in forced.notes)
    with pytest.raises(ExportError, match=r"g.json: dt must be a number of seconds > 0"):
        f.write_text(json.dumps(dict(tuned, dt="0.0005")))
        load_deployment(f)


# --- finite but absurd values: refused naming the file and key, before anything is written


def _kind_file(tmp_path, observer, key, value):
    fields = {"FO": ("K",), "SOSM": ("S", "T"), "SOSML": ("S1", "T1", "S2", "T2")}[observer]
    base = {"K": 10.0, "S": 80.0, "T": 10.0, "S1": 80.0, "T1": 10.0, "S2": 7e4, "T2": 80.0}
    data = {"observer": observer, "joints": 1, "discretization": "explicit"}
    data.update({k: [value if k == key else base[k]] for k in fields})
    f = tmp_path / f"{observer}_{key}.json"
    f.write_text(json.dumps(data))
    return f


@pytest.mark.parametrize("observer, key", [("FO", "K"), ("SOSM", "S"), ("SOSM", "T"),
                                           ("SOSML", "S1"), ("SOSML", "T1"), ("SOSML", "S2"),
                                           ("SOSML", "T2")])  # fmt: skip
def test_absurd_gain_refused_before_writing(tmp_path, capsys, observer, key):
    f = _kind_file(tmp_path, observer, key, 1e30)
    out = tmp_path / "out.json"
    assert main(["export", str(f), "--to", "json", "--dt", "1e-3", "--force",
                 "--out", str(out)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert f"{f}: {observer} {key} = 1e+30 is beyond 1e9:" in err and len(err.splitlines()) == 1
    assert not out.exists()
    gains = mo.load_gains(_kind_file(tmp_path, observer, "none", 0))[0]  # the baseline loads
    big = gains._replace(**{key: np.array([2e9])})
    with pytest.raises(ExportError, match=rf"python: {observer}.{key} = 2e\+09 is beyond 1e9"):
        load_deployment(big, dt=1e-3, force=True)


def test_absurd_thresholds_refused_naming_the_source(tmp_path, tuned):
    with pytest.raises(ExportError, match=r"thresholds = 1e\+07 is beyond 1e6 N·m"):
        load_deployment(TUNED, dt=1e-3, thresholds=1e7)
    assert load_deployment(TUNED, dt=1e-3, thresholds=1e6).thresholds.max() == 1e6
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"thresholds": [3.0] * 7, "wrench_thresholds": [1e30] * 6}))
    with pytest.raises(ExportError, match=rf"{cal}: wrench_thresholds = 1e\+30 is beyond 1e6"):
        load_deployment(TUNED, dt=1e-3, calibration=cal)
    f = tmp_path / "g.json"
    f.write_text(json.dumps(dict(tuned, thresholds=[3.0] * 6 + [2e6])))
    with pytest.raises(ExportError, match=rf"{f}: thresholds = 2e\+06 is beyond 1e6"):
        load_deployment(f, dt=1e-3)


# --- written atomically, never through a planted link -------------------------------------


@pytest.mark.parametrize("planted", ["out.yaml", ".out.yaml.tmp"])
def test_export_never_writes_through_a_planted_symlink(tmp_path, planted):
    """A link at the output path is replaced by the file; a link at the old fixed temporary
    name is never opened (the temporary name is random and opened O_EXCL|O_NOFOLLOW)."""
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    (tmp_path / planted).symlink_to(victim)
    out = tmp_path / "out.yaml"
    assert main(["export", TUNED, "--to", "ros2", "--dt", "0.001", "--out", str(out)]) == 0
    assert victim.read_text() == "keep me\n"
    assert not out.is_symlink() and yaml.safe_load(out.read_text())["/momobs_observer"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({"out.yaml", planted,
                                                                 "victim.txt"})  # fmt: skip


def test_calibration_never_written_through_a_planted_symlink(tmp_path):
    from momobs_jax.export import write_calibration

    victim = tmp_path / "victim.json"
    victim.write_text("{}\n")
    for name in ("cal.json", ".cal.json.tmp"):
        (tmp_path / name).symlink_to(victim)
    write_calibration({"thresholds": [3.0]}, tmp_path / "cal.json")
    assert victim.read_text() == "{}\n" and not (tmp_path / "cal.json").is_symlink()
    assert json.loads((tmp_path / "cal.json").read_text()) == {"thresholds": [3.0]}
