"""Gradients with respect to every gain: finite, forward values untouched, equal to
central finite differences where the rollout is smooth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import euler_momentum, step_signal

import momobs_jax as mo
from momobs_jax.observers.nonlinearities import root, sign, sqrt_sign

DT = 1e-3


def step_inputs(n=2000, A=20.0, dtype=np.float64):
    tau_ext = step_signal(n, DT, A, 0.1)
    p = euler_momentum(tau_ext, DT)
    z = jnp.zeros(p.shape, dtype)
    return mo.ObserverInput(z, z, jnp.asarray(p, dtype)), jnp.asarray(tau_ext, dtype)


def central_differences(f, gains, rel=1e-4):
    out = []
    for i, name in enumerate(gains._fields):
        h = rel * gains[i]
        up, dn = gains._replace(**{name: gains[i] + h}), gains._replace(**{name: gains[i] - h})
        out.append((f(up) - f(dn)) / (2 * h))
    return np.array(out)


def test_naive_sqrt_sign_gradient_is_nan_ours_is_finite():
    """The regression that motivates the custom JVP: p~ = 0 exactly at the first sample."""
    naive = jax.grad(lambda x: jnp.sign(x) * jnp.sqrt(jnp.abs(x)))(0.0)
    assert np.isnan(naive)
    assert jax.grad(sqrt_sign)(0.0) == 0.0
    assert jax.grad(sqrt_sign)(4.0) == pytest.approx(0.25)


def test_forward_values_unchanged_by_safe_gradient(x64):
    x = jnp.concatenate([jnp.zeros(1), jnp.asarray(np.random.default_rng(0).normal(size=999))])
    np.testing.assert_array_equal(sqrt_sign(x), jnp.sign(x) * jnp.sqrt(jnp.abs(x)))
    np.testing.assert_array_equal(root(x), jnp.sign(x) * jnp.sqrt(jnp.abs(x)))
    np.testing.assert_array_equal(sign(x), jnp.sign(x))


@pytest.mark.parametrize(
    "gains",
    [mo.FirstOrderGains(25.0), mo.SOSMGains(80.0, 22.4), mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)],
    ids=["FO", "SOSM", "SOSML"],
)
def test_gradients_finite_at_first_sample_exact_observer(gains, x64):
    """Exact observers, through the reaching phase that starts at p~ = 0 (sample 0):
    every gain's gradient is finite and equals central differences (no sign flip of p~
    happens in this window, so the exact rollout is smooth in the gains)."""
    inp, tau_ext = step_inputs(n=160)  # the step at 0.1 s, then 60 samples of reaching

    def loss(g):
        return jnp.mean((mo.observe(g, inp, DT).tau_ext - tau_ext) ** 2)

    grad = np.array(jax.grad(loss)(gains))
    assert np.all(np.isfinite(grad))
    assert np.any(grad != 0)
    np.testing.assert_allclose(grad, central_differences(loss, gains), rtol=1e-5)


@pytest.mark.parametrize("eps", [1e-4, 1e-3, 1e-2])
@pytest.mark.parametrize("kind", ["SOSM", "SOSML"])
def test_smoothed_gradients_equal_finite_differences_over_2s(kind, eps, x64):
    """Through convergence and chattering (2 s), the smoothed surrogate's gradients equal
    central finite differences to relative error < 1e-3 (docs/observers.md)."""
    inp, tau_ext = step_inputs()
    gains = mo.SOSMGains(80.0, 22.4) if kind == "SOSM" else mo.SOSMLGains(80.0, 17.9, 1600.0, 80.0)

    @jax.jit
    def loss(g):
        return jnp.mean((mo.observe(g, inp, DT, smoothing=eps).tau_ext - tau_ext) ** 2)

    grad = np.array(jax.grad(loss)(gains))
    assert np.all(np.isfinite(grad))
    np.testing.assert_allclose(grad, central_differences(loss, gains), rtol=1e-3)


def test_first_order_gradient_equals_finite_differences_over_2s(x64):
    inp, tau_ext = step_inputs()

    def loss(g):
        return jnp.mean((mo.observe(g, inp, DT).tau_ext - tau_ext) ** 2)

    g = mo.FirstOrderGains(25.0)
    np.testing.assert_allclose(np.array(jax.grad(loss)(g)), central_differences(loss, g), rtol=1e-6)


def test_per_joint_gradients_float32():
    """float32, per-joint gains, smoothed SOSML over 2 s: finite, and each joint's gradient
    only depends on its own joint's signal (decoupled observers)."""
    inp, tau_ext = step_inputs(dtype=np.float32)
    inp2 = jax.tree.map(lambda x: jnp.concatenate([x, 0 * x], axis=1), inp)
    target = jnp.concatenate([tau_ext, 0 * tau_ext], axis=1)
    g = mo.SOSMLGains(*(jnp.full(2, v, jnp.float32) for v in (80.0, 17.9, 1600.0, 80.0)))

    def loss(g):
        return jnp.mean((mo.observe(g, inp2, DT, smoothing=1e-3).tau_ext[:, 0] - target[:, 0]) ** 2)

    grad = jax.grad(loss)(g)
    for leaf in grad:
        assert leaf.dtype == jnp.float32
        assert np.isfinite(leaf[0]) and leaf[0] != 0
        assert leaf[1] == 0


