"""``momobs export GAINS --to json``: the checked deployment as strict JSON (no NaN/inf)."""

from __future__ import annotations

import json

from momobs_jax.export.deploy import load_deployment

FORMAT = "momobs-export/1"

UNITS = {
    "K": "1/s",
    "S": "X/s^2",
    "T": "X^1/2/s",
    "S1": "X/s^2",
    "T1": "X^1/2/s",
    "S2": "1/s^2",
    "T2": "1/s",
    "W": "1/s",
    "K1": "1/s",
    "K2": "1/s",
    "W0": "rad/s",
    "G": "rad/s",
    "Q": "(N·m)²/s",
    "R": "X²",
    "L1": "1",
    "L2": "1/s",
}


def unit(field: str) -> str:
    """The unit of a gain field (a user-registered observer's: not known here)."""
    return UNITS.get(field, "unknown (a user-registered observer's gain)")


def to_dict(gains, **kwargs) -> dict:
    """The deployment (:func:`momobs_jax.export.load_deployment`'s arguments) as a dict."""
    dep = load_deployment(gains, **kwargs)
    out = {
        "format": FORMAT,
        "observer": dep.observer,
        "discretization": dep.discretization,
        "joints": dep.n,
        "joint_names": list(dep.joint_names) if dep.joint_names else None,
        "robot": dep.robot,
        "dt_s": dep.dt,
        "gains": {k: v.tolist() for k, v in dep.gains._asdict().items()},
        "gain_units": {k: unit(k) for k in dep.gains._fields}
        | {"X": "momentum: N·m·s (hinge) or N·s (slide)"},
        "thresholds": None if dep.thresholds is None else dep.thresholds.tolist(),
        "thresholds_unit": "N·m (hinge) or N (slide); flag where |tau_ext| > threshold",
        "threshold_source": dep.threshold_source,
        "state_thresholds": None
        if dep.state_thresholds is None
        else {k: v for k, v in dep.state_thresholds.as_json().items() if k != "base"},
        "state_thresholds_rule": "thresholds + qd_gain |qd| + qdd_gain |a| + tau_gain |tau|, "
        "a: qd's backward difference through a first-order low-pass at qdd_cutoff Hz",
        "wrench_thresholds": None
        if dep.wrench_thresholds is None
        else dep.wrench_thresholds.tolist(),
        "friction": None
        if dep.friction is None
        else {k: v.tolist() for k, v in dep.friction._asdict().items()},
        "friction_model": "tau_f = viscous qd + coulomb tanh(qd / v_c) + offset, "
        "subtracted from the known torque",
        "certified": dep.certified,
        "theorem1": {
            "ok": dep.theorem1_ok,
            "form": "consistent",
            "delta": None if dep.delta is None else [d.tolist() for d in dep.delta],
        },
        "source": dep.source,
        "source_sha256": dep.source_sha256,
        "notes": list(dep.notes),
    }
    return out


def to_json(gains, **kwargs) -> str:
    """:func:`to_dict` as strict JSON text."""
    return json.dumps(to_dict(gains, **kwargs), indent=2, allow_nan=False) + "\n"
