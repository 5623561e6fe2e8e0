"""Which observer and thresholds keep false alarms below alpha when the model is this wrong?
A Monte Carlo over inertia, friction and payload errors (docs/detection.md, "Model error").

For each model error (:class:`ModelError`: the observer's inertia off by a relative s.d.,
joint friction and a payload the model lacks), contact-free moving runs of the robot are
simulated on MuJoCo C (``momobs_jax.sim.native.simulate_batch``) with the observer's inputs
computed on the wrong model; every gain set observes them. Three kinds of thresholds, each
calibrated for ``alpha`` (``momobs_jax.detection.calibrate``) and then counted on held-out
runs of that error:

- ``"exact model"``: constant thresholds calibrated on the exact model's runs (a user who
  calibrates in simulation and deploys on the real robot);
- ``"constant"`` and ``"state"``: calibrated on the erroneous robot's own contact-free runs
  (a user who records the robot moving freely), constant, or state-dependent (``|qd|``,
  ``|a|``, ``|tau|``).

The answer is the table of held-out false-alarm rates, and whether each is within ``alpha``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.detection import calibrate, false_alarm_rate
from momobs_jax.detection.conformal import UNITS

THRESHOLDS = ("exact model", "constant", "state")


class ModelError(NamedTuple):
    """A model error: the observer's link inertias off by ``inertia`` (relative s.d., one
    draw), plant joint friction the model lacks (``viscous`` N·m·s/rad, ``coulomb`` N·m of
    smoothing width ``v_c`` rad/s), and a point ``payload`` (kg, ``payload_com`` m in the end
    body's frame) on the end body that the model lacks."""

    inertia: float = 0.0
    viscous: float = 0.0
    coulomb: float = 0.0
    v_c: float = 0.05
    payload: float = 0.0
    payload_com: tuple = (0.0, 0.0, 0.05)


class ModelErrorRow(NamedTuple):
    error: str
    observer: str
    thresholds: str
    rate: float  # held-out false-alarm rate per sample
    ok: bool  # rate <= alpha


class ModelErrorStudy(NamedTuple):
    rows: list
    alpha: float
    unit: str
    guarantee: str

    def table(self) -> str:
        out = [f"alpha = {self.alpha:g} per sample ({self.unit}s; {self.guarantee})", "",
               "| model error | observer | thresholds | held-out rate | <= alpha |",
               "|---|---|---|---|---|"]  # fmt: skip
        out += [f"| {r.error} | {r.observer} | {r.thresholds} | {r.rate:.2e} | "
                f"{'yes' if r.ok else 'NO'} |" for r in self.rows]  # fmt: skip
        return "\n".join(out)


def _check(errors, gains, alpha, unit, runs, held):
    if not errors or not all(isinstance(e, ModelError) for e in errors.values()):
        raise ValueError("errors must be a non-empty {name: ModelError} mapping")
    if not gains:
        raise ValueError("gains must be a non-empty {name: gain set} mapping")
    if not (isinstance(alpha, float) and 0 < alpha < 1):
        raise ValueError(f"alpha must be a false-alarm rate in (0, 1), got {alpha!r}")
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    for name, value in (("runs", runs), ("held", held)):
        if not (isinstance(value, int) and value >= 2):
            raise ValueError(f"{name} must be an integer >= 2, got {value!r}")
    for name, e in errors.items():
        if not (0 <= e.inertia < 0.5 and e.viscous >= 0 and e.coulomb >= 0 and e.v_c > 0
                and e.payload >= 0):  # fmt: skip
            raise ValueError(f"errors[{name!r}] is out of range: {e}")


def model_error_study(
    robot,
    gains: dict,
    errors: dict,
    *,
    alpha: float = 1e-3,
    unit: str = "run",
    runs: int = 1200,
    held: int = 200,
    duration: float = 1.5,
    settle: float = 0.2,
    velocity_noise: float = 5e-8,
    motion: str = "move_pause",
    seed: int = 0,
    threads: int | None = None,
) -> ModelErrorStudy:
    """Held-out false-alarm rates of every gain set and kind of thresholds under every model
    error (module doc).

    Args:
      robot: the nominal robot (a ``Robot``).
      gains: ``{name: gain set}`` (any registered observer's).
      errors: ``{name: ModelError}``; an exact model is always run too (``"exact model"``
        thresholds come from it).
      alpha, unit: the target rate and the calibration's unit (``momobs_jax.detection``).
      runs: contact-free runs per error for calibration (half fit the state rule's shape);
        ``unit="run"`` needs ``runs / 2 >= 1 / alpha - 1``.
      held: held-out runs per error.
      duration, settle: each run's length and the samples left out at its start (s).
      velocity_noise: the velocity noise power, (rad/s)^2 per sample.
      motion: ``"move_pause"`` or ``"sinusoids"`` (``momobs_jax.sim.motions``).
      seed: everything random (motions, noise, the inertia draw).
    """
    from momobs_jax.logs.payload import with_payload
    from momobs_jax.observers.rollout import observe
    from momobs_jax.robots.perturb import perturb_inertia
    from momobs_jax.sim.loop import Disturbance, Friction, Noise, Reference
    from momobs_jax.sim.motions import MOTIONS
    from momobs_jax.sim.native import simulate_batch
    from momobs_jax.sim.scenarios import reference_pose

    _check(errors, gains, alpha, unit, runs, held)
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {sorted(MOTIONS)}, got {motion!r}")
    dt, n = robot.dt, robot.nv
    T = int(round(duration / dt))
    mask = np.arange(T) * dt >= settle
    rng = np.random.default_rng(seed)
    q0 = reference_pose(robot)
    observers = {
        name: jax.jit(jax.vmap(lambda i, g=g: observe(g, i, dt).tau_ext))
        for name, g in gains.items()
    }

    def simulate(err: ModelError, count: int, key, model_key):
        ref = MOTIONS[motion](rng, q0, count, T, dt)
        plant = robot
        if err.payload > 0:
            plant = with_payload(robot, err.payload, np.asarray(err.payload_com))
        model = robot
        if err.inertia > 0:
            model = perturb_inertia(robot, model_key, err.inertia)  # one robot per error
        friction = Friction(viscous=jnp.full(n, err.viscous), coulomb=jnp.full(n, err.coulomb),
                            v_c=err.v_c)  # fmt: skip
        traj, inputs = simulate_batch(
            plant, Reference(jnp.asarray(ref.q), jnp.asarray(ref.qd)),
            Disturbance(jnp.zeros((T, n)), jnp.zeros((T, 6))),
            jax.random.split(key, count), noise=Noise(velocity_power=velocity_noise),
            friction=friction, observer=model, threads=threads,
        )  # fmt: skip
        assert inputs is not None
        inputs = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), inputs)
        est = {name: np.asarray(fn(inputs)) for name, fn in observers.items()}
        return est, np.asarray(traj.qd_mes, np.float32), np.asarray(inputs.tau)

    key = jax.random.PRNGKey(seed)
    exact = simulate(ModelError(), runs, jax.random.fold_in(key, 0), None)
    cal_exact = {}
    for name in gains:
        cal_exact[name] = calibrate(exact[0][name], exact[1], dt, mask=mask, alpha=alpha,
                                    unit=unit, features_used=())  # fmt: skip
    rows, guarantee = [], ""
    cases = {"exact": ModelError(), **errors}
    for i, (err_name, err) in enumerate(cases.items()):
        k, model_key = jax.random.fold_in(key, 3 * i + 1), jax.random.fold_in(key, 3 * i + 3)
        cal_runs = exact if err_name == "exact" else simulate(err, runs, k, model_key)
        est_h, qd_h, tau_h = simulate(err, held, jax.random.fold_in(key, 3 * i + 2), model_key)
        hmask = np.broadcast_to(mask, qd_h.shape[:2])
        for name in gains:
            est, qd, tau = cal_runs[0][name], cal_runs[1], cal_runs[2]
            rules = {
                "exact model": cal_exact[name],
                # the exact model's own constant rule is the one calibrated above
                "constant": cal_exact[name]
                if err_name == "exact"
                else calibrate(
                    est, qd, dt, tau=tau, mask=mask, alpha=alpha, unit=unit, features_used=()
                ),  # fmt: skip
                "state": calibrate(est, qd, dt, tau=tau, mask=mask, alpha=alpha, unit=unit),
            }
            for label, cal in rules.items():
                rate = false_alarm_rate(cal.rule, est_h[name], qd_h, dt, hmask, tau_h)
                rows.append(ModelErrorRow(err_name, name, label, rate, rate <= alpha))
                guarantee = cal.guarantee
    return ModelErrorStudy(rows, alpha, unit, guarantee)
