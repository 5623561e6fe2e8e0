"""The model-error Monte Carlo: a payload the model lacks is an inertia error ``-m_p qdd`` on
the point mass, which thresholds calibrated on the exact model cannot hold and thresholds
calibrated on the robot's own free motion can; the state rule finds the acceleration."""

import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.sim.motions import move_pause
from momobs_jax.studies.model_error import ModelError, model_error_study


@pytest.mark.slow
def test_a_payload_breaks_exact_model_thresholds_and_own_calibration_holds_alpha():
    robot = mo.point_mass()
    alpha = 0.02
    res = model_error_study(
        robot, {"FO25": mo.FirstOrderGains(K=25.0)},
        {"payload": ModelError(payload=0.5), "inertia": ModelError(inertia=0.3)},
        alpha=alpha, unit="sample", runs=24, held=12, duration=1.0, seed=3,
    )  # fmt: skip
    got = {(r.error, r.thresholds): r for r in res.rows}
    assert len(res.rows) == 3 * 3 and {r.observer for r in res.rows} == {"FO25"}
    # exact model: the noise floor alone, within alpha
    assert got["exact", "exact model"].ok and got["exact", "constant"].ok
    # a 0.5 kg payload on 1 kg moving at up to ~10 m/s^2: 5 N against a ~mN noise floor
    assert got["payload", "exact model"].rate > 0.3 and not got["payload", "exact model"].ok
    for err in ("payload", "inertia"):  # the same wrong robot calibrated on and held out
        for kind in ("constant", "state"):
            assert got[err, kind].rate <= 1.5 * alpha, (err, kind)  # 12 held-out runs
    assert "| payload | FO25 | exact model |" in res.table()


def test_move_pause_references_are_smooth_moves_with_pauses():
    rng = np.random.default_rng(0)
    dt = 1e-3
    ref = move_pause(rng, np.array([0.1, -0.2]), 3, 2500, dt, reach=0.3)
    q, qd = np.asarray(ref.q), np.asarray(ref.qd)
    np.testing.assert_allclose(q[:, 0], [[0.1, -0.2]] * 3)  # starts at rest at q0
    assert np.all(np.abs(q - [0.1, -0.2]) <= 0.3 + 1e-6)
    # qd is q's derivative (central differences of the quintic, O(dt^2) inside a move)
    np.testing.assert_allclose(np.gradient(q, dt, axis=1)[:, 1:-1], qd[:, 1:-1], atol=5e-3)
    still = np.abs(qd).max(axis=2) < 1e-9
    assert 0.2 < still.mean() < 0.8  # pauses and moves


def test_model_error_study_names_bad_arguments():
    robot = mo.point_mass()
    g = {"FO": mo.FirstOrderGains(K=25.0)}
    for kwargs, msg in (
        ({"errors": {}}, "errors must be"),
        ({"errors": {"x": ModelError(inertia=0.7)}}, "out of range"),
        ({"alpha": 2.0}, "alpha must be"),
        ({"runs": 1}, "runs must be"),
        ({"motion": "dance"}, "motion must be"),
    ):
        args = {"errors": {"x": ModelError(payload=0.1)}, **kwargs}
        with pytest.raises(ValueError, match=msg):
            model_error_study(robot, g, **args)
