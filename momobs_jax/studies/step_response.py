"""The paper's step response (Fig. 5): FO, SOSM and SOSML on the single joint.

The plant is the point mass of :func:`momobs_jax.point_mass` driven only by a step of
external force, integrated with explicit Euler at the observer's rate (docs/dynamics.md: the
momentum balance then closes exactly); the observer's inputs come from the robot's MJX
dynamics (``robot.observer_input``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from momobs_jax.metrics import convergence_time, peak_to_peak_after, rise_time
from momobs_jax.observers.estimate import Estimate
from momobs_jax.observers.gains import PAPER_GAINS, Gains
from momobs_jax.observers.rollout import observe
from momobs_jax.robots.bundled import point_mass


class StepMetrics(NamedTuple):
    """Per observer: rise time to 90 %, time to stay within 1 %, chattering after that (s, s, N)."""

    rise_time_90: float
    convergence_time_1pct: float
    chattering_peak_to_peak: float


class StepResponse(NamedTuple):
    t: jax.Array  # (T,) s
    tau_ext: jax.Array  # (T, 1) ground truth, N
    estimates: dict  # {(set, kind): Estimate}
    metrics: dict  # {(set, kind): StepMetrics}
    amplitude: float
    t_step: float
    mass: float


def step_metrics(estimate, t, amplitude: float, t_step: float, window: float = 0.5) -> StepMetrics:
    """The three step-response figures of one estimate ``(T,)``.

    The chattering is the peak-to-peak of the estimate in steady state: over the last
    ``window`` seconds, and only after convergence (``nan`` if it never converged).
    """
    t_conv = convergence_time(estimate, t, amplitude, t_step)
    start = jnp.maximum(t_step + t_conv, t[-1] - window)
    return StepMetrics(
        rise_time_90=float(rise_time(estimate, t, amplitude, t_step)),
        convergence_time_1pct=float(t_conv),
        chattering_peak_to_peak=float(peak_to_peak_after(estimate, t, start)),
    )


def step_response(
    mass: float = 1.0,
    amplitude: float = 20.0,
    t_step: float = 0.1,
    duration: float = 2.0,
    dt: float = 1e-3,
    gains: dict[tuple[int, str], Gains] | None = None,
) -> StepResponse:
    """Run the observers on a step of external force ``amplitude`` (N) at ``t_step`` (s).

    Args:
      mass: the point mass, kg.
      amplitude, t_step, duration, dt: the step and the sampling, N and s.
      gains: ``{(label, kind): gains}``; the paper's sets 1 and 2 by default.
    """
    if gains is None:
        gains = {(s, k): g for s, kinds in PAPER_GAINS.items() for k, g in kinds.items()}  # type: ignore[misc]
    robot = point_mass(mass, dt)
    n_samples = int(round(duration / dt))
    t = jnp.arange(n_samples) * dt
    tau_ext = jnp.where(t >= t_step - dt / 2, amplitude, 0.0)[:, None]
    # explicit Euler: qd_{k+1} = qd_k + dt tau_e,k / m, so p_{k+1} - p_k = dt tau_e,k exactly
    qd = jnp.concatenate([jnp.zeros((1, 1)), jnp.cumsum(tau_ext[:-1], axis=0) * dt / mass])
    q = jnp.cumsum(qd, axis=0) * dt
    inputs = robot.observer_input(q, qd, jnp.zeros_like(q))
    estimates: dict[tuple[int, str], Estimate] = {}
    metrics = {}
    for key, g in gains.items():
        est = observe(g, inputs, dt)
        estimates[key] = est
        metrics[key] = step_metrics(est.tau_ext[:, 0], t, amplitude, t_step)
    return StepResponse(t, tau_ext, estimates, metrics, amplitude, t_step, mass)
