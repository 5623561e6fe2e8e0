"""Gradient-based gain tuning for momobs-jax, under Theorem 1.

Built on the library, never imported by its core (only by the command line, ``momobs tune``:
:mod:`momobs_jax.apps.tune`). Its configs and recipes live in the repository's top-level
``tuning/`` folder. The pieces:

- :mod:`momobs_jax.tuning.parametrize`: unconstrained parameters -> gains that satisfy Theorem 1
  for a given ``delta`` by construction (so optimiser steps never leave the feasible set);
- :mod:`momobs_jax.tuning.loss`: the loss over a batch of scenarios x noise seeds;
- :mod:`momobs_jax.tuning.optimize`: the optax loop with multi-start, early stopping, progress bar;
- :mod:`momobs_jax.tuning.problems`: batches for the point mass and arm7, built from a config;
- :mod:`momobs_jax.tuning.log_problem`: a batch from a robot's log, synthetic contacts injected;
- :mod:`momobs_jax.tuning.run`: a run from a checked config, its summary written to gains.json;
- :mod:`momobs_jax.tuning.storage`: the run's folder (``tune.json``: its identity, resume).
"""

from momobs_jax.tuning.loss import Batch, LossWeights, evaluate, loss
from momobs_jax.tuning.optimize import TuneResult, tune
from momobs_jax.tuning.parametrize import FOParams, SOSMLParams, SOSMParams, from_gains, to_gains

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
