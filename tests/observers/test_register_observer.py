"""An observer added from user code (``register_observer``), with its own step, outside the
package: it runs through observe, observe_stats (scan path), simulate + estimate, a study and
``momobs tune``, and every result is checked against a recursion written here."""

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax.observers.registry import unregister_observer


class FilteredFOGains(NamedTuple):
    """A first-order observer (gain K) whose estimate is low-passed (cut-off W, 1/s)."""

    K: object
    W: object


class FilteredFOState(NamedTuple):
    integral: object
    p0: object
    y: object


def init(gains, first):
    zero = first.p * 0
    return FilteredFOState(zero, first.p, zero)


def step(gains, state, x, dt, eps=None):
    r = gains.K * (x.p - state.p0 - state.integral)
    p_hat_dot = x.tau + x.beta + r
    new = FilteredFOState(state.integral + dt * p_hat_dot, state.p0,
                          state.y + dt * gains.W * (r - state.y))  # fmt: skip
    return new, mo.Estimate(tau_ext=state.y, p_hat=state.p0 + state.integral, p_hat_dot=p_hat_dot)


def stability(gains, dt):
    radius = np.maximum(np.abs(1 - gains.K * dt), np.abs(1 - gains.W * dt))
    return radius, 0.0 * radius


def reference(K, W, p, tau, beta, dt):
    """The same observer, sample by sample in plain Python (float64)."""
    integral, y, out = 0.0, 0.0, []
    for k in range(len(p)):
        r = K * (p[k] - p[0] - integral)
        out.append(y)
        integral, y = integral + dt * (tau[k] + beta[k] + r), y + dt * W * (r - y)
    return np.array(out)


@pytest.fixture
def filtered_fo():
    spec = mo.register_observer(
        "LPFO", FilteredFOGains, init, step, stability=stability,
        default=lambda n, dt: FilteredFOGains(K=np.full(n, 30.0), W=np.full(n, 60.0)),
    )  # fmt: skip
    yield spec
    unregister_observer("LPFO")


def test_it_runs_through_observe_and_observe_stats(filtered_fo):
    assert "LPFO" in mo.observers()
    g = mo.default_gains("LPFO", 1, 1e-3)
    assert isinstance(g, FilteredFOGains) and float(g.K[0]) == 30.0
    dt, T = 1e-3, 600
    t = np.arange(T) * dt
    tau_e = np.where(t >= 0.1, 4.0, 0.0)
    p = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * dt])
    x = mo.ObserverInput(jnp.zeros((T, 1)), jnp.zeros((T, 1)), jnp.asarray(p[:, None], jnp.float32))
    est = mo.observe(g, x, dt).tau_ext[:, 0]
    np.testing.assert_allclose(est, reference(30.0, 60.0, p, 0 * p, 0 * p, dt), atol=2e-5)
    assert abs(float(est[-1]) - 4.0) < 0.05
    # a batch of gain sets through observe_stats' scan path: the estimates' statistics
    Ks = jnp.asarray([10.0, 30.0, 90.0])
    batch = FilteredFOGains(K=Ks[:, None], W=jnp.full((3, 1), 60.0))
    track = jnp.asarray(t >= 0.1, jnp.float32)  # the transient: the filter shows
    quiet = jnp.asarray(t < 0.1, jnp.float32)
    st = mo.observe_stats(batch, x, jnp.asarray(tau_e[:, None], jnp.float32), track, quiet, dt,
                          statistics=("sse",), fused=False)  # fmt: skip
    for i, K in enumerate(np.asarray(Ks)):
        e = reference(float(K), 60.0, p, 0 * p, 0 * p, dt)
        sse = np.sum(((e - tau_e) ** 2)[t >= 0.1])
        np.testing.assert_allclose(np.asarray(st.sse)[i, 0], sse, rtol=2e-4)
    with pytest.raises(ValueError, match=r"fused=True: observer LPFO was registered without"):
        mo.observe_stats(batch, x, jnp.asarray(tau_e[:, None]), track, quiet, dt, fused=True)
    # its own stability fact drives the warning
    with pytest.warns(mo.DiscretizationWarning, match=r"FilteredFOGains: explicit Euler"):
        mo.observe(FilteredFOGains(K=30.0, W=3000.0), x, dt)
    with pytest.raises(ValueError, match=r"an observer named 'LPFO' is registered already"):
        mo.register_observer("LPFO", FilteredFOGains, init, step)


