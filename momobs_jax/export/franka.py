"""``momobs export GAINS --to franka``: libfranka's collision behaviour from calibrated thresholds.

``franka::Robot::setCollisionBehavior`` has two overloads (libfranka's ``robot.h``): eight
arrays (``lower/upper_torque_thresholds_acceleration``, ``..._nominal`` (7 joints, N·m),
``lower/upper_force_thresholds_acceleration``, ``..._nominal`` (x, y, z, R, P, Y)), and four
arrays that set both phases at once. Its meaning: a torque or force between the lower and
the upper threshold is reported as a *contact* in ``RobotState`` (``joint_contact``,
``cartesian_contact``) and the robot goes on; above the upper threshold it is a *collision*
(``joint_collision``, ``cartesian_collision``): the robot stops and needs
``automaticErrorRecovery()``.

The mapping, stated beside the numbers in both outputs: the calibrated detection thresholds
(the level at which this observer's estimate is told apart from its noise floor, i.e. the
paper's collision threshold) are the **upper** (collision) thresholds; the lower (contact)
thresholds are ``contact_fraction`` times them (1: contact reported at the same level); the
acceleration phase gets ``acceleration_factor`` times the nominal ones (1: our calibration
does not separate phases). Cartesian thresholds come from a calibrated wrench (a calibration
file's ``wrench_thresholds``) or ``force_thresholds=``; there is no default. Note that
libfranka compares them with the robot's own external torque estimate, not this observer's.
"""

from __future__ import annotations

import re

import numpy as np

from momobs_jax.export._format import c_comment, provenance, reals
from momobs_jax.export.deploy import ExportError, load_deployment

FORMAT = "momobs-franka/1"
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # an ASCII C++ identifier (fullmatch)
_MEANING = {
    "lower": "contact threshold: between lower and upper, RobotState::joint_contact / "
    "cartesian_contact report a contact and the robot keeps moving",
    "upper": "collision threshold: above it RobotState::joint_collision / cartesian_collision "
    "is set and the robot stops (franka::Robot::automaticErrorRecovery() resets it)",
    "acceleration": "thresholds used while the robot accelerates or decelerates",
    "nominal": "thresholds used at constant velocity",
}
_UNITS = {
    "torque": "N·m, one per joint (joints 1..7)",
    "force": "x, y, z forces in N and R, P, Y torques in N·m (libfranka's docs write [N] for "
    "all six)",
}


