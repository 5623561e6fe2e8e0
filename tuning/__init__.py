"""Gradient-based gain tuning for momobs-jax, under Theorem 1.

Built on the library (``momobs_jax``), never imported by it. The pieces:

- :mod:`tuning.parametrize`: unconstrained parameters -> gains that satisfy Theorem 1 for a
  given ``delta`` by construction (so optimiser steps never leave the feasible set);
- :mod:`tuning.loss`: the loss over a batch of scenarios x noise seeds;
- :mod:`tuning.optimize`: the optax loop with multi-start, early stopping, progress bar;
- :mod:`tuning.problems`: batches for the point mass and arm7, built from a config;
- :mod:`tuning.cli`: ``momobs tune CONFIG.toml --out DIR``.
"""

from tuning.loss import Batch, LossWeights, evaluate, loss
from tuning.optimize import TuneResult, tune
from tuning.parametrize import FOParams, SOSMLParams, SOSMParams, from_gains, to_gains

__all__ = [
    "Batch",
    "FOParams",
    "LossWeights",
    "SOSMLParams",
    "SOSMParams",
    "TuneResult",
    "evaluate",
    "from_gains",
    "loss",
    "to_gains",
    "tune",
]
