"""Fault injection (issue 12): every way a user, a crash or a second process can feed the
observers, studies and tuning something wrong, and what happens: refused before any
compute with a one-line message naming the argument, key or file (exit code 2 from the
command line), or recovered with nothing lost."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import momobs_jax as mo
from momobs_jax._stability import DiscretizationWarning, discrete_stability, warn_unstable

DT = 1e-3
SET1 = mo.SOSMLGains(S1=80.0, T1=17.9, S2=1600.0, T2=80.0)
GOOD = mo.ObserverInput(jnp.zeros((10, 2)), jnp.zeros((10, 2)), jnp.zeros((10, 2)))


def one_line(err) -> str:
    text = str(err.value if hasattr(err, "value") else err)
    assert "\n" not in text.strip(), text
    return text


def step_inputs(T=3000, amplitude=20.0, t_step=0.1):
    """A point mass pushed by a step (explicit Euler, the observers' exact plant)."""
    t = np.arange(T) * DT
    tau_e = np.where(t >= t_step, amplitude, 0.0)
    p = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * DT])[:, None]
    z = jnp.zeros((T, 1), jnp.float32)
    return mo.ObserverInput(z, z, jnp.asarray(p, jnp.float32)), tau_e


# --- 5. explicit-Euler instability --------------------------------------------------------
def test_first_order_stability_limit_matches_simulation():
    """K dt < 2 is the FO's limit: K = 1990 converges to the 20 N step, K = 2010 diverges
    (the issue's K = 2001 returned 153 N); the warning fires for the second only."""
    inputs, _ = step_inputs()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        est = mo.observe(mo.FirstOrderGains(1990.0), inputs, DT).tau_ext
    assert abs(float(est[-1, 0]) - 20.0) < 0.1
    with pytest.warns(DiscretizationWarning, match=r"K\*dt < 2 \(K < 2000"):
        est = mo.observe(mo.FirstOrderGains(2010.0), inputs, DT).tau_ext
    assert not abs(float(est[-1, 0])) < 1e6  # diverged (or overflowed)
    s = discrete_stability(mo.FirstOrderGains(jnp.array([1990.0, 2001.0])), DT)
    np.testing.assert_allclose(s.radius, [0.99, 1.001], rtol=1e-9)
    assert s.ok.tolist() == [True, False]