def franka_thresholds(
    gains,
    *,
    contact_fraction: float = 1.0,
    acceleration_factor: float = 1.0,
    force_thresholds=None,
    **kwargs,
) -> dict:
    """The eight arrays of ``setCollisionBehavior`` with their meaning, units and origin.

    Args:
      gains: a gains.json path, a gain pytree or a Deployment (``load_deployment``'s other
        arguments in ``kwargs``: thresholds, calibration, robot, ...).
      contact_fraction: lower = fraction x upper, in (0, 1].
      acceleration_factor: acceleration-phase thresholds = factor x nominal, >= 1.
      force_thresholds: 6 Cartesian collision thresholds (N, N·m) when no wrench was
        calibrated.

    Raises:
      ExportError: no calibrated joint thresholds, no Cartesian ones, not 7 joints, or a
        factor out of range.
    """
    if kwargs.get("wrench_thresholds") is None and force_thresholds is not None:
        kwargs["wrench_thresholds"] = force_thresholds
    dep = load_deployment(gains, **kwargs)
    if dep.n != 7:
        raise ExportError(
            f"libfranka's setCollisionBehavior takes 7 joint thresholds; these gains have {dep.n}"
        )
    if dep.thresholds is None:
        raise ExportError(
            "libfranka export needs calibrated joint thresholds: pass --thresholds (N·m, one "
            "or seven) or --calibration FILE (JSON with 'thresholds'); none are invented"
        )
    if dep.state_thresholds is not None:
        raise ExportError(
            "libfranka's collision thresholds are constant, and these grow with the motion "
            "(state-dependent): calibrate constant ones (momobs_jax.detection.calibrate("
            "..., features_used=())) for the libfranka export"
        )
    if dep.wrench_thresholds is None:
        raise ExportError(
            "libfranka export needs Cartesian thresholds too (no wrench was calibrated): pass "
            "--force-thresholds Fx,Fy,Fz,Mx,My,Mz (N, N·m) or a calibration file with "
            "'wrench_thresholds'"
        )
    for name, value, ok in (
        ("contact_fraction", contact_fraction, 0 < contact_fraction <= 1),
        ("acceleration_factor", acceleration_factor, acceleration_factor >= 1),
    ):
        if not (isinstance(value, (int, float)) and np.isfinite(value) and ok):
            bound = "in (0, 1]" if name == "contact_fraction" else ">= 1"
            raise ExportError(f"{name} must be a number {bound}, got {value!r}")
    upper_t, upper_f = dep.thresholds, dep.wrench_thresholds
    arrays = {
        "lower_torque_thresholds_acceleration": contact_fraction * acceleration_factor * upper_t,
        "upper_torque_thresholds_acceleration": acceleration_factor * upper_t,
        "lower_torque_thresholds_nominal": contact_fraction * upper_t,
        "upper_torque_thresholds_nominal": upper_t,
        "lower_force_thresholds_acceleration": contact_fraction * acceleration_factor * upper_f,
        "upper_force_thresholds_acceleration": acceleration_factor * upper_f,
        "lower_force_thresholds_nominal": contact_fraction * upper_f,
        "upper_force_thresholds_nominal": upper_f,
    }
    return {
        "format": FORMAT,
        "call": "franka::Robot::setCollisionBehavior (the 8-array overload, arguments in this "
        "order)",
        "units": _UNITS,
        "meaning": _MEANING,
        "mapping": {
            "upper": f"the calibrated detection thresholds ({dep.threshold_source})",
            "lower": f"contact_fraction = {contact_fraction:g} x upper",
            "acceleration": f"acceleration_factor = {acceleration_factor:g} x nominal",
            "caveat": "libfranka compares these with the robot's own external torque "
            "estimate, not with this observer's; check them on the robot",
        },
        **{k: v.tolist() for k, v in arrays.items()},
        "source": provenance(dep),
        "notes": list(dep.notes),
    }


def franka_cpp(gains, *, function: str = "momobs_set_collision_behavior", **kwargs) -> str:
    """A C++ snippet calling ``setCollisionBehavior`` with :func:`franka_thresholds`'s arrays
    (text from the input, in its comments, escaped by ``_format.c_comment``)."""
    t = franka_thresholds(gains, **kwargs)
    if not (isinstance(function, str) and _IDENT.fullmatch(function)):
        raise ExportError(f"function must be a C++ identifier, got {function!r}")
    lines = [
        f"// {c_comment(t['source'])}",
        "// franka::Robot::setCollisionBehavior, the 8-array overload.",
        f"//   lower_*: {_MEANING['lower']}.",
        f"//   upper_*: {_MEANING['upper']}.",
        f"//   *_acceleration: {_MEANING['acceleration']}; *_nominal: {_MEANING['nominal']}.",
        f"//   torque arrays: {_UNITS['torque']}; force arrays: {_UNITS['force']}.",
        f"//   upper = {c_comment(t['mapping']['upper'])}; lower = {t['mapping']['lower']};",
        f"//   acceleration = {t['mapping']['acceleration']}.",
        f"//   {t['mapping']['caveat']}.",
    ]
    lines += [f"// note: {c_comment(note)}" for note in t["notes"]]
    lines += ["#include <array>", "", "#include <franka/robot.h>", ""]
    lines.append(f"inline void {function}(franka::Robot& robot) {{")
    names = [k for k in t if k.endswith(("_acceleration", "_nominal"))]
    for name in names:
        size = 7 if "torque" in name else 6
        unit = "N·m" if "torque" in name else "N (x, y, z), N·m (R, P, Y)"
        lines.append(
            f"  const std::array<double, {size}> {name}{{{{{reals(t[name])}}}}};  // {unit}"
        )
    lines.append(
        "  robot.setCollisionBehavior(" + ",\n                             ".join(names) + ");"
    )
    lines.append("}")
    return "\n".join(lines) + "\n"
