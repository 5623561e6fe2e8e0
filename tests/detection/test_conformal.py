"""The state-dependent threshold rule and its conformal calibration: the rule against closed
forms, the conformal quantile's coverage against its exact finite-sample value, the shape fit
against a brute-force non-negative least squares, and the faults a user can make."""

import math

import numpy as np
import pytest

from momobs_jax import detection as d


def test_acceleration_of_a_velocity_ramp_is_the_first_order_step_response():
    dt, c, cutoff = 1e-3, 2.5, 10.0
    k = np.arange(300)
    qd = np.stack([c * k * dt, -3 * c * k * dt], axis=1)  # constant accelerations c, -3c
    lam = 1 - math.exp(-2 * math.pi * cutoff * dt)
    want = c * (1 - (1 - lam) ** k)  # a_k = a_(k-1) + lam (c - a_(k-1)), a_0 = 0
    a = np.asarray(d.acceleration(qd.astype(np.float32), dt, cutoff))
    assert a.dtype == np.float32
    np.testing.assert_allclose(a[:, 0], want, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(a[:, 1], -3 * want, rtol=2e-5, atol=1e-6)


def test_threshold_series_and_alarms_are_the_rule():
    rule = d.state_thresholds(
        [0.5, 1.0], qd_gain=[0.2, 0.0], qdd_gain=[0.0, 0.1], tau_gain=[0.0, 0.5], qdd_cutoff=5.0
    )
    dt = 1e-2
    qd = np.array([[0.0, 0.0], [1.0, -1.0], [1.0, -1.0]])
    tau = np.array([[3.0, 0.0], [3.0, -2.0], [3.0, 0.0]])
    lam = 1 - math.exp(-2 * math.pi * 5.0 * dt)
    a1 = lam * 100.0  # the velocity jumped by 1 over dt = 0.01
    want = np.array([[0.5, 1.0], [0.7, 2.0 + 0.1 * a1], [0.7, 1.0 + 0.1 * a1 * (1 - lam)]])
    np.testing.assert_allclose(np.asarray(d.threshold_series(rule, qd, dt, tau)), want, rtol=1e-6)
    est = np.array([[0.6, 0.0], [0.6, 0.0], [0.71, -0.99]])
    np.testing.assert_array_equal(
        np.asarray(d.alarms(rule, est, qd, dt, tau)),
        [[True, False], [False, False], [True, False]],
    )
    with pytest.raises(ValueError, match="pass tau"):
        d.threshold_series(rule, qd, dt)


@pytest.mark.parametrize("n, alpha", [(99, 0.05), (39, 0.1)])
def test_conformal_quantile_has_its_exact_finite_sample_coverage(n, alpha):
    """Scores uniform on [0, 1]: P(new > k) = 1 - k, whose mean over calibration sets is
    exactly (n + 1 - r) / (n + 1), r = ceil((n + 1)(1 - alpha))."""
    rng = np.random.default_rng(1)
    trials = 4000
    s = rng.uniform(size=(trials, n))
    k = np.array([d.conformal_scale(x[None], np.ones((1, n), bool), alpha, "sample") for x in s])
    r = math.ceil((n + 1) * (1 - alpha))
    exact = (n + 1 - r) / (n + 1)
    assert exact <= alpha
    se = math.sqrt(exact * (1 - exact) / (n + 2) / trials)
    assert abs(np.mean(1 - k) - exact) < 4 * se


def test_conformal_risk_control_bounds_the_expected_run_rate():
    """m runs of T uniform scores: E[a new run's alarm fraction] = E[1 - k] <= alpha, and not
    far below it (within 2 / (m + 1): the loss jumps by 1 / T)."""
    rng = np.random.default_rng(2)
    m, T, alpha, trials = 99, 10, 0.05, 1500
    k = np.array(
        [
            d.conformal_scale(rng.uniform(size=(m, T)), np.ones((m, T), bool), alpha, "run")
            for _ in range(trials)
        ]
    )
    rate = np.mean(1 - k)
    assert alpha - 2 / (m + 1) < rate <= alpha


def test_conformal_scale_refuses_too_little_data():
    with pytest.raises(ValueError, match="at least 999 calibration runs"):
        d.conformal_scale(np.ones((10, 5)), np.ones((10, 5), bool), 1e-3, "run")
    with pytest.raises(ValueError, match="at least 999 calibration samples"):
        d.conformal_scale(np.ones((1, 500)), np.ones((1, 500), bool), 1e-3, "sample")


def _brute_force_nnls(X, y):
    """The non-negative least squares by a fine grid over the slopes, the intercept exact."""
    best = (np.inf, None)
    for c1 in np.linspace(0, 1, 201):
        for c2 in np.linspace(0, 1, 201):
            r = y - X[:, 1] * c1 - X[:, 2] * c2
            c0 = r.mean()
            rss = np.sum((r - c0) ** 2)
            if c0 > 0 and rss < best[0]:
                best = (rss, np.array([c0, c1, c2]))
    return best[1]


def test_shape_fit_is_the_constrained_least_squares():
    rng = np.random.default_rng(3)
    dt, T = 1e-3, 3000
    t = np.arange(T) * dt
    qd = np.stack([np.sin(3 * t), 0.5 * np.cos(7 * t)], axis=1)
    speed, acc, _ = (np.asarray(x) for x in d.rule.features(qd, dt, 10.0))
    # joint 0: exactly 0.02 + 0.3 |qd| + 0.01 |a|; joint 1: a negative speed slope, clipped
    y0 = 0.02 + 0.3 * speed[:, 0] + 0.01 * acc[:, 0]
    y1 = 0.5 - 0.2 * speed[:, 1] + 0.05 * acc[:, 1] + 0.01 * rng.standard_normal(T)
    e = np.stack([y0, y1], axis=1) * np.where(rng.uniform(size=(T, 2)) < 0.5, -1, 1)
    shape = d.fit_shape(e, qd, dt)
    np.testing.assert_allclose([shape.base[0], shape.qd_gain[0], shape.qdd_gain[0]],
                               [0.02, 0.3, 0.01], rtol=1e-4)  # fmt: skip
    X = np.stack([np.ones(T), speed[:, 1], acc[:, 1]], axis=1)
    want = _brute_force_nnls(X[::10], np.abs(e[::10, 1]))
    X10 = X[::10]
    fit = d.conformal._nonnegative_fit(X10, np.abs(e[::10, 1]))
    assert fit[1] == 0.0  # the negative slope is clipped
    rss = lambda c: np.sum((X10 @ c - np.abs(e[::10, 1])) ** 2)  # noqa: E731
    assert rss(fit) <= rss(want) * (1 + 1e-9)


def test_calibrated_state_rule_holds_alpha_on_held_out_runs_and_is_lower_at_rest():
    """Heteroscedastic contact-free noise (its s.d. grows with the speed): the calibrated
    rule's false-alarm rate on fresh runs is at most alpha (up to sampling error), and its
    threshold at rest is below the constant rule of the same guarantee."""
    rng = np.random.default_rng(4)
    R, T, n, dt, alpha = 24, 1500, 2, 1e-3, 5e-3
    t = np.arange(T) * dt

    def runs():
        amp = rng.uniform(0.2, 2.0, (R, 1, n))
        qd = amp * np.sin(2 * np.pi * 0.7 * t[None, :, None] + rng.uniform(0, 6, (R, 1, n)))
        return (0.01 + 0.05 * np.abs(qd)) * rng.standard_normal((R, T, n)), qd

    e, qd = runs()
    cal = d.calibrate(e, qd, dt, alpha=alpha)
    const = d.calibrate(e, qd, dt, alpha=alpha, features_used=())
    assert const.rule.constant and not cal.rule.constant
    assert np.all(cal.rule.base < 0.5 * const.rule.base)
    assert cal.n_calibration == R // 2 * T and "exchangeable" in cal.guarantee
    rates = [d.false_alarm_rate(cal.rule, *runs(), dt) for _ in range(4)]
    assert np.mean(rates) <= alpha * 1.15  # 144k held-out samples: s.e. ~ 0.04 alpha


def test_calibrate_names_the_bad_argument():
    e, qd = np.zeros((2, 10, 2)), np.zeros((2, 10, 2))
    good = np.ones((2, 100, 2))
    for kwargs, msg in (
        ({"alpha": 0.0}, "alpha must be"),
        ({"alpha": 0.1, "unit": "seed"}, "unit must be"),
        ({"alpha": 0.1, "fit_fraction": 1.0}, "fit_fraction"),
        ({"alpha": 0.1, "features_used": ("torque",)}, "features must be"),
        ({"alpha": 0.1, "features_used": ("tau",)}, "pass tau"),
    ):
        with pytest.raises(ValueError, match=msg):
            d.calibrate(good, good, 1e-3, **kwargs)
    with pytest.raises(ValueError, match="qd must have"):
        d.calibrate(e, qd[:, :5], 1e-3)
    with pytest.raises(ValueError, match="all zero"):
        d.calibrate(np.zeros((2, 100, 2)), good, 1e-3, alpha=0.1)
    bad = good.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="estimates has NaN"):
        d.calibrate(bad, good, 1e-3, alpha=0.1)
    with pytest.raises(ValueError, match="dt must be"):
        d.calibrate(good, good, 0.0, alpha=0.1)
    with pytest.raises(ValueError, match="R >= 2"):
        d.calibrate(good[0], good[0], 1e-3, alpha=0.1, unit="run")
    with pytest.raises(ValueError, match="base must be > 0"):
        d.state_thresholds([1.0, 0.0])
    with pytest.raises(ValueError, match="qdd_cutoff"):
        d.state_thresholds(1.0, qdd_cutoff=-1.0)
