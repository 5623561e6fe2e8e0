"""Every metric against a synthetic signal with a known answer."""

import jax
import jax.numpy as jnp
import jaxtyping
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax import metrics as M

DT = 1e-3
T = np.arange(4000) * DT


def test_rmse_and_peak_error():
    truth = np.sin(2 * np.pi * T)
    est = truth + np.where(T > 2.0, 0.3, 0.1)
    mask = T > 1.0
    expected = np.sqrt((1 * 0.1**2 + 2 * 0.3**2) / 3)  # 1 s at 0.1 then 2 s at 0.3
    assert float(M.rmse(est, truth, mask)) == pytest.approx(expected, rel=1e-3)
    assert float(M.peak_error(est, truth, mask)) == pytest.approx(0.3, rel=1e-6)
    assert np.isnan(float(M.rmse(est, truth, np.zeros_like(mask))))


@pytest.mark.parametrize("delay_samples", [0, 7, 40])
def test_lag_of_a_delayed_copy(delay_samples):
    rng = np.random.default_rng(0)
    truth = np.convolve(rng.normal(size=T.size + 200), np.ones(25) / 25, mode="same")[: T.size]
    est = np.concatenate([np.zeros(delay_samples), truth[: T.size - delay_samples]])
    assert float(M.lag(jnp.asarray(est), jnp.asarray(truth), DT, 60)) == pytest.approx(
        delay_samples * DT
    )


def test_noise_std_and_peak_to_peak_of_white_noise():
    rng = np.random.default_rng(1)
    est = 0.05 * rng.normal(size=T.size) + 2.0
    mask = T < 3.0
    assert float(M.noise_std(est, mask)) == pytest.approx(0.05, rel=0.03)
    expected_ptp = est[mask].max() - est[mask].min()
    assert float(M.noise_peak_to_peak(est, mask)) == pytest.approx(expected_ptp, rel=1e-5)


def test_crossing_and_detection_delay():
    est = np.where(T >= 1.234, 5.0, 0.1)
    assert float(M.crossing_time(est, T, 3.0, 0.0)) == pytest.approx(1.234)
    assert float(M.detection_delay(est, T, 3.0, 1.2)) == pytest.approx(0.034, abs=1e-6)
    assert np.isinf(float(M.detection_delay(est, T, 3.0, 1.2, window=0.02)))
    assert np.isinf(float(M.crossing_time(est, T, 10.0, 0.0)))
    # negative torques count: |est|
    assert float(M.crossing_time(-est, T, 3.0, 0.0)) == pytest.approx(1.234)


def test_convergence_times():
    est = 10.0 * (1 - np.exp(-(T - 1.0).clip(0) / 0.1))  # first-order rise from t = 1 s
    # within 1 % after t = 1 + 0.1 ln(100)
    expected = 0.1 * np.log(100)
    assert float(M.convergence_time(est, T, 10.0, 1.0)) == pytest.approx(expected, abs=DT)
    assert float(M.convergence_time_to(est, np.full_like(T, 10.0), T, 1.0, 0.1)) == pytest.approx(
        expected, abs=DT
    )
    assert np.isinf(float(M.convergence_time(est, T, 20.0, 1.0)))
    assert float(M.rise_time(est, T, 10.0, 1.0)) == pytest.approx(0.1 * np.log(10), abs=DT)


def test_false_positive_rate():
    est = np.zeros(T.size)
    est[::100] = 4.0  # 1 % of the samples
    assert float(M.false_positive_rate(est, 3.0, np.ones(T.size, bool))) == pytest.approx(0.01)


def test_roc_of_known_distributions():
    rng = np.random.default_rng(2)
    quiet = jnp.asarray(rng.uniform(0, 1, 10_000))  # alarms: P(quiet > th) = 1 - th
    event = jnp.asarray(rng.uniform(0.5, 1.5, 10_000))  # detections: P(event > th)
    fpr, tpr = M.roc(quiet, event, jnp.array([0.25, 0.5, 0.75, 1.0]))
    np.testing.assert_allclose(fpr, [0.75, 0.5, 0.25, 0.0], atol=0.015)
    np.testing.assert_allclose(tpr, [1.0, 1.0, 0.75, 0.5], atol=0.015)


def test_first_joint_isolation():
    est = np.zeros((T.size, 3))
    est[T >= 0.5, 2] = 5.0
    est[T >= 0.6, 0] = 5.0
    assert int(M.first_joint(jnp.asarray(est), T, 3.0, 0.0)) == 2
    assert int(M.first_joint(jnp.asarray(est), T, jnp.array([3.0, 3.0, 9.0]), 0.0)) == 0
    assert int(M.first_joint(jnp.zeros((T.size, 3)), T, 3.0, 0.0)) == -1


def test_calibrated_thresholds_bound_the_noise_floor():
    rng = np.random.default_rng(3)
    runs = jnp.asarray(rng.normal(size=(16, T.size, 2)) * np.array([0.1, 0.5]))
    th = M.calibrate_thresholds(runs, T > 0.5, margin=1.5)
    np.testing.assert_allclose(th, 1.5 * np.abs(np.asarray(runs)[:, T > 0.5]).max(axis=(0, 1)))
    assert float(M.false_positive_rate(runs[0, :, 1], th[1], T > 0.5)) == 0.0


