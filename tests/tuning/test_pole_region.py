"""A linear observer's poles (against characteristic polynomials and the continuous Kalman
filter's closed form) and the tuner's pole region: every iterate inside it, the region
binding where the unconstrained tune leaves it, nonsense refused naming the key."""

import json

import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax._toml import ConfigError
from momobs_jax.observers.poles import (
    PoleRegion,
    check_region,
    continuous_poles,
    discrete_poles,
    in_region,
    linear_kinds,
    pole_margins,
)
from momobs_jax.tuning import tune
from momobs_jax.tuning.config import validate
from momobs_jax.tuning.problems import point_mass_problem

DT = 1e-3


def _sorted(z):
    z = np.asarray(z, complex).ravel()
    return z[np.lexsort((z.imag, z.real))]


@pytest.mark.parametrize(
    "gains,poly",
    [
        # the error maps' characteristic polynomials, written from the recursions by hand
        (mo.FirstOrderGains(K=25.0), [1.0, -(1 - 25.0 * DT)]),
        (mo.DOBGains(G=40.0), [1.0, -(1 - 40.0 * DT)]),
        (mo.FilteredFOGains(K=25.0, W=300.0), np.polymul([1, -(1 - 25 * DT)], [1, -(1 - 0.3)])),
        (mo.ESOGains(W0=50.0), np.polymul([1, -(1 - 0.05)], [1, -(1 - 0.05)])),
        # e_{k+1} = e_k - dt r_k, r_{k+1} = r_k + dt K1 (K2 e_k - r_k)
        (mo.SecondOrderGains(K1=400.0, K2=300.0),
         [1.0, -(2 - DT * 400.0), 1 - DT * 400.0 + DT**2 * 400.0 * 300.0]),
        # prediction error of the steady filter: A (I - L C), A = [[1, dt], [0, 1]]
        (mo.SteadyKalmanGains(L1=0.2, L2=30.0),
         [1.0, -(2 - 0.2 - DT * 30.0), 1 - 0.2]),
    ],
    ids=["FO", "DOB", "FFO", "ESO", "MO2", "KFSS"],
)  # fmt: skip
def test_poles_are_the_roots_of_the_error_maps_characteristic_polynomial(gains, poly):
    # the polynomial with these roots (a double root's np.roots is only sqrt(eps) accurate)
    np.testing.assert_allclose(np.real(np.poly(discrete_poles(gains, DT))), poly, rtol=0,
                               atol=1e-12)  # fmt: skip
    # the stability check reads the same poles
    assert mo.discrete_stability(gains, DT).radius == pytest.approx(np.abs(np.roots(poly)).max())


def test_kalman_poles_tend_to_the_continuous_filters_butterworth_pair():
    """The random-walk KF's continuous steady state has the poles of ``s^2 + sqrt(2) w s +
    w^2`` (damping ``1 / sqrt 2``, ``w = (Q_c / R_c)^(1/4)``; here the intensity ``Q_c = Q``
    and a sample's variance ``R`` is ``R_c = R dt``); the discrete filter's ``ln(z) / dt``
    tends to them as ``dt -> 0``."""
    for dt, tol in ((1e-3, 2e-2), (1e-5, 2e-4)):
        w = 50.0
        R = 1e-6
        Q = w**4 * R * dt  # Q_c / R_c = Q / (R dt) = w^4
        for g in (mo.KalmanGains(Q=Q, R=R), mo.steady_kalman_gains(Q, R, dt)):
            s = continuous_poles(discrete_poles(g, dt), dt)
            expected = w * np.exp(1j * np.pi * np.array([0.75, -0.75]))
            np.testing.assert_allclose(_sorted(s), _sorted(expected), rtol=tol)
            m = pole_margins(discrete_poles(g, dt), dt, PoleRegion())
            assert float(m["damping"]) == pytest.approx(1 / np.sqrt(2), rel=tol)


def test_region_limits_in_continuous_terms():
    K = 100.0
    g = mo.FirstOrderGains(K=K)
    sigma = -np.log(1 - K * DT) / DT  # the exact decay of the sampled pole
    assert in_region(g, DT, PoleRegion(decay=sigma * 0.999))
    assert not in_region(g, DT, PoleRegion(decay=sigma * 1.001))
    assert in_region(g, DT, PoleRegion(bandwidth=sigma * 1.001))
    assert not in_region(g, DT, PoleRegion(bandwidth=sigma * 0.999))
    # explicit Euler's ringing: z = -0.5, s = (ln 0.5 + i pi) / dt, damping ln2 / |ln z|
    ring = mo.FirstOrderGains(K=1500.0)
    zeta = np.log(2) / np.hypot(np.log(2), np.pi)
    m = pole_margins(discrete_poles(ring, DT), DT, PoleRegion())
    assert float(m["damping"]) == pytest.approx(zeta, rel=1e-12)
    assert in_region(ring, DT, PoleRegion(damping=zeta * 0.99))
    assert not in_region(ring, DT, PoleRegion(damping=zeta * 1.01))
    assert not in_region(mo.FirstOrderGains(K=2500.0), DT, PoleRegion())  # |z| = 1.5
    # per joint, broadcast
    ok = in_region(mo.FirstOrderGains(K=np.array([10.0, 100.0, 1000.0])), DT,
                   PoleRegion(bandwidth=200.0))  # fmt: skip
    assert ok.tolist() == [True, True, False]


