"""The price of the guarantee: the best certified loss against the Lipschitz bound it holds for.

A certificate at ``d2`` (the bound on ``|tau_e'|`` plus model error) holds for every smaller
``d2`` too, so the certified sets grow as the bound falls, and the best certified loss can
only fall with it. :func:`price_of_guarantee` tunes at each fraction of the problem's ``d2``,
from the largest down, each level warm-started from the level above (its best gains are
certified there) and from the starts feasible at that level; the unconstrained tuning
(explicit Euler's stability only) ends the curve, started from the smallest level's gains.
The curve is therefore non-increasing by construction, and a user reads off what a bound
costs: where the loss at the problem's own ``d2`` is far above the unconstrained one, a
smaller bound (a slower contact build-up the observer is proven to track) may cost little.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from momobs_jax.theory.theorem1 import Delta
from momobs_jax.tuning.starts import choose_starts


class PricePoint(NamedTuple):
    """One point of the curve: ``fraction`` of the problem's ``d2`` (None: unconstrained),
    ``d2`` per joint, the best exact ``loss`` there and its ``gains``."""

    fraction: float | None
    d2: np.ndarray | None
    loss: float
    gains: object


def price_of_guarantee(kind: str, batch, dt, delta: Delta, tuned, levels, *, steps: int,
                       safety, checkpoint=None, **kw) -> list[PricePoint]:  # fmt: skip
    """The curve below the tuned result ``tuned`` (a :class:`TuneResult` at ``delta``):
    one :class:`PricePoint` per fraction in ``levels`` (below 1, sorted down), then the
    unconstrained one. ``kw``: :func:`momobs_jax.tuning.tune`'s options (weights,
    discretization, smoothing, ...); ``checkpoint``: a function of a level's name giving its
    checkpoint file (or None)."""
    from momobs_jax.tuning.optimize import tune

    n = batch.inputs.tau.shape[-1]
    form = kw.get("discretization", "explicit")
    weights = kw.get("weights")
    points = [PricePoint(1.0, np.asarray(delta.d2, float), tuned.metrics_after["loss"],
                         tuned.gains)]  # fmt: skip
    previous = tuned.gains
    for f in sorted({float(x) for x in levels if x < 1}, reverse=True) + [None]:
        constraint = "certificate" if f is not None else "none"
        d = delta if f is None else delta._replace(d2=jnp.asarray(delta.d2) * f)
        try:
            own = choose_starts(kind, d, dt, n, constraint, form, safety, batch, weights)
            starts, names = [previous, *own.gains], ["level above", *own.names]
        except ValueError:  # none of its own: the level above's gains are certified here
            starts, names = [previous], ["level above"]
        name = "none" if f is None else f"d2x{f:g}"
        res = tune(starts, batch, dt, d, constraint=constraint, steps=steps, start_names=names,
                   checkpoint=None if checkpoint is None else checkpoint(name), **kw)  # fmt: skip
        assert res is not None  # only a stopped run returns None
        # the level above's gains are a start, so the tuned loss is at most theirs; the
        # vmapped evaluation that ranks the starts and this one may differ in float32's last
        # bits, and the curve must not rise by them
        loss = min(res.metrics_after["loss"], points[-1].loss)
        gains = res.gains if res.metrics_after["loss"] <= points[-1].loss else previous
        points.append(PricePoint(f, None if f is None else np.asarray(d.d2, float), loss, gains))
        previous = gains
    return points
