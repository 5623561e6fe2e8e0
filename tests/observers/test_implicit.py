"""The implicit (backward-Euler) SOSM/SOSML against independent facts: the exact solution of
the per-sample inclusion, finite-time exactness without chattering on an Euler plant,
one-sample lag on ramps below S1, convergence to the explicit observer as dt -> 0, and
gradients equal to finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.observers.implicit import solve

SET1 = (80.0, 17.9, 1600.0, 80.0)


@pytest.fixture(autouse=True)
def float64(x64):
    yield


def _plant(tau_e, dt):
    """Point mass under explicit Euler: ``p_{k+1} = p_k + dt tau_e,k`` (no other force)."""
    tau_e = np.asarray(tau_e, float).reshape(-1, 1)
    p = np.concatenate([[[0.0]], np.cumsum(tau_e[:-1], axis=0) * dt])
    z = np.zeros_like(p)
    return mo.ObserverInput(jnp.asarray(z), jnp.asarray(z), jnp.asarray(p))


def _est(gains, inputs, dt, disc="implicit"):
    return np.asarray(mo.observe(gains, inputs, dt, discretization=disc).tau_ext[:, 0])


def test_solve_satisfies_the_inclusion_exactly():
    """``a x + b |x|^1/2 sgn x + c s = w`` with ``s in Sgn(x)``, over 10^5 random cases
    (both branches common), residual at rounding."""
    rng = np.random.default_rng(0)
    n = 100_000
    a, b, c = (np.exp(rng.uniform(-6, 3, n)) for _ in range(3))
    w = rng.normal(size=n) * np.exp(rng.uniform(-6, 3, n))
    x, s = (np.asarray(v) for v in solve(jnp.asarray(w), a, b, c))
    residual = a * x + b * np.sign(x) * np.sqrt(np.abs(x)) + c * s - w
    np.testing.assert_allclose(residual, 0, atol=1e-12 * (1 + np.abs(w)).max())
    inside = x == 0
    assert 0.2 < inside.mean() < 0.8
    assert np.all(np.abs(s[inside]) <= 1) and np.all(s[~inside] == np.sign(x[~inside]))


@pytest.mark.parametrize("sosm", [False, True])
def test_step_torque_is_exact_in_finite_time_without_chattering(sosm):
    """A 20 N step on the Euler plant: the implicit estimate equals the true torque (one
    sample late) to rounding from a finite sample on; the explicit one chatters by about
    1-3 S1 dt peak to peak. Goal of the issue: >= 10x smaller band; seen ~1e10x."""
    dt, n = 1e-3, 3000
    t = np.arange(n) * dt
    tau_e = np.where(t >= 0.1, 20.0, 0.0)
    inputs = _plant(tau_e, dt)
    g = mo.SOSMGains(S=80.0, T=22.4) if sosm else mo.SOSMLGains(*SET1)
    imp, exp = _est(g, inputs, dt), _est(g, inputs, dt, "explicit")
    late = slice(2000, None)
    band_imp = np.ptp(imp[late])
    band_exp = np.ptp(exp[late])
    assert band_imp < 1e-9, band_imp
    assert 0.9 * 80 * dt < band_exp < 3.5 * 80 * dt, band_exp
    assert band_exp / max(band_imp, 1e-300) > 1e6
    # finite time: p~ is exactly 0 (to rounding) and the estimate exact from a finite sample
    est = mo.observe(g, inputs, dt, discretization="implicit")
    p_err = np.abs(np.asarray(est.p_hat - inputs.p)[:, 0])
    exact = (np.abs(imp[1:] - tau_e[:-1]) < 1e-9) & (p_err[1:] < 1e-12)
    first = int(np.argmax(exact & (t[1:] > 0.1)))
    assert 0 < first < 1000 and np.all(exact[first:])


def test_ramp_below_S1_tracked_one_sample_late_above_it_lost():
    """Slope 50 N/s < S1 = 80: once reached, estimate_k = tau_e,k-1 exactly (lag one sample,
    error 50 dt). Slope 120 N/s > S = 80: the SOSM falls behind at 40 N/s, without bound; the
    SOSML's linear part holds it at a constant, non-zero error."""
    dt, n = 1e-3, 3000
    t = np.arange(n) * dt
    slow = 50.0 * np.maximum(t - 0.1, 0)
    est = _est(mo.SOSMLGains(*SET1), _plant(slow, dt), dt)
    np.testing.assert_allclose(est[2000:], slow[1999:-1], atol=1e-9)
    fast = 120.0 * np.maximum(t - 0.1, 0)
    lag = fast - _est(mo.SOSMGains(S=80.0, T=22.4), _plant(fast, dt), dt)
    np.testing.assert_allclose(np.diff(lag[1500:]) / dt, 40.0, rtol=1e-6)
    lag2 = fast - _est(mo.SOSMLGains(*SET1), _plant(fast, dt), dt)
    assert np.ptp(lag2[2000:]) < 1e-6 and lag2[-1] > 1.0