def test_sosml_linear_stability_matches_jury_and_simulation():
    """400 random (dt T2, dt^2 S2): the spectral radius agrees with Jury's conditions
    (0 < b < a, b > 2a - 4) and with a direct simulation of the observer on a 20 N step:
    every radius < 0.98 converges and never diverges, every radius > 1.02 diverges."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.01, 5, 400), rng.uniform(0.001, 3, 400)
    s = discrete_stability(mo.SOSMLGains(1.0, 1.0, b / DT**2, a / DT), DT)
    jury = (b < a) & (b > 2 * a - 4)
    clear = np.abs(s.radius - 1) > 1e-6
    np.testing.assert_array_equal(s.ok[clear], jury[clear])
    inputs, _ = step_inputs()
    gains = mo.SOSMLGains(jnp.ones(400), jnp.ones(400), jnp.asarray(b / DT**2), jnp.asarray(a / DT))
    axes = (mo.SOSMLGains(0, 0, 0, 0),)
    est = np.asarray(jax.jit(jax.vmap(lambda g: mo.observe(g, inputs, DT).tau_ext[:, 0],
                                      in_axes=axes))(gains))  # fmt: skip
    diverged = ~np.all(np.isfinite(est), axis=1) | (np.abs(est).max(axis=1) > 1e4)
    assert s.radius.min() < 0.98 and s.radius.max() > 1.02
    assert not diverged[s.radius < 0.98].any()
    assert diverged[s.radius > 1.02].all()
    # critically damped (set 1: S2 = T2^2/4): a double root 1 - dt T2 / 2, stable to T2 = 4/dt
    assert float(discrete_stability(SET1, DT).radius) == pytest.approx(1 - DT * 80 / 2)
    crit = discrete_stability(mo.SOSMLGains(1.0, 1.0, np.array([3990.0, 4010.0]) ** 2 / 4,
                                            np.array([3990.0, 4010.0])), DT)  # fmt: skip
    assert crit.ok.tolist() == [True, False]


def test_sliding_mode_terms_chatter_but_never_diverge():
    """The nonlinear part is bounded for any gains (the module's claim): S1 = 1e6 at
    1 kHz chatters by about 2 dt S1, finite; no warning (chattering is not instability)."""
    inputs, _ = step_inputs()
    for S1 in (1e5, 1e6):
        g = mo.SOSMLGains(S1, 1e3, 1600.0, 80.0)
        with warnings.catch_warnings():
            warnings.simplefilter("error", DiscretizationWarning)
            est = np.asarray(mo.observe(g, inputs, DT).tau_ext[-500:, 0])
        chatter = float(discrete_stability(g, DT).chatter)
        assert chatter == pytest.approx(DT * S1)
        assert np.all(np.isfinite(est)) and 0.5 * chatter < np.ptp(est) < 3 * chatter
    sosm = discrete_stability(mo.SOSMGains(1e9, 1e5), DT)
    assert bool(sosm.ok) and np.isnan(sosm.radius)


def test_unstable_gains_warn_in_observe_stats_and_not_on_tracers():
    inputs, tau_e = step_inputs(T=200)
    truth = jnp.asarray(tau_e, jnp.float32)[:, None]
    w = jnp.ones(200)
    with pytest.warns(DiscretizationWarning, match="FirstOrderGains"):
        mo.observe_stats(mo.FirstOrderGains(jnp.array([[25.0], [2500.0]])), inputs, truth, w, w,
                         DT, fused=False)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiscretizationWarning)
        jax.jit(lambda k: warn_unstable(mo.FirstOrderGains(k), DT))(2500.0)  # tracer: silent


# --- 6. values inside jit: debug=True gives the eager message ---------------------------
def _last_line(fn) -> str:
    with pytest.raises(Exception) as err:
        jax.block_until_ready(fn())
    return str(err.value).strip().splitlines()[-1]


@pytest.mark.parametrize(
    "case",
    [
        "nan_input",
        "negative_S1",
        "negative_dt",
    ],
)
def test_debug_inside_jit_reads_like_the_eager_check(case):
    p = GOOD.p.at[3, 0].set(jnp.nan)
    gains, inputs, dt = {
        "nan_input": (SET1, GOOD._replace(p=p), DT),
        "negative_S1": (SET1._replace(S1=-80.0), GOOD, DT),
        "negative_dt": (SET1, GOOD, -1e-3),
    }[case]
    with pytest.raises(ValueError) as eager:
        mo.observe(gains, inputs, dt)
    message = one_line(eager)
    jitted = jax.jit(lambda g, x, d: mo.observe(g, x, d, debug=True).tau_ext)
    assert _last_line(lambda: jitted(gains, inputs, jnp.asarray(dt))) == f"ValueError: {message}"


# --- clear messages -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "call,error,message",
    [
        (lambda: mo.observe(SET1._replace(S1="80"), GOOD, DT), TypeError,
         r"^SOSMLGains\.S1 must be a number or an array of numbers, got str '80'$"),
        (lambda: mo.observe(SET1, GOOD, "1e-3"), TypeError, r"^dt must be a number"),
        (lambda: mo.observe(SET1, mo.ObserverInput([[0.0, 0.0]] * 3, [[0.0, 0.0]] * 3,
                                                   [[0.0, 0.0]] * 3), DT),
         TypeError, r"^ObserverInput\.tau must be an array, got a list; convert it"),
        (lambda: mo.observe(SET1, mo.ObserverInput(*(x.astype(jnp.bfloat16) for x in GOOD)), DT),
         TypeError, r"^ObserverInput\.tau must be a floating-point \(float32 or float64\) "
                    r"array, got dtype bfloat16 \(half precision"),
        (lambda: mo.observe_stats(SET1._replace(S1=jnp.array([80.0])), GOOD._replace(
            p=jnp.zeros((10, 2), jnp.int32)), GOOD.p, jnp.ones(10), jnp.ones(10), DT),
         TypeError, r"^inputs\.p must be a floating-point"),
        (lambda: mo.observe_stats(mo.FirstOrderGains(jnp.array([25.0])), mo.ObserverInput(
            *(jnp.zeros((0, 2)),) * 3), jnp.zeros((0, 2)), jnp.ones(0), jnp.ones(0), DT),
         ValueError, r"^inputs need at least one seed, sample and joint, got \(S, T, n\) = "
                     r"\(1, 0, 2\)$"),
        (lambda: mo.observe_stats(mo.FirstOrderGains(["25"]), GOOD, GOOD.p, jnp.ones(10),
                                  jnp.ones(10), DT),
         TypeError, r"^gains\.K must be a number"),
    ],
)  # fmt: skip
def test_poor_messages_are_now_one_line(call, error, message):
    with pytest.raises(error, match=message) as err:
        call()
    one_line(err)


def test_simulate_int_reference_and_zero_samples():
    robot = mo.point_mass(1.0)
    ref = mo.hold_reference(jnp.zeros(1), 5)
    dist = mo.Disturbance(jnp.zeros((5, 1)), jnp.zeros((5, 6)))
    key = jax.random.PRNGKey(0)
    with pytest.raises(TypeError, match=r"^reference\.q must be a floating-point") as err:
        mo.simulate(robot, ref._replace(q=jnp.zeros((5, 1), jnp.int32)), dist, key)
    one_line(err)
    empty = mo.Reference(jnp.zeros((0, 1)), jnp.zeros((0, 1)))
    with pytest.raises(ValueError, match=r"^reference\.q must be \(T, 1\) with T >= 1") as err:
        mo.simulate(robot, empty, mo.Disturbance(jnp.zeros((0, 1)), jnp.zeros((0, 6))), key)