def test_poles_refused_where_there_are_none_and_regions_checked():
    assert set(linear_kinds()) >= {"FO", "FFO", "MO2", "ESO", "DOB", "KF", "KFSS"}
    with pytest.raises(ValueError, match=r"the SOSML observer has no poles.*linear observers "
                       r"are FO, FFO, MO2"):  # fmt: skip
        discrete_poles(mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0), DT)
    with pytest.raises(ValueError, match=r"damping must be in \[0, 1\), got 1.0"):
        check_region(PoleRegion(damping=1.0))
    with pytest.raises(ValueError, match=r"decay 300 1/s exceeds bandwidth 200"):
        check_region(PoleRegion(decay=300.0, bandwidth=200.0))
    with pytest.raises(ValueError, match=r"decay must be a finite number >= 0"):
        check_region(PoleRegion(decay=float("nan")))


@pytest.mark.parametrize(
    "observer,message",
    [
        ({"kind": "SOSML", "pole_damping": 0.5},
         r"\[observer\] pole_damping apply to the linear observers \(FO, .*\), not SOSML"),
        ({"kind": "MO2", "pole_decay": 300.0, "pole_bandwidth": 200.0},
         r"\[observer\] pole_decay = 300 1/s exceeds pole_bandwidth = 200 rad/s"),
        ({"kind": "MO2", "pole_damping": 1.0}, r"\[observer\] pole_damping must be >= 0 and < 1"),
        ({"kind": "MO2", "pole_bandwidth": -1.0}, r"\[observer\] pole_bandwidth must be > 0"),
        ({"kind": "MO2", "pole_decay": "fast"}, r"\[observer\] pole_decay must be a number"),
    ],
)  # fmt: skip
def test_pole_region_nonsense_is_refused_naming_the_key(observer, message):
    with pytest.raises(ConfigError, match=message):
        validate({"observer": observer})


@pytest.mark.slow
def test_tuned_poles_stay_in_the_region_which_binds(tmp_path, capsys):
    """MO2 on the point mass: unconstrained, the tune leaves a 45 rad/s bandwidth; with
    ``pole_bandwidth = 45`` and ``pole_damping = 0.8`` every accepted iterate (checked on
    the loss history's parameters through the result) and the result are inside, on the
    boundary it presses against."""
    problem = point_mass_problem(seeds=2, scenarios=2, lipschitz=50.0, duration=1.5)
    start = [mo.SecondOrderGains(K1=np.array([60.0]), K2=np.array([20.0]))]
    kw = dict(steps=30, progress=False, constraint="certificate")
    free = tune(start, problem.batch, problem.dt, problem.delta, **kw)
    region = PoleRegion(damping=0.8, bandwidth=45.0)
    assert not in_region(free.gains, problem.dt, region).all()  # the region binds
    held = tune(start, problem.batch, problem.dt, problem.delta, pole_region=region, **kw)
    assert in_region(held.gains, problem.dt, region).all()
    m = pole_margins(discrete_poles(held.gains, problem.dt), problem.dt, region)
    assert min(float(m["damping"][0]), float(m["bandwidth"][0]) / 45.0) < 0.05  # pressed
    assert held.metrics_after["loss"] < held.metrics_before["loss"]
    with pytest.raises(ValueError, match=r"start 0 \(joint 0: poles outside the region"):
        tune([mo.SecondOrderGains(K1=np.array([900.0]), K2=np.array([200.0]))],
                problem.batch, problem.dt, problem.delta, pole_region=region, **kw)  # fmt: skip
    with pytest.raises(ValueError, match=r"pole_region applies to linear observers"):
        tune([mo.PAPER_GAINS[1]["SOSML"]], problem.batch, problem.dt, problem.delta,
                pole_region=region, **kw)  # fmt: skip

    # the CLI: the region in gains.json, the FO compared inside the same region
    cfg = tmp_path / "t.toml"
    cfg.write_text('[problem]\nrobot = "point_mass"\nduration = 1.0\nseeds = 1\nscenarios = 1\n'
                   'lipschitz = 50.0\n[observer]\nkind = "MO2"\npole_bandwidth = 80.0\n'
                   "[optimizer]\nsteps = 10\n")  # fmt: skip
    from momobs_jax.apps.cli import main

    assert main(["tune", str(cfg), "--out", str(tmp_path / "out")]) == 0
    assert "poles in the region" in capsys.readouterr().out

    rec = json.loads((tmp_path / "out" / "gains.json").read_text())
    assert rec["pole_region"]["inside"] and rec["pole_region"]["bandwidth_max_rad_s"] == 80.0
    assert len(rec["pole_region"]["poles_s"][0]) == 2
    assert max(rec["first_order"]["K_after"]) <= (1 - np.exp(-80.0 * 1e-3)) / 1e-3