@pytest.mark.slow
def test_it_runs_through_simulate_estimate_a_study_and_tune(filtered_fo, tmp_path, capsys):
    from momobs_jax.apps.cli import main
    from momobs_jax.studies.runner import check_study_config, run_study

    robot = mo.point_mass(1.0)
    n = 800
    push = jnp.zeros((n, 1)).at[200:, 0].set(3.0)
    run = mo.simulate(robot, mo.hold_reference(jnp.zeros(1), n), mo.Disturbance(push,
                      jnp.zeros((n, 6))), jax.random.PRNGKey(0), simulator="mjx")  # fmt: skip
    g = FilteredFOGains(K=30.0, W=60.0)
    est = mo.estimate(robot, g, run.q_mes, run.qd_mes, run.tau_mes, robot.dt)
    inputs = robot.observer_input(run.q_mes, run.qd_mes, run.tau_mes)
    np.testing.assert_allclose(
        est.tau_ext[:, 0],
        reference(30.0, 60.0, *(np.asarray(v[:, 0], np.float64) for v in (inputs.p, inputs.tau,
                                                                           inputs.beta)),
                  robot.dt), atol=1e-3)  # fmt: skip
    assert abs(float(est.tau_ext[-1, 0]) - 3.0) < 0.1
    # a study: its [gains] table named by the observer's fields
    raw = {"study": {"robot": "point_mass", "duration": 0.4, "seeds": 2, "chunk": 2,
                     "settle": 0.1, "track_after": 0.1, "thresholds": [0.5]},
           "scenarios": [{"name": "bump", "type": "joint_bump", "amplitude": 3.0, "width": 0.1,
                          "t0": 0.2}],
           "gains": {"ffo": {"K": 30.0, "W": 60.0}, "fo": {"K": 30.0}}}  # fmt: skip
    result = run_study(check_study_config(raw), tmp_path / "study", progress=False)
    rmse = result.sel(gain_set="ffo", metric="rmse")
    assert rmse.shape == (2, 1, 1, 1) and np.all(np.isfinite(rmse))
    assert not np.allclose(rmse, result.sel(gain_set="fo", metric="rmse"))
    # momobs tune, in this process (the observer is registered here)
    cfg = tmp_path / "ffo.toml"
    cfg.write_text('[problem]\nrobot = "point_mass"\nduration = 1.0\nseeds = 2\nscenarios = 1\n'
                   'lipschitz = 10.0\n[observer]\nkind = "LPFO"\ncompare_fo = false\n'
                   "[optimizer]\nsteps = 15\n")  # fmt: skip
    assert main(["tune", str(cfg), "--out", str(tmp_path / "tune"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "LPFO: loss (exact)" in printed and "(default gains" in printed
    data = json.loads((tmp_path / "tune" / "gains.json").read_text())
    assert data["observer"] == "LPFO" and data["certificate"] is None
    assert data["loss_after"] <= min(data["start_losses"]) * (1 + 1e-6)
    tuned, meta = mo.load_gains(tmp_path / "tune" / "gains.json")
    assert isinstance(tuned, FilteredFOGains) and meta["observer"] == "LPFO"
    # the exporters read the registry: no C runtime for it, refused by name before writing
    from momobs_jax.export import ExportError, load_deployment

    no_c = "observer LPFO has no C runtime.*FO, SOSM, SOSML, FFO, MO2, ESO, DOB, KF or KFSS"
    with pytest.raises(ExportError, match=no_c):
        load_deployment(tmp_path / "tune" / "gains.json")
    assert main(["export", str(tmp_path / "tune" / "gains.json"), "--to", "c"]) == 2
    assert "observer LPFO has no C runtime" in capsys.readouterr().err
