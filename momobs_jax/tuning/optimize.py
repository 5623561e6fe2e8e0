"""The optimiser loop: optax Adam with a decaying learning rate, multi-start (vmapped over
initial parameters), early stopping, a progress bar, and a result that keeps everything."""

from __future__ import annotations

import functools
import hashlib
import time
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from momobs_jax import _atomic
from momobs_jax.observers.poles import PoleRegion, check_region
from momobs_jax.observers.registry import observer_spec
from momobs_jax.studies.storage import set_aside
from momobs_jax.theory.certify import Certificate, certify, verify_certificate
from momobs_jax.theory.theorem1 import Delta, Theorem1Margins, theorem1
from momobs_jax.tuning.feasible import Carried, accept, start_certificates, uses_certificate
from momobs_jax.tuning.loss import (
    DEFAULT_WEIGHTS,
    Batch,
    LossWeights,
    evaluate,
    jitted_loss,
    loss,
    static_settings,
    stats_loss,
)
from momobs_jax.tuning.parametrize import check_constraint, from_gains, to_gains


class TuneResult(NamedTuple):
    """What a tuning run found.

    Attributes:
      gains: the best start's gains (per joint), inside the constraint for ``delta``.
      margins: their :class:`momobs_jax.Theorem1Margins` (FO: None).
      delta: the perturbation bounds used.
      loss_history: ``(steps, starts)`` smoothed-surrogate loss of every start.
      best_start: index of the start the gains come from (the best exact loss over the
        checked iterates of every start).
      loss_before, loss_after: surrogate loss of the best start's initial / kept gains.
      metrics_before, metrics_after: :func:`momobs_jax.tuning.loss.evaluate` (exact observer) of the
        first start as given (e.g. the paper's gains, even if infeasible) and of the tuned
        gains.
      start_losses: exact loss of every start after projection onto the feasible set.
      steps: optimiser steps taken (early stopping may end before the budget).
      wall_time: seconds.
      constraint: ``"certificate"``, ``"theorem1"`` or ``"none"``
        (:mod:`momobs_jax.tuning.feasible`).
      certificate: the gains' :class:`momobs_jax.Certificate` at ``delta`` (a full search,
        checked), where the constraint is the certificate; else None.
      accepted: ``(steps, starts)`` mean fraction of the optimiser's step the constraint let
        through (1: the whole step on every joint; 0: no joint moved).
    """

    gains: object
    margins: Theorem1Margins | None
    delta: Delta
    loss_history: np.ndarray
    best_start: int
    loss_before: float
    loss_after: float
    metrics_before: dict
    metrics_after: dict
    start_losses: list
    steps: int
    wall_time: float
    constraint: str = "theorem1"
    certificate: Certificate | None = None
    accepted: np.ndarray | None = None


def _select(mask, new, old):
    """Per start (leading axis): ``new`` where ``mask`` else ``old``."""
    return jax.tree.map(
        lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old
    )


class _Loop(NamedTuple):
    """Everything the optimiser loop carries from one step to the next (a checkpoint)."""

    params: object
    state: object
    history: list
    best: float
    since: int
    taken: int
    best_exact: np.ndarray
    best_params: object
    finished: bool
    carried: Carried
    best_carried: Carried
    accepted: list


#: the layout of a checkpoint's loop state (2: Adam's state without a schedule's count)
CHECKPOINT_FORMAT = 2


def _identity(params0, batch, *settings) -> str:
    """What a checkpoint must match to be resumed: the starts, the batch, the settings, the
    loop state's layout."""
    h = hashlib.sha256(repr((CHECKPOINT_FORMAT, settings)).encode())
    for leaf in jax.tree.leaves((params0, batch)):
        h.update(np.ascontiguousarray(leaf).tobytes())
    return h.hexdigest()


def _save_checkpoint(path: Path, identity: str, loop: _Loop) -> None:
    leaves = jax.tree.leaves((loop.params, loop.state, loop.best_params, loop.carried,
                              loop.best_carried))  # fmt: skip
    arrays = {f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)}
    _atomic.write(path, lambda f: np.savez(
        f, identity=identity, history=np.asarray(loop.history).reshape(loop.taken, -1),
        best=loop.best, since=loop.since, taken=loop.taken, best_exact=loop.best_exact,
        finished=loop.finished, accepted=np.asarray(loop.accepted).reshape(loop.taken, -1),
        **arrays))  # type: ignore[arg-type]  # fmt: skip