def test_metrics_jit_and_vmap():
    est = jnp.asarray(np.random.default_rng(4).normal(size=(8, T.size)))
    f = jax.jit(jax.vmap(lambda e: M.noise_std(e, T > 0.5)))
    np.testing.assert_allclose(f(est), np.std(np.asarray(est)[:, T > 0.5], axis=1), rtol=1e-4)


def test_masked_mean_per_axis_against_numpy_selection():
    """The one masked mean (metrics, observe_stats, the tuning loss): numpy's mean of the
    selected samples, per joint over runs and samples; an empty mask gives nan or 0."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(3, 50, 2))
    mask = rng.uniform(size=(3, 50)) < 0.3
    got = M.masked_mean(jnp.asarray(x), jnp.asarray(mask)[..., None], axis=(0, 1))
    np.testing.assert_allclose(got, x[mask].mean(axis=0), rtol=1e-6)
    assert got.shape == (2,)
    assert np.isnan(float(M.masked_mean(jnp.ones(5), jnp.zeros(5))))
    assert float(M.masked_mean(jnp.ones(5), jnp.zeros(5), empty=None)) == 0.0
    assert float(M.masked_mean(jnp.arange(4.0), jnp.array([0, 1, 1, 0]), empty=None)) == 1.5
    np.testing.assert_array_equal(M.mean_of(jnp.array([6.0, 0.0]), jnp.array([4, 0]), -1.0),
                                  [1.5, -1.0])  # fmt: skip


def test_shape_annotations_are_checked_at_run_time_in_the_tests():
    """conftest installs jaxtyping's import hook (beartype): a (T,) signal beside a (T - 1,)
    truth, or a (T, n) estimate where one joint's (T,) is annotated, fails the call, eagerly
    and while tracing under jit; arguments a function validates itself keep its message."""
    e = jnp.ones(10)
    with pytest.raises(jaxtyping.TypeCheckError, match="truth"):
        M.rmse(e, jnp.ones(9), e > 0)
    with pytest.raises(jaxtyping.TypeCheckError, match="estimate"):
        jax.jit(M.noise_std)(jnp.ones((10, 2)), e > 0)
    with pytest.raises(jaxtyping.TypeCheckError, match="mask"):
        M.calibrate_thresholds(jnp.ones((2, 10, 3)), jnp.ones((3, 10)))
    assert float(M.rmse(e, 0 * e, e > 0)) == 1.0  # right shapes pass
    with pytest.raises(
        TypeError,
        match="^gains must be FirstOrderGains, SOSMGains, SOSMLGains, .* or SteadyKalmanGains",
    ):
        mo.observe({"K": 25.0}, mo.ObserverInput(e[:, None], e[:, None], e[:, None]), DT)


def test_operating_characteristic_against_a_brute_force_count():
    """Per-joint thresholds calibrated on contact-free runs, then the first crossing over the
    joints of each event run: equal to loops over levels, joints and runs (random data),
    and, for estimates rising at a known slope, to the closed-form delay threshold / slope."""
    rng = np.random.default_rng(3)
    R0, R1, n = 40, 25, 3
    grid = np.geomspace(0.01, 10, 30)
    qmax = np.abs(rng.normal(size=(R0, n))) * np.array([0.1, 1.0, 0.3])
    delays = np.where(rng.uniform(size=(R1, n, 30)) < 0.8, rng.uniform(0, 0.1, (R1, n, 30)),
                      np.inf)  # fmt: skip
    levels = [0.0, 0.05, 0.2]
    op = M.operating_characteristic(qmax, delays, grid, levels)
    for i, q in enumerate(levels):
        for j in range(n):
            k = next(k for k in range(30) if sum(m > grid[k] for m in qmax[:, j]) <= q * R0)
            assert op.thresholds[i, j] == grid[k]
        alarms = sum(any(qmax[r, j] > op.thresholds[i, j] for j in range(n)) for r in range(R0))
        assert op.false_alarm_rate[i] == alarms / R0
        idx = [int(np.searchsorted(grid, op.thresholds[i, j])) for j in range(n)]
        first = [min(delays[r, j, idx[j]] for j in range(n)) for r in range(R1)]
        seen = [d for d in first if np.isfinite(d)]
        assert op.detection_rate[i] == len(seen) / R1
        assert op.delay_median[i] == pytest.approx(np.median(seen))
    assert op.false_alarm_rate[0] == 0.0  # level 0: above every contact-free run
    slope = np.array([10.0, 20.0, 5.0])  # N·m/s: crossing theta after theta / slope
    ramp = np.broadcast_to(grid[None, None, :] / slope[None, :, None], (R1, n, 30))
    op = M.operating_characteristic(qmax, ramp, grid, [0.0])
    np.testing.assert_allclose(op.delay_median[0], np.min(op.thresholds[0] / slope))
    with pytest.raises(ValueError, match="delays must be"):
        M.operating_characteristic(qmax, delays[:, :2], grid)
    with pytest.raises(ValueError, match="increasing"):
        M.operating_characteristic(qmax, delays, grid[::-1])
