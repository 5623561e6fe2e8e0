"""``momobs export GAINS --to ros2``: a ROS 2 parameters file for an observer node.

The format is ROS 2's params file (``ros2 run PKG EXE --ros-args --params-file FILE``): the
node's fully qualified name as the top key (the namespace, then the node name, as in the
ROS 2 documentation's example), then ``ros__parameters``; nested maps become dotted
parameter names (``gains.S1``), lists of doubles are ``double[]`` parameters (every number is
written with a decimal point: ROS 2 refuses lists of mixed integer and double). Every string
from the input is a double-quoted scalar or a comment escaped by ``momobs_jax.export._format``
(``yaml_string``, ``yaml_comment``): a name cannot add a key, a block or a document.
"""

from __future__ import annotations

import re

from momobs_jax.export._format import provenance, real, reals, yaml_comment, yaml_string
from momobs_jax.export.deploy import ExportError, load_deployment, require
from momobs_jax.export.json_export import unit

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # fullmatch: "$" would let a final "\n" in


def _check_names(node: str, namespace: str) -> str:
    if not (isinstance(node, str) and _TOKEN.fullmatch(node)):
        raise ExportError(
            f"node name {node!r} is not a ROS 2 node name (letters, digits, underscores; not "
            "starting with a digit)"
        )
    ns = namespace.strip()
    if ns in ("", "/"):
        return ""
    if not ns.startswith("/"):
        ns = "/" + ns
    if ns.endswith("/") or not all(_TOKEN.fullmatch(t) for t in ns[1:].split("/")):
        raise ExportError(
            f"namespace {namespace!r} is not a ROS 2 namespace ('/a/b': tokens of letters, "
            "digits, underscores, no trailing '/')"
        )
    return ns


def to_ros2(gains, *, node: str = "momobs_observer", namespace: str = "", **kwargs) -> str:
    """The ROS 2 parameters YAML of a deployment (arguments of ``load_deployment``).

    Args:
      gains: a gains.json path, a gain pytree or a Deployment.
      node: the node name (``momobs_observer``).
      namespace: its namespace (``""``: none; ``"/robot1"``).
    """
    ns = _check_names(node, namespace)
    dep = load_deployment(gains, **kwargs)
    require(dep, "dt", "the ROS 2 parameters")
    lines = [
        f"# {yaml_comment(provenance(dep))}",
        "# ROS 2 parameters file: ros2 run <package> <executable> --ros-args --params-file <this>",
        "# units: dt in s; torques and thresholds in N·m (hinge) or N (slide); gains as in the",
        "# paper, with X = momentum in N·m·s or N·s: "
        + ", ".join(f"{k} {unit(k)}" for k in dep.gains._fields),
    ]
    lines += [f"# note: {yaml_comment(note)}" for note in dep.notes]
    if ns:
        lines += [f"{ns}:", f"  {node}:"]
        indent = "    "
    else:
        lines += [f"/{node}:"]
        indent = "  "
    lines.append(f"{indent}ros__parameters:")
    p = indent + "  "
    lines.append(f"{p}observer: {yaml_string(dep.observer)}")
    lines.append(f"{p}discretization: {yaml_string(dep.discretization)}")
    lines.append(f"{p}joints: {dep.n}")
    if dep.joint_names:
        lines.append(f"{p}joint_names: [{', '.join(yaml_string(s) for s in dep.joint_names)}]")
    else:
        lines.append(f"{p}# joint_names unknown: pass --robot to write them")
    lines.append(f"{p}dt: {real(float(dep.dt or 0.0))}  # s")
    lines.append(f"{p}gains:")
    for name, values in dep.gains._asdict().items():
        lines.append(f"{p}  {name}: [{reals(values)}]  # {unit(name)}")
    lines.append(f"{p}detection:")
    if dep.thresholds is None:
        lines.append(f"{p}  enabled: false  # no calibrated thresholds were given")
    else:
        lines.append(f"{p}  enabled: true  # flag joint j where |tau_ext_j| > thresholds[j]")
        lines.append(f"{p}  thresholds: [{reals(dep.thresholds)}]  # N·m or N")
        lines.append(f"{p}  threshold_source: {yaml_string(dep.threshold_source or '')}")
        rule = dep.state_thresholds
        if rule is not None:
            lines.append(f"{p}  # state-dependent: thresholds[j] + qd_gain[j] |qd_j| + "
                         "qdd_gain[j] |a_j| + tau_gain[j] |tau_j|")  # fmt: skip
            lines.append(f"{p}  # a: qd's backward difference through a low-pass at qdd_cutoff")
            lines.append(f"{p}  qd_gain: [{reals(rule.qd_gain)}]  # N·m·s/rad or N·s/m")
            lines.append(f"{p}  qdd_gain: [{reals(rule.qdd_gain)}]  # N·m·s²/rad or N·s²/m")
            lines.append(f"{p}  tau_gain: [{reals(rule.tau_gain)}]  # 1")
            lines.append(f"{p}  qdd_cutoff: {real(rule.qdd_cutoff)}  # Hz")
    if dep.friction is not None:
        lines.append(f"{p}friction:  # tau_f = viscous qd + coulomb tanh(qd / v_c) + offset")
        lines.append(f"{p}  enabled: true")
        for name, values in dep.friction._asdict().items():
            lines.append(f"{p}  {name}: [{reals(values)}]")
    return "\n".join(lines) + "\n"