def _load_checkpoint(path: Path, identity: str, fresh: _Loop) -> _Loop:
    """The loop state saved in ``path``, or ``fresh`` (the file set aside if it is bad)."""
    if not path.is_file():
        return fresh
    template = (fresh.params, fresh.state, fresh.best_params, fresh.carried, fresh.best_carried)
    leaves, treedef = jax.tree.flatten(template)
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["identity"]) != identity:
                why = "belongs to another tuning run (other config, starts or settings)"
            else:
                why = None
                stored = [z[f"leaf{i}"] for i in range(len(leaves))]
                if any(np.shape(a) != np.shape(x) for a, x in zip(stored, leaves, strict=True)):
                    raise ValueError("its loop state has other shapes than this run's")
                saved = [
                    np.asarray(a, x.dtype) if isinstance(x, np.ndarray) else jnp.asarray(a, x.dtype)
                    for a, x in zip(stored, leaves, strict=True)
                ]
                params, state, best_params, carried, best_carried = jax.tree.unflatten(
                    treedef, saved)  # fmt: skip
                taken = int(z["taken"])
                loop = _Loop(params, state, list(z["history"]), float(z["best"]),
                             int(z["since"]), taken, z["best_exact"], best_params,
                             bool(z["finished"]), carried, best_carried,
                             list(z["accepted"]))  # fmt: skip
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        why = f"unreadable ({type(err).__name__}: {err})"
    if why is None:
        return loop
    set_aside(path, why, "starting over", UserWarning)
    return fresh


def _values_and_grads(params, batch: Batch, delta, dt, weights, smoothing, discretization,
                      gradient, constraint, block):  # fmt: skip
    """Every start's surrogate loss and its gradient (non-finite entries zeroed), over a
    leading axis of starts: reverse mode vmapped over starts, or all starts at once by
    forward sensitivities (:func:`make_step`)."""

    def objective(p):
        return loss(to_gains(p, delta, constraint), batch, dt, weights, smoothing, discretization)

    def objectives(params):  # (starts,): the starts are independent, so grad(sum) is theirs
        gains = jax.vmap(lambda p: to_gains(p, delta, constraint))(params)
        values = stats_loss(gains, batch, dt, weights, smoothing, discretization, block=block)
        return jnp.sum(values), values

    if gradient == "forward":
        (_, values), grads = jax.value_and_grad(objectives, has_aux=True)(params)
    else:
        values, grads = jax.vmap(jax.value_and_grad(objective))(params)
    grads = jax.tree.map(lambda g: jnp.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0), grads)
    return values, grads


def make_step(batch: Batch, dt, delta, opt, weights=DEFAULT_WEIGHTS, smoothing=1e-3,
              discretization="explicit", gradient="reverse", block="auto",
              constraint="theorem1"):  # fmt: skip
    """The surrogate objective of one start's parameters, and the jitted optimiser step
    ``update(params, state) -> (params, state, losses)`` over a leading axis of starts
    (loss and gradient over the whole batch of scenarios x seeds, vmapped over starts), for
    any optax optimiser ``opt`` (:func:`tune` uses one compiled Adam step for all its calls).

    ``gradient="reverse"`` (default): reverse-mode autodiff through the observer's scan;
    ``"forward"``: every start at once through :func:`momobs_jax.tuning.loss.stats_loss`
    (``observe_stats``' forward sensitivities; the Pallas kernel on a GPU, of shape
    ``block`` as ``observe_stats`` takes it; no delay term). ``constraint``: how parameters
    map to gains (:func:`momobs_jax.tuning.parametrize.to_gains`); the step never checks
    feasibility (:func:`momobs_jax.tuning.feasible.accept` does, after it)."""
    if gradient not in ("reverse", "forward"):
        raise ValueError(f"gradient must be 'reverse' or 'forward', got {gradient!r}")

    def objective(p):
        return loss(to_gains(p, delta, constraint), batch, dt, weights, smoothing, discretization)

    @jax.jit
    def update(params, state):
        values, grads = _values_and_grads(params, batch, delta, dt, weights, smoothing,
                                          discretization, gradient, constraint, block)  # fmt: skip
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, values

    return objective, update


