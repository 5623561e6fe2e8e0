"""Bad input fails with a clear error naming the argument to fix."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import one_line

import momobs_jax as mo

DT = 1e-3
GOOD = mo.ObserverInput(jnp.zeros((10, 2)), jnp.zeros((10, 2)), jnp.zeros((10, 2)))
G = SET1 = mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)


def test_mismatched_input_shapes():
    with pytest.raises(ValueError, match="same"):
        mo.observe(G, GOOD._replace(beta=jnp.zeros((9, 2))), DT)


def test_one_dimensional_inputs():
    with pytest.raises(ValueError, match=r"ObserverInput\.tau must be \(T, n\)"):
        mo.observe(G, mo.ObserverInput(jnp.zeros(10), jnp.zeros(10), jnp.zeros(10)), DT)


def test_gains_of_wrong_length():
    with pytest.raises(ValueError, match=r"SOSMLGains\.S1 has 3 entries .* n = 2"):
        mo.observe(G._replace(S1=jnp.ones(3)), GOOD, DT)


def test_gains_of_wrong_rank():
    with pytest.raises(ValueError, match=r"FirstOrderGains\.K must be a scalar or a vector"):
        mo.observe(mo.FirstOrderGains(jnp.ones((2, 2))), GOOD, DT)


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf])
def test_non_positive_or_non_finite_gains(bad):
    with pytest.raises(ValueError, match=r"SOSMLGains\.T2 must be finite and > 0"):
        mo.observe(G._replace(T2=bad), GOOD, DT)
    with pytest.raises(ValueError, match=r"SOSMGains\.S must be finite and > 0"):
        mo.observe(mo.SOSMGains(jnp.array([1.0, bad]), 1.0), GOOD, DT)


@pytest.mark.parametrize("bad", [0.0, -1e-3, np.nan])
def test_bad_dt(bad):
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        mo.observe(G, GOOD, bad)


def test_dt_not_scalar():
    with pytest.raises(ValueError, match="dt must be a scalar"):
        mo.observe(G, GOOD, jnp.ones(2) * DT)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_inputs(bad):
    p = np.zeros((10, 2))
    p[4, 1] = bad
    with pytest.raises(ValueError, match=r"ObserverInput\.p contains NaN or inf .*index \(4, 1\)"):
        mo.observe(G, GOOD._replace(p=jnp.asarray(p)), DT)


def test_non_finite_inputs_inside_jit_with_debug():
    p = jnp.zeros((10, 2)).at[3, 0].set(jnp.nan)
    f = jax.jit(lambda x: mo.observe(G, x, DT, debug=True).tau_ext)
    with pytest.raises(Exception, match=r"ObserverInput\.p contains NaN"):
        jax.block_until_ready(f(GOOD._replace(p=p)))
    f(GOOD).block_until_ready()  # clean inputs pass


def test_non_positive_gains_inside_vmap_with_debug():
    gains = mo.SOSMLGains(jnp.array([80.0, -1.0]), 17.9, 1600.0, 80.0)
    axes = (mo.SOSMLGains(0, None, None, None),)
    f = jax.jit(jax.vmap(lambda g: mo.observe(g, GOOD, DT, debug=True).tau_ext, in_axes=axes))
    with pytest.raises(Exception, match=r"SOSMLGains\.S1 must be finite and > 0"):
        jax.block_until_ready(f(gains))


def test_wrong_gain_type():
    with pytest.raises(
        TypeError,
        match="FirstOrderGains, SOSMGains, SOSMLGains, .* or SteadyKalmanGains",
    ):
        mo.observe({"K": 25.0}, GOOD, DT)


def test_wrong_input_type():
    with pytest.raises(TypeError, match="ObserverInput"):
        mo.observe(G, (GOOD.tau, GOOD.beta, GOOD.p), DT)


def test_integer_inputs():
    with pytest.raises(TypeError, match="floating-point"):
        mo.observe(G, GOOD._replace(p=jnp.zeros((10, 2), jnp.int32)), DT)


def test_bad_smoothing():
    with pytest.raises(ValueError, match="smoothing"):
        mo.observe(G, GOOD, DT, smoothing=0.0)


def test_point_mass_bad_mass():
    with pytest.raises(ValueError, match="mass must be finite and > 0"):
        mo.point_mass(0.0)


def test_observer_input_bad_shape():
    robot = mo.point_mass(1.0)
    with pytest.raises(ValueError, match=r"qd must be \(T, 1\)"):
        robot.observer_input(jnp.zeros((5, 1)), jnp.zeros((5, 2)), jnp.zeros((5, 1)))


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
def test_messages_are_one_line(call, error, message):
    with pytest.raises(error, match=message) as err:
        call()
    one_line(err)
