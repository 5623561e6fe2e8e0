"""Explicit Euler's stability, where the theory's users look for it: the observers own it
(:mod:`momobs_jax.observers.stability`, each observer's map beside its step)."""

from momobs_jax.observers.stability import (
    DiscreteStability,
    DiscretizationWarning,
    discrete_stability,
    warn_unstable,
)

__all__ = ["DiscreteStability", "DiscretizationWarning", "discrete_stability", "warn_unstable"]
