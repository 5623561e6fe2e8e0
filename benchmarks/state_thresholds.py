"""State-dependent thresholds against constant ones at the same guaranteed false-alarm rate
(issue 31's target: held-out false-alarm rate <= alpha = 1e-3 per sample, and a detection
delay >= 30 % shorter than constant thresholds' on arm7's moving scenarios).

arm7 moving (two motions of momobs_jax.sim.motions: point-to-point moves with pauses to random
poses within 0.3 rad of the reference pose; every joint on a sinusoid), at the
paper's velocity noise (5e-8), with a model the plant does not match: joint friction the
observer does not know (viscous 0.3 N·m·s/rad, Coulomb 0.3 N·m of width 0.05 rad/s) and a 3 %
(s.d.) inertia error per link. The FO (K = 25). Per motion:

- contact-free runs (simulated by MuJoCo C, momobs_jax.sim.native.simulate_batch): the first
  ``--fit`` fit the thresholds' shape, the next ``--cal`` calibrate it by conformal risk
  control (``unit="run"``: E[a run's false-alarm fraction] <= alpha for exchangeable runs,
  which needs >= 999 runs at alpha = 1e-3), ``--held`` more measure the rate;
- ``--contacts`` runs with a 10 N, 50 ms push on the end body in a random direction at a
  random time: detection within 200 ms, the delay to the first alarm of any joint.

Rules: the state-dependent one (``|qd|``, ``|a|``, ``|tau|``), ``|qd|`` alone, and the
constant one, all calibrated the same way.

    python benchmarks/state_thresholds.py [--fit 1000] [--cal 1500] [--held 300]
                                          [--contacts 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header

from momobs_jax import detection
from momobs_jax.observers.gains import FirstOrderGains
from momobs_jax.observers.rollout import observe
from momobs_jax.robots.load import load_robot
from momobs_jax.robots.perturb import perturb_inertia
from momobs_jax.sim import profiles
from momobs_jax.sim.loop import Disturbance, Friction, Noise, Reference
from momobs_jax.sim.motions import move_pause, sinusoids
from momobs_jax.sim.native import simulate_batch
from momobs_jax.sim.scenarios import reference_pose

ALPHA = 1e-3
DURATION = 1.5
SETTLE = 0.2
RULES = {"state: qd, a, tau": ("qd", "qdd", "tau"), "qd only": ("qd",), "constant": ()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", type=int, default=1000)
    ap.add_argument("--cal", type=int, default=1500)
    ap.add_argument("--held", type=int, default=300)
    ap.add_argument("--contacts", type=int, default=200)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    robot = load_robot("arm7")
    dt, n, T = robot.dt, robot.nv, int(round(DURATION / robot.dt))
    model = perturb_inertia(robot, jax.random.PRNGKey(7), 0.03)
    friction = Friction(viscous=jnp.full(n, 0.3), coulomb=jnp.full(n, 0.3), v_c=0.05)
    q0 = reference_pose(robot)
    gains = FirstOrderGains(K=25.0)
    rng = np.random.default_rng(0)
    observe_runs = jax.jit(jax.vmap(lambda i: observe(gains, i, dt).tau_ext))

    def runs(motion, B, seed, wrench=None):
        q, v = motion(rng, q0, B, T, dt)
        ref = Reference(jnp.asarray(q), jnp.asarray(v))
        w = np.zeros((T, 6)) if wrench is None else wrench
        dist = Disturbance(jnp.zeros(w.shape[:-1] + (n,)), jnp.asarray(w))
        keys = jax.random.split(jax.random.PRNGKey(seed), B)
        traj, inp = simulate_batch(robot, ref, dist, keys, noise=Noise(velocity_power=5e-8),
                                   observer=model, friction=friction)  # fmt: skip
        inp = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), inp)
        return (np.asarray(observe_runs(inp)), np.asarray(traj.qd_mes, np.float32),
                np.asarray(inp.tau))  # fmt: skip

    rows = [header("float32", " ".join(["python", *sys.argv])), ""]
    rows += [f"alpha = {ALPHA:g} per sample; {args.fit} fit + {args.cal} calibration runs "
             f"(unit='run'), {args.held} held-out runs, {args.contacts} pushes; "
             f"{DURATION} s each, the first {SETTLE} s left out", ""]  # fmt: skip
    rows += ["| motion | rule | held-out rate | calibration rate | detected | median delay (ms) "
             "| mean delay of detected (ms) |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    t_all = time.perf_counter()
    t = np.arange(T) * dt
    for name, motion in (("move-pause", move_pause), ("sinusoids", sinusoids)):
        t0 = time.perf_counter()
        e, qd, tau = runs(motion, args.fit + args.cal, 1)
        eh, qh, th = runs(motion, args.held, 2)
        onsets = rng.uniform(0.3, DURATION - 0.2, args.contacts)
        dirs = rng.normal(size=(args.contacts, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        push = np.stack([np.asarray(profiles.padded_impact(t, t1, 0.05, 10.0)) for t1 in onsets])
        w = np.zeros((args.contacts, T, 6))
        w[:, :, :3] = push[:, :, None] * dirs[:, None, :]
        ec, qc, tc = runs(motion, args.contacts, 3, w)
        print(f"{name}: simulated in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        mask = np.broadcast_to(t >= SETTLE, e.shape[:2])
        base_delay = None
        for label, used in RULES.items():
            cal = detection.calibrate(e, qd, dt, tau=tau, mask=mask, alpha=ALPHA, unit="run",
                                      features_used=used,
                                      fit_fraction=args.fit / (args.fit + args.cal))  # fmt: skip
            held = detection.false_alarm_rate(cal.rule, eh, qh, dt, mask[: args.held], th)
            alarm = np.asarray(
                jax.vmap(lambda x, v, u, r=cal.rule: detection.alarms(r, x, v, dt, u))(ec, qc, tc)
            ).any(-1)
            k0 = np.round(onsets / dt).astype(int)
            window = np.arange(200)
            hits = alarm[np.arange(args.contacts)[:, None], k0[:, None] + window]
            first = np.where(hits.any(1), hits.argmax(1) * dt, np.inf)
            median = float(np.median(first)) * 1e3
            mean = float(np.mean(first[np.isfinite(first)])) * 1e3
            if label == "constant":
                base_delay = median
            rows.append(f"| {name} | {label} | {held:.2e} | {cal.calibration_rate:.2e} | "
                        f"{np.isfinite(first).mean():.1%} | {median:.1f} | {mean:.1f} |")  # fmt: skip
            if label.startswith("state"):
                state_delay = median
        gain = 1 - state_delay / base_delay
        rows.append(f"| {name} | state vs constant | | | | {gain:+.0%} shorter | |")
    rows += ["", f"guarantee: {cal.guarantee}", f"total {time.perf_counter() - t_all:.0f} s"]
    emit("\n".join(rows), args.out)


if __name__ == "__main__":
    main()
