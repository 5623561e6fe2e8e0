"""Random reference motions for Monte Carlo runs: point-to-point moves with pauses, and
sinusoids, one draw per run (numpy, vectorised over runs and samples).

A moving robot is where model error shows: friction the model lacks acts only while a joint
turns, inertia errors only while it accelerates. ``move_pause`` alternates quintic moves to
random offsets of the reference pose with pauses, as a pick-and-place cell does;
``sinusoids`` keeps every joint moving.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from momobs_jax.sim.loop import Reference


def _quintic(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def move_pause(rng: np.random.Generator, q0, runs: int, n_samples: int, dt: float, *,
               reach: float = 0.3, move=(0.3, 0.6), pause=(0.2, 0.5), rest=(0.1, 0.4)):  # fmt: skip
    """``(runs, T, n)`` references (JAX arrays in the default float type): rest ``rest`` s
    at ``q0``, then moves (quintic, ``move`` s) to random offsets within ``reach`` rad of
    ``q0``, each followed by a pause of ``pause`` s (uniform draws)."""
    q0 = np.asarray(q0, np.float64)
    n, T = q0.shape[0], n_samples
    horizon = T * dt
    k = int(np.ceil(horizon / (move[0] + pause[0]))) + 1  # segments that can fit
    durations = rng.uniform(move[0], move[1], (runs, k))
    gaps = rng.uniform(pause[0], pause[1], (runs, k))
    starts = rng.uniform(rest[0], rest[1], (runs, 1)) + np.concatenate(
        [np.zeros((runs, 1)), np.cumsum(durations + gaps, axis=1)[:, :-1]], axis=1
    )
    targets = np.concatenate([np.zeros((runs, 1, n)), rng.uniform(-reach, reach, (runs, k, n))], 1)
    t = np.arange(T) * dt
    seg = np.clip(np.sum(t[None, :, None] >= starts[:, None, :], axis=2) - 1, 0, k - 1)  # (R, T)
    begun = t[None, :] >= starts[:, :1]
    r = np.arange(runs)[:, None]
    s = np.clip((t[None, :] - starts[r, seg]) / durations[r, seg], 0.0, 1.0) * begun
    shape, dshape = _quintic(s)
    frm, to = targets[r, seg], targets[r, seg + 1]  # segment seg moves targets[seg] -> [seg+1]
    q = q0 + frm + shape[..., None] * (to - frm)
    qd = (dshape * begun * (s < 1) / durations[r, seg])[..., None] * (to - frm)
    return Reference(jnp.asarray(q), jnp.asarray(qd))


def sinusoids(rng: np.random.Generator, q0, runs: int, n_samples: int, dt: float, *,
              amplitude=(0.05, 0.3), frequency=(0.3, 1.0)):  # fmt: skip
    """``(runs, T, n)`` references ``q0 + A (1 - cos(2 pi f t))`` per joint, ``A`` and ``f``
    uniform in ``amplitude`` (rad) and ``frequency`` (Hz): every joint always moving."""
    q0 = np.asarray(q0, np.float64)
    t = np.arange(n_samples)[None, :, None] * dt
    shape = (runs, 1, q0.shape[0])
    amp = rng.uniform(amplitude[0], amplitude[1], shape)
    w = 2 * np.pi * rng.uniform(frequency[0], frequency[1], shape)
    return Reference(
        jnp.asarray(q0 + amp * (1 - np.cos(w * t))), jnp.asarray(amp * w * np.sin(w * t))
    )


#: name -> ``f(rng, q0, runs, n_samples, dt, **options) -> Reference``
MOTIONS: dict[str, Callable[..., Reference]] = {"move_pause": move_pause, "sinusoids": sinusoids}