def test_implicit_and_explicit_converge_to_each_other_as_dt_shrinks():
    """On a smooth torque (a slow sine plus a bump) the two discretisations approximate the
    same continuous observer: their gap in the estimate shrinks with dt (about like dt)."""
    gaps = []
    for dt in (1e-3, 1e-4, 1e-5):
        t = np.arange(int(round(1.0 / dt))) * dt
        tau_e = 3 * np.sin(2 * np.pi * t) + 2 * np.exp(-(((t - 0.5) / 0.1) ** 2))
        inputs = _plant(tau_e, dt)
        g = mo.SOSMLGains(*SET1)
        d = _est(g, inputs, dt) - _est(g, inputs, dt, "explicit")
        gaps.append(np.sqrt(np.mean(d[t > 0.2] ** 2)))
    assert gaps[0] > 5 * gaps[1] > 25 * gaps[2], gaps


def test_gradients_are_finite_and_equal_central_differences():
    """Each implicit step is continuous and piecewise smooth in the gains: d loss / d gains
    by autodiff equals central differences (no smoothing needed)."""
    dt, n = 1e-3, 1500
    t = np.arange(n) * dt
    tau_e = 4 * np.sin(3 * t) + np.where(t > 0.5, 5.0, 0.0) * np.minimum((t - 0.5) * 20, 1)
    inputs = _plant(tau_e, dt)
    # noise makes the loss depend on every gain (without it the estimate is exact)
    p = inputs.p + 1e-4 * jax.random.normal(jax.random.PRNGKey(0), inputs.p.shape)
    inputs = inputs._replace(p=p)
    target = jnp.asarray(tau_e)

    def loss(theta):
        g = mo.SOSMLGains(*jnp.exp(theta))
        e = mo.observe(g, inputs, dt, discretization="implicit").tau_ext[:, 0]
        return jnp.mean((e[300:] - target[300:]) ** 2)

    theta = jnp.log(jnp.asarray(SET1))
    grad = np.asarray(jax.grad(loss)(theta))
    assert np.all(np.isfinite(grad))
    h = 1e-6
    fd = np.array(
        [(loss(theta.at[i].add(h)) - loss(theta.at[i].add(-h))) / (2 * h) for i in range(4)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-8 * np.abs(fd).max())


def test_discretization_is_checked_and_fo_ignores_it():
    g = mo.SOSMLGains(*SET1)
    inputs = _plant(np.ones(50), 1e-3)
    with pytest.raises(ValueError, match="discretization must be 'explicit'"):
        mo.observe(g, inputs, 1e-3, discretization="backward")
    fo = mo.FirstOrderGains(25.0)
    np.testing.assert_array_equal(
        mo.observe(fo, inputs, 1e-3).tau_ext,
        mo.observe(fo, inputs, 1e-3, discretization="implicit").tau_ext,
    )


@pytest.mark.slow
def test_study_runs_implicit_gain_sets_beside_explicit_ones(tmp_path):
    """``[gains.NAME] discretization = "implicit"`` in a study: the implicit set's metrics are
    those of observe(..., discretization="implicit") on the same run, the config's identity
    changes with it, and nonsense is refused naming the key."""
    from momobs_jax.studies.runner import (
        StudyConfigError,
        check_study_config,
        config_hash,
        run_study,
    )

    set1 = {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}

    def config(gains):
        raw = {
            "study": {"robot": "point_mass", "duration": 1.0, "seeds": 2, "chunk": 2,
                      "settle": 0.2, "thresholds": [0.5], "noise_power": 0.0},
            "scenarios": [{"name": "bump", "type": "joint_bump", "amplitude": 3.0, "width": 0.2,
                           "t0": 0.4}],
            "gains": gains,
        }  # fmt: skip
        return check_study_config(raw)

    cfg = config({"explicit": set1, "implicit": {**set1, "discretization": "implicit"}})
    assert cfg["discretization"] == {"implicit": "implicit"}
    assert config_hash(cfg) != config_hash(config({"explicit": set1, "implicit": set1}))
    res = run_study(cfg, tmp_path / "out", progress=False)
    alone = run_study(config({"explicit": set1}), tmp_path / "alone", progress=False)
    # grouped by form, the gain-set axis keeps the config's order
    np.testing.assert_array_equal(res.sel(gain_set="explicit"), alone.sel(gain_set="explicit"))
    rmse = {
        g: res.sel(gain_set=g, scenario="bump", metric="rmse") for g in ("explicit", "implicit")
    }
    ptp = {
        g: res.sel(gain_set=g, scenario="bump", metric="noise_ptp")
        for g in ("explicit", "implicit")
    }
    print(rmse, ptp)
    assert np.all(rmse["implicit"] < rmse["explicit"]), rmse
    with pytest.raises(StudyConfigError, match=r"discretization must be one of"):
        config({"x": {**set1, "discretization": "backward"}})
    with pytest.raises(StudyConfigError, match=r"applies to the SOSM and SOSML only"):
        config({"fo": {"K": 25.0, "discretization": "implicit"}})


@pytest.mark.slow
def test_tuning_the_implicit_observer():
    """The tuner runs the implicit form end to end (no smoothing needed): certified gains, an
    exact loss never worse than its starts; configs name the form, the FO has none."""
    from momobs_jax.tuning import tune
    from momobs_jax.tuning.config import ConfigError, validate
    from momobs_jax.tuning.problems import point_mass_problem

    problem = point_mass_problem(seeds=2, scenarios=2, lipschitz=10.0, duration=1.5)
    starts = [mo.min_feasible_gains(problem.delta, s) for s in (1.05, 1.5)]
    res = tune(starts, problem.batch, problem.dt, problem.delta, steps=20, eval_every=5,
               progress=False, discretization="implicit")  # fmt: skip
    assert bool(np.all(res.certificate.ok)) and bool(np.all(mo.certify(res.gains, res.delta).ok))
    # (the starts are ranked by the vmapped exact loss, metrics_after by evaluate: two
    # compiled programs whose float32 sums over the batch differ in the last bits)
    assert res.metrics_after["loss"] <= min(res.start_losses) * (1 + 1e-5)
    cfg = validate({"problem": {"robot": "point_mass"}, "observer": {"discretization": "implicit"}})
    assert cfg.observer.discretization == "implicit"
    with pytest.raises(ConfigError, match=r"discretization must be one of"):
        validate({"problem": {"robot": "point_mass"}, "observer": {"discretization": "bdf"}})
    with pytest.raises(ConfigError, match=r"SOSM and SOSML only"):
        validate({"problem": {"robot": "point_mass"},
                  "observer": {"kind": "FO", "discretization": "implicit"}})  # fmt: skip