#: the optimiser of :func:`tune`: Adam (optax's defaults), its rate an argument of the step
_ADAM = optax.scale_by_adam()
_SETTINGS = ("dt", "weights", "smoothing", "discretization", "gradient", "constraint", "block")


@functools.partial(jax.jit, static_argnames=_SETTINGS)
def _adam_step(params, state, rate, batch, delta, *, dt, weights, smoothing, discretization,
               gradient, constraint, block="auto"):  # fmt: skip
    """One Adam step at learning ``rate``: compiled once per gain type, start count, batch
    shape and settings, whatever the ``delta``, the batch's values or the rate (every
    :func:`tune` call of a run: the main tune, the price levels)."""
    values, grads = _values_and_grads(params, batch, delta, dt, weights, smoothing,
                                      discretization, gradient, constraint, block)  # fmt: skip
    updates, state = _ADAM.update(grads, state, params)
    updates = jax.tree.map(lambda u: -rate * u, updates)
    return optax.apply_updates(params, updates), state, values


@functools.partial(jax.jit, static_argnames=("dt", "weights", "discretization", "constraint"))
def _exact_losses(params, batch, delta, *, dt, weights, discretization, constraint):
    """The exact observer's loss of every start (no smoothing), compiled as :func:`_adam_step`."""
    return jax.vmap(lambda p: loss(to_gains(p, delta, constraint), batch, dt, weights, None,
                                   discretization))(params)  # fmt: skip


def _rate(learning_rate: float, step: int, steps: int) -> float:
    """Adam's rate at ``step``: ``learning_rate`` decayed exponentially to 10 % over
    ``steps`` (optax's ``exponential_decay(learning_rate, steps, 0.1)``)."""
    return learning_rate * 0.1 ** (step / max(steps, 1))


#: on a GPU the starts are padded (with copies of the last) to a multiple of this, so that
#: every tune call of a run (4 or 5 starts, 1 at a time for a fallback) shares one compiled
#: step; the CPU pays per start, and keeps the count
GPU_START_MULTIPLE = 8


def _start_multiple() -> int:
    return GPU_START_MULTIPLE if jax.default_backend() == "gpu" else 1


@functools.partial(jax.jit, static_argnums=1)
def _pad(tree, size: int):
    """Leaves with a leading axis of starts, padded to ``size`` with copies of the last."""
    return jax.tree.map(
        lambda x: x if x.ndim == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], size - len(x), 0)]),
        tree,
    )


@functools.partial(jax.jit, static_argnums=1)
def _unpad(tree, size: int):
    return jax.tree.map(lambda x: x if x.ndim == 0 else x[:size], tree)