def _tuning_batch(dtype=np.float64):
    """2 runs x 400 samples x 2 joints: a step and a ramp torque under noise (point mass)."""
    from momobs_jax.tuning.loss import Batch

    rng = np.random.default_rng(0)
    t = np.arange(400) * DT
    tau_e = np.stack([step_signal(400, DT, 8.0, 0.15, 2), np.outer(t, [20.0, -30.0])])
    tau = rng.normal(size=tau_e.shape)
    p = np.stack([euler_momentum(tau_e[r], DT, tau[r]) for r in range(2)])
    p = p + 1e-4 * rng.normal(size=p.shape)  # measurement noise: chattering, not a clean step
    z = jnp.zeros(p.shape, dtype)
    inputs = mo.ObserverInput(jnp.asarray(tau, dtype), z, jnp.asarray(p, dtype))
    w = lambda m: jnp.asarray(np.broadcast_to(m, (2, 400)), dtype)  # noqa: E731
    return Batch(inputs, jnp.asarray(tau_e, dtype), w(t > 0.2), w(t < 0.1), w(t < 0))


@pytest.mark.parametrize("kind", ["SOSML", pytest.param("SOSM", marks=pytest.mark.slow), "FO"])
def test_forward_tuning_step_equals_the_reverse_mode_step(kind, x64):
    """make_step(gradient='forward') (stats_loss: observe_stats' forward sensitivities over
    all starts at once) gives the losses and the gradient step of reverse-mode autodiff of
    the rollout loss (tuning.loss.loss), per start."""
    import optax

    from momobs_jax.tuning.loss import LossWeights, loss, stats_loss
    from momobs_jax.tuning.optimize import make_step
    from momobs_jax.tuning.parametrize import from_gains, to_gains

    batch = _tuning_batch()
    delta = mo.Delta(*(jnp.full(2, x) for x in (0.2, 30.0, 0.1, 0.5)))
    make = {"SOSML": lambda s: mo.min_feasible_gains(delta, s),
            "SOSM": lambda s: mo.SOSMGains(60.0 * s, 15.0 * s),
            "FO": lambda s: mo.FirstOrderGains(30.0 * s)}[kind]  # fmt: skip
    starts = [from_gains(make(s), delta, 2) for s in (1.1, 1.5, 2.3)]
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *starts)
    weights = LossWeights(noise=0.5)
    gains = jax.vmap(lambda p: to_gains(p, delta))(params)
    per_start = jax.vmap(lambda p: loss(to_gains(p, delta), batch, DT, weights))(params)
    np.testing.assert_allclose(stats_loss(gains, batch, DT, weights), per_start, rtol=1e-10)
    opt = optax.sgd(1.0)  # the update is minus the gradient
    new = {}
    for gradient in ("reverse", "forward"):
        _, update = make_step(batch, DT, delta, opt, weights, gradient=gradient)
        p1, _, values = update(params, opt.init(params))
        np.testing.assert_allclose(values, per_start, rtol=1e-10)
        new[gradient] = jax.tree.map(lambda a, b: a - b, p1, params)
    for a, b in zip(new["forward"], new["reverse"], strict=True):
        assert np.all(np.abs(np.asarray(b)) > 0)
        np.testing.assert_allclose(a, b, rtol=1e-6)
    with pytest.raises(ValueError, match="weights.delay must be 0"):
        stats_loss(gains, batch, DT, LossWeights(delay=1.0))
    with pytest.raises(ValueError, match="gradient must be 'reverse' or 'forward'"):
        make_step(batch, DT, delta, opt, gradient="jvp")
