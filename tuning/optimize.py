"""The optimiser loop: optax Adam with a decaying learning rate, multi-start (vmapped over
initial parameters), early stopping, a progress bar, and a result that keeps everything."""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

import momobs_jax as mo
from tuning.loss import DEFAULT_WEIGHTS, Batch, LossWeights, evaluate, loss
from tuning.parametrize import from_gains, to_gains


class TuneResult(NamedTuple):
    """What a tuning run found.

    Attributes:
      gains: the best start's gains (per joint), feasible for ``delta`` by construction.
      margins: their :class:`momobs_jax.Theorem1Margins` (FO: None).
      delta: the perturbation bounds used.
      loss_history: ``(steps, starts)`` smoothed-surrogate loss of every start.
      best_start: index of the start the gains come from (the best exact loss over the
        checked iterates of every start).
      loss_before, loss_after: surrogate loss of the best start's initial / kept gains.
      metrics_before, metrics_after: :func:`tuning.loss.evaluate` (exact observer) of the
        first start as given (e.g. the paper's gains, even if infeasible) and of the tuned
        gains.
      start_losses: exact loss of every start after projection onto the feasible set.
      steps: optimiser steps taken (early stopping may end before the budget).
      wall_time: seconds.
    """

    gains: object
    margins: object
    delta: mo.Delta
    loss_history: np.ndarray
    best_start: int
    loss_before: float
    loss_after: float
    metrics_before: dict
    metrics_after: dict
    start_losses: list
    steps: int
    wall_time: float


def _select(mask, new, old):
    """Per start (leading axis): ``new`` where ``mask`` else ``old``."""
    return jax.tree.map(
        lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old
    )


def make_step(batch: Batch, dt, delta, opt, weights=DEFAULT_WEIGHTS, smoothing=1e-3):
    """The surrogate objective of one start's parameters, and the jitted optimiser step
    ``update(params, state) -> (params, state, losses)`` over a leading axis of starts
    (loss and gradient over the whole batch of scenarios x seeds, vmapped over starts)."""

    def objective(p):
        return loss(to_gains(p, delta), batch, dt, weights, smoothing)

    @jax.jit
    def update(params, state):
        values, grads = jax.vmap(jax.value_and_grad(objective))(params)
        grads = jax.tree.map(lambda g: jnp.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0), grads)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, values

    return objective, update


def tune(
    starts: list,
    batch: Batch,
    dt: float,
    delta,
    *,
    weights: LossWeights = DEFAULT_WEIGHTS,
    steps: int = 300,
    learning_rate: float = 0.05,
    patience: int = 50,
    tol: float = 1e-4,
    smoothing: float = 1e-3,
    eval_every: int = 10,
    progress: bool = True,
) -> TuneResult:
    """Tune gains by gradient descent on the smoothed surrogate, from several starts at once.

    Args:
      starts: initial gain sets, all of one type (FO, SOSM or SOSML); infeasible ones are
        projected onto Theorem 1's set for ``delta``.
      batch: the scenarios x seeds (:class:`tuning.loss.Batch`).
      dt: sample period (s).
      delta: Theorem 1's ``(d1, d2, d3, d4)``.
      weights: loss weights.
      steps: the step budget; ``patience``: stop when the best loss has not improved by a
        relative ``tol`` for that many steps.
      learning_rate: Adam's initial rate on the log-gains, decayed exponentially to 10 %.
      smoothing: width of the smooth surrogate (N·s, SPEC section 2).
      eval_every: every this many steps, the exact observer's loss of every start is
        computed and each start's best iterate on it is kept (the result is the best of
        those, never worse on the exact loss than the projected starts).
      progress: show a progress bar (on a terminal).
    """
    if not starts:
        raise ValueError("give at least one starting gain set")
    kinds = {type(g) for g in starts}
    if len(kinds) != 1:
        raise ValueError(
            f"all starts must be one gain type, got {sorted(k.__name__ for k in kinds)}"
        )
    n = batch.inputs.tau.shape[-1]
    delta = mo.Delta(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in mo.Delta(*delta)))
    params0 = jax.tree.map(lambda *xs: jnp.stack(xs), *[from_gains(g, delta, n) for g in starts])

    schedule = optax.exponential_decay(
        learning_rate, transition_steps=max(steps, 1), decay_rate=0.1
    )
    opt = optax.adam(schedule)
    _, update = make_step(batch, dt, delta, opt, weights, smoothing)
    exact = jax.jit(jax.vmap(lambda p: loss(to_gains(p, delta), batch, dt, weights, None)))

    t0 = time.perf_counter()
    params, state = params0, opt.init(params0)
    history, best, since, taken = [], np.inf, 0, 0
    # each start's best iterate judged on the *exact* observer, checked every `eval_every`
    # steps: the surrogate ranks gains well only where its smoothing is small against the
    # chattering, so the exact loss decides what is kept
    best_exact, best_params = np.asarray(exact(params0)), params0
    start_losses = best_exact.copy()
    bar = tqdm(range(steps), desc="tuning", disable=None if progress else True, leave=False)
    for step in bar:
        params, state, values = update(params, state)
        values = np.asarray(values)
        history.append(values)
        taken += 1
        if (step + 1) % eval_every == 0 or step + 1 == steps:
            current_exact = np.asarray(exact(params))
            improved = current_exact < best_exact
            best_exact = np.where(improved, current_exact, best_exact)
            best_params = _select(jnp.asarray(improved), params, best_params)
        current = float(np.min(values))
        bar.set_postfix(loss=f"{current:.4g}", exact=f"{np.min(best_exact):.4g}", refresh=False)
        if current < best * (1 - tol):
            best, since = current, 0
        else:
            since += 1
            if since >= patience:
                break
    bar.close()
    current_exact = np.asarray(exact(params))  # the last iterate too
    improved = current_exact < best_exact
    best_exact = np.where(improved, current_exact, best_exact)
    best_params = _select(jnp.asarray(improved), params, best_params)
    history = np.stack(history)
    k = int(np.argmin(best_exact))
    gains = to_gains(jax.tree.map(lambda x: x[k], best_params), delta)
    return TuneResult(
        gains=gains,
        margins=None if isinstance(gains, mo.FirstOrderGains) else mo.theorem1(gains, delta),
        delta=delta,
        loss_history=history,
        best_start=k,
        loss_before=float(history[0, k]),
        loss_after=float(loss(gains, batch, dt, weights, smoothing)),
        metrics_before=evaluate(starts[0], batch, dt, weights),
        metrics_after=evaluate(gains, batch, dt, weights),
        start_losses=[float(x) for x in start_losses],
        steps=taken,
        wall_time=time.perf_counter() - t0,
    )