def tune(
    starts: list,
    batch: Batch,
    dt: float,
    delta,
    *,
    constraint: str = "certificate",
    weights: LossWeights = DEFAULT_WEIGHTS,
    steps: int = 300,
    learning_rate: float = 0.05,
    patience: int = 50,
    tol: float = 1e-4,
    smoothing: float = 1e-3,
    discretization: str = "explicit",
    eval_every: int = 10,
    progress: bool = True,
    checkpoint: str | Path | None = None,
    stop_after: int | None = None,
    start_names: list[str] | None = None,
    pole_region: PoleRegion | None = None,
) -> TuneResult | None:
    """Tune gains by gradient descent on the smoothed surrogate, from several starts at once.

    Args:
      starts: initial gain sets, all of one registered observer's type. Under
        ``constraint="certificate"`` (and ``"none"``) each must be feasible
        (:mod:`momobs_jax.tuning.feasible`: certified for ``delta`` and, for the explicit
        observer, Euler-stable; ``ValueError`` naming the start and joint otherwise); under
        ``"theorem1"`` infeasible ones are projected onto Theorem 1's set for ``delta``.
      batch: the scenarios x seeds (:class:`momobs_jax.tuning.loss.Batch`).
      dt: sample period (s).
      delta: Theorem 1's ``(d1, d2, d3, d4)``.
      constraint: ``"certificate"`` (default: every iterate certified by
        :func:`momobs_jax.certify` at ``delta`` and Euler-stable, steps shortened until they
        are), ``"theorem1"`` (the corrected Theorem 1, by parametrisation) or ``"none"``
        (Euler stability only).
      weights: loss weights.
      steps: the step budget; ``patience``: stop when the best loss has not improved by a
        relative ``tol`` for that many steps.
      learning_rate: Adam's initial rate on the log-gains, decayed exponentially to 10 %.
      smoothing: width of the smooth surrogate (N·s, docs/observers.md).
      discretization: ``"explicit"`` or ``"implicit"`` (the observer tuned and reported;
        the implicit one is continuous, so its surrogate is the exact observer).
      eval_every: every this many steps, the exact observer's loss of every start is
        computed and each start's best iterate on it is kept (the result is the best of
        those, never worse on the exact loss than the starts).
      progress: show a progress bar (on a terminal).
      checkpoint: a ``.npz`` file: the whole loop state is written there (atomically) at
        every exact evaluation, and a run that finds it (same starts, batch and settings)
        resumes from it, ending bit-identical to an uninterrupted run. A checkpoint that
        is unreadable or another run's is renamed ``*.bad`` (with a warning) and ignored.
      stop_after: return None after this many steps of this call (tests of resumption).
      start_names: the starts' names, for error messages.
      pole_region: a linear observer's poles stay in it (:class:`momobs_jax.observers.
        poles.PoleRegion`), every iterate, as the constraint (steps shortened until they
        are); each start must be inside it.
    """
    check_constraint(constraint)
    if not starts:
        raise ValueError("give at least one starting gain set")
    kinds = {type(g) for g in starts}
    if len(kinds) != 1:
        raise ValueError(
            f"all starts must be one gain type, got {sorted(k.__name__ for k in kinds)}"
        )
    names = start_names or [f"start {i}" for i in range(len(starts))]
    if pole_region is not None:
        pole_region = check_region(pole_region)
        if observer_spec(starts[0]).poles is None:
            raise ValueError(
                f"pole_region applies to linear observers (FO, FFO, MO2, ESO, DOB, KF, KFSS), "
                f"not {observer_spec(starts[0]).name}"
            )
    n = batch.inputs.tau.shape[-1]
    delta = Delta(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in Delta(*delta)))
    params0 = jax.tree.map(lambda *xs: jnp.stack(xs),
                           *[from_gains(g, delta, n, constraint) for g in starts])  # fmt: skip
    carried0 = start_certificates(params0, delta, dt, constraint, discretization, names,
                                  pole_region)  # fmt: skip

    # on a GPU, gradients by the kernel's forward sensitivities (every start in one kernel;
    # benchmarks/RESULTS.md: 32x the reverse-mode step at 64 starts x 64 seeds on an H100);
    # they need no delay term, and the CPU keeps reverse mode (faster there)
    gpu = jax.default_backend() == "gpu"
    dt_s, weights_s = static_settings(dt, weights)
    # one compiled step and exact loss for every call of a run: the settings are static, the
    # delta, the batch and the rate arguments ("certificate" and "none" share the log-gains)
    form = "theorem1" if constraint == "theorem1" else "none"
    size = -(-len(starts) // _start_multiple()) * _start_multiple()
    settings = dict(dt=dt_s, weights=weights_s, smoothing=float(smoothing),
                    discretization=discretization, constraint=form,
                    gradient="forward" if gpu and weights.delay == 0 else "reverse")  # fmt: skip

    def pad(tree):
        return _pad(tree, size) if size > len(starts) else tree

    def unpad(tree):
        return _unpad(tree, len(starts)) if size > len(starts) else tree

    def update(params, state, step):
        rate = np.float32(_rate(learning_rate, step, steps))
        return unpad(_adam_step(*pad((params, state)), rate, batch, delta, **settings))

    exact_settings = {k: settings[k] for k in ("dt", "weights", "discretization", "constraint")}

    def exact(params):
        return unpad(_exact_losses(pad(params), batch, delta, **exact_settings))

    as_gains = lambda p: to_gains(p, delta, constraint)  # noqa: E731

    t0 = time.perf_counter()
    params, state = params0, _ADAM.init(params0)
    # each start's best iterate judged on the *exact* observer, checked every `eval_every`
    # steps: the surrogate ranks gains well only where its smoothing is small against the
    # chattering, so the exact loss decides what is kept
    best_exact = np.asarray(exact(params0))
    start_losses = best_exact.copy()
    loop = _Loop(params, state, [], np.inf, 0, 0, best_exact, params0, False, carried0, carried0,
                 [])  # fmt: skip
    identity = _identity(params0, batch, dt, delta, weights, steps, learning_rate, patience, tol,
                         smoothing, eval_every, discretization, constraint,
                         *(() if pole_region is None else (tuple(pole_region),)))  # fmt: skip
    if checkpoint is not None:
        loop = _load_checkpoint(Path(checkpoint), identity, loop)
    (params, state, history, best, since, taken, best_exact, best_params, finished, carried,
     best_carried, accepted) = loop  # fmt: skip
    history, accepted = list(history), list(accepted)
    bar = tqdm(range(taken, steps), desc="tuning", disable=None if progress else True,
               leave=False)  # fmt: skip
    this_call = 0
    for step in [] if finished else bar:
        if stop_after is not None and this_call >= stop_after:
            bar.close()
            return None
        candidate, state, values = update(params, state, step)
        params, carried, alpha = accept(params, candidate, carried, delta, dt, constraint,
                                        discretization, region=pole_region)  # fmt: skip
        params = jax.tree.map(jnp.asarray, params)
        values = np.asarray(values)
        history.append(values)
        accepted.append(alpha.mean(axis=-1))
        taken += 1
        this_call += 1
        if (step + 1) % eval_every == 0 or step + 1 == steps:
            best_exact, best_params, best_carried = _keep_best(
                np.asarray(exact(params)), best_exact, params, best_params, carried, best_carried
            )
        current = float(np.min(values))
        bar.set_postfix(loss=f"{current:.4g}", exact=f"{np.min(best_exact):.4g}", refresh=False)
        if current < best * (1 - tol):
            best, since = current, 0
        else:
            since += 1
            if since >= patience:
                finished = True
        if checkpoint is not None and (finished or taken % eval_every == 0 or taken == steps):
            _save_checkpoint(Path(checkpoint), identity, _Loop(
                params, state, history, best, since, taken, best_exact, best_params,
                finished or taken == steps, carried, best_carried, accepted))  # fmt: skip
        if finished:
            break
    bar.close()
    best_exact, best_params, best_carried = _keep_best(  # the last iterate too
        np.asarray(exact(params)), best_exact, params, best_params, carried, best_carried
    )
    losses = np.stack(history) if history else np.zeros((0, len(starts)))
    k = int(np.argmin(best_exact))
    gains = as_gains(jax.tree.map(lambda x: x[k], best_params))
    certificate = None
    if uses_certificate(gains, constraint):
        # the kept iterate's certificate was found along the way; a full search gives the
        # best rate, and the carried one stands where the full search misses (it never
        # should: it finds the largest margin)
        certificate = certify(gains, delta)
        if not np.all(certificate.ok):
            certificate = verify_certificate(gains, delta, best_carried.P[k],
                                                best_carried.tau[k])  # fmt: skip
    return TuneResult(
        gains=gains,
        margins=None if observer_spec(gains).appendix is None else theorem1(gains, delta),
        delta=delta,
        loss_history=losses,
        best_start=k,
        loss_before=float(losses[0, k]) if len(losses) else float("nan"),
        loss_after=float(jitted_loss(gains, batch, dt, weights, smoothing, discretization)),
        metrics_before=evaluate(starts[0], batch, dt, weights, discretization),
        metrics_after=evaluate(gains, batch, dt, weights, discretization),
        start_losses=[float(x) for x in start_losses],
        steps=taken,
        wall_time=time.perf_counter() - t0,
        constraint=constraint,
        certificate=certificate,
        accepted=np.asarray(accepted).reshape(len(accepted), -1),
    )


def _keep_best(current, best_exact, params, best_params, carried, best_carried):
    """Each start's iterate with the lowest exact loss so far, with its certificate."""
    improved = current < best_exact
    kept = Carried(np.where(improved[:, None, None, None], carried.P, best_carried.P),
                   np.where(improved[:, None, None], carried.tau, best_carried.tau))  # fmt: skip
    return (np.where(improved, current, best_exact), _select(jnp.asarray(improved), params,
            best_params), kept)  # fmt: skip
