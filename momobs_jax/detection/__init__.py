"""Detection thresholds: a state-dependent rule and its conformal calibration for a target
false-alarm rate (docs/detection.md)."""

from momobs_jax.detection.conformal import (
    Calibration,
    calibrate,
    conformal_scale,
    false_alarm_rate,
    fit_shape,
    scores,
)
from momobs_jax.detection.rule import (
    StateThresholds,
    acceleration,
    alarms,
    filter_coefficient,
    state_thresholds,
    threshold_series,
)

__all__ = [
    "Calibration",
    "StateThresholds",
    "acceleration",
    "alarms",
    "calibrate",
    "conformal_scale",
    "false_alarm_rate",
    "filter_coefficient",
    "fit_shape",
    "scores",
    "state_thresholds",
    "threshold_series",
]
