"""Issue 31's identification targets on simulated arm7 logs (docs/logs.md, "Payload").

Two logs, simulated on MuJoCo C (arm7, explicit Euler at 1 kHz, the paper's velocity noise
5e-8 (rad/s)², torque noise 0.01 N·m, every joint swinging), each with the issue's friction:
viscous + Coulomb with a smoothed sign of width 0.2 rad/s that the default flow does not know,
and constant torque offsets:

- **friction**: arm7 alone. Targets: friction parameters within 10 %, and a contact-free
  error <= 0.3 N·m on every joint (the first-order observer, K = 25/s, on the log compensated
  with the identified model, its largest ``|tau_hat|`` on the held-out part after 0.2 s).
- **payload**: arm7 with a payload on link7 that the observer's model lacks (1.5 kg, centre
  of mass 5 cm from the flange, a box's inertia). Targets: mass within 5 %, centre of mass
  within 1 cm (the issue's, from 10 s of motion), the same friction and error targets.

The fit uses the first ``--fit`` seconds; the error is measured on the rest (held out).

The table gives, per flow, the worst over ``--seeds`` noise seeds (and log motions: each
seed also shifts the joints' phases); the payload's errors over its standard errors are listed
per seed (|z| <= ~3 when the standard errors hold).

    python benchmarks/identify.py [--seconds 10] [--fit 7] [--seeds 3]
"""

from __future__ import annotations

import argparse
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

FRICTION = dict(
    viscous=np.array([0.8, 0.8, 0.5, 0.5, 0.3, 0.3, 0.2]),
    coulomb=np.array([1.5, 1.5, 1.0, 1.0, 0.5, 0.4, 0.3]),
    offset=np.array([0.3, -0.2, 0.1, 0.25, -0.15, 0.1, 0.05]),
)
WIDTH = 0.2  # rad/s, the issue's
MASS, COM = 1.5, np.array([0.03, -0.02, 0.035])  # |com| = 5.0 cm
INERTIA = np.diag([4e-3, 3e-3, 2e-3])
K_FO = 25.0
SETTLE = 0.2


def simulate(arm, plant, seconds: float, seed: int):
    import momobs_jax as mo
    from momobs_jax import logs

    T = int(round(seconds / arm.dt))
    true = logs.FrictionModel(**FRICTION, stribeck=np.zeros(7), v_c=WIDTH)
    friction, offset = logs.to_simulation(true, T)
    q0 = jnp.asarray(arm.mj_model.key_qpos[0])
    rng = np.random.default_rng(seed)
    q0 = q0 + jnp.asarray(rng.uniform(-0.2, 0.2, 7))
    ref = mo.sinusoid_reference(q0, 0.4, jnp.asarray(rng.permutation(np.linspace(0.3, 0.8, 7))),
                                T, arm.dt)  # fmt: skip
    run = mo.simulate(
        plant, ref, mo.Disturbance(offset, jnp.zeros((T, 6))), jax.random.PRNGKey(seed),
        noise=mo.Noise(velocity_power=5e-8, torque_std=0.01), friction=friction,
        simulator="mujoco",
    )  # fmt: skip
    run = jax.tree_util.tree_map(np.asarray, run)
    return logs.make_log(run.t, run.q_mes, run.qd_mes, run.tau_mes, None, arm.joint_names, "sim")


def contact_free_error(arm, log, model, payload, held) -> np.ndarray:
    """Per joint, the FO's largest |tau_hat| on the held-out samples after settling."""
    import momobs_jax as mo
    from momobs_jax import logs

    clean = logs.compensate(log, model, payload=payload, robot=arm if payload else None)
    est = mo.observe(mo.FirstOrderGains(K=jnp.full(7, K_FO)), logs.observer_inputs(clean, arm),
                     arm.dt)  # fmt: skip
    tau = np.asarray(est.tau_ext)
    t = log.t - log.t[0]
    keep = held & (t >= t[held][0] + SETTLE)
    return np.max(np.abs(tau[keep]), axis=0)


def friction_errors(model) -> tuple[float, float]:
    rel = lambda k: float(np.max(np.abs(getattr(model, k) / FRICTION[k] - 1)))  # noqa: E731
    return rel("viscous"), rel("coulomb")


def one_seed(arm, plant, args, seed: int) -> list[dict]:
    """Both logs of one seed, every flow: one row each."""
    from momobs_jax import logs

    rows = []
    for name, p in (("friction", arm), ("payload", plant)):
        t0 = time.perf_counter()
        log = simulate(arm, p, args.seconds, seed)
        sim_s = time.perf_counter() - t0
        t = log.t - log.t[0]
        fit_mask, held = t < args.fit, t >= args.fit
        flows = [("identify_friction (defaults: v_c = 0.01)", {}),
                 ('identify_friction (v_c = "identify")', {"v_c": "identify"})]  # fmt: skip
        if name == "payload":
            flows = [
                ("identify_payload (v_c = 0.01 fixed)", {"v_c": 1e-2}),
                ("identify_payload (point mass: inertia=False)", {"inertia": False}),
                ('identify_payload (defaults: v_c = "identify", inertia)', {}),
            ]  # fmt: skip
        for label, kw in flows:
            t0 = time.perf_counter()
            if name == "payload":
                pf = logs.identify_payload(log, arm, mask=fit_mask, **kw)
                assert pf.friction is not None
                model, payload = pf.friction.model, pf.payload
            else:
                model = logs.identify_friction(log, arm, mask=fit_mask, **kw).model
                payload = None
            fit_s = time.perf_counter() - t0
            err = contact_free_error(arm, log, model, payload, held)
            ev, ec = friction_errors(model)
            row = {"log": name, "flow": label, "viscous": ev, "coulomb": ec,
                   "offset": float(np.max(np.abs(model.offset - FRICTION["offset"]))),
                   "error": float(err.max()), "fit_s": fit_s, "sim_s": sim_s}  # fmt: skip
            if payload is not None:
                row["mass"] = abs(payload.mass / MASS - 1)
                row["com"] = float(np.linalg.norm(payload.com - COM))
                z = np.r_[
                    (payload.mass - MASS) / pf.stderr.mass, (payload.com - COM) / pf.stderr.com
                ]
                row["z"], row["seed"] = z.tolist(), seed
            rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fit", type=float, default=7.0, help="seconds used for identification")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    import momobs_jax as mo
    from momobs_jax import logs

    warnings.simplefilter("ignore", logs.LogWarning)
    arm = mo.load_robot("arm7")
    plant = logs.with_payload(arm, MASS, COM, INERTIA)
    rows = []
    for seed in range(args.seeds):
        rows += one_seed(arm, plant, args, seed)
    print(f"# {args.seconds:g} s logs at 1 kHz, fit on the first {args.fit:g} s, error on the "
          f"rest; worst of {args.seeds} seeds; FO K = {K_FO:g}/s")  # fmt: skip
    print("| log | flow | viscous err | Coulomb err | offset err [N·m] | mass err | com err "
          "[mm] | max contact-free error [N·m] | targets met | fit [s] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for flow in dict.fromkeys((r["log"], r["flow"]) for r in rows):
        group = [r for r in rows if (r["log"], r["flow"]) == flow]
        worst = {k: max(r[k] for r in group) for k in group[0]
                 if k not in ("log", "flow", "z", "seed")}  # fmt: skip
        ok = worst["viscous"] <= 0.1 and worst["coulomb"] <= 0.1 and worst["error"] <= 0.3
        if "mass" in worst:
            ok = ok and worst["mass"] <= 0.05 and worst["com"] <= 0.01
        mass = f"{100 * worst['mass']:.2f} %" if "mass" in worst else "-"
        com = f"{1e3 * worst['com']:.2f}" if "com" in worst else "-"
        print(
            f"| {flow[0]} | {flow[1]} | {100 * worst['viscous']:.1f} % | "
            f"{100 * worst['coulomb']:.1f} % | {worst['offset']:.3f} | {mass} | {com} | "
            f"{worst['error']:.3f} | {'yes' if ok else 'no'} | {worst['fit_s']:.2f} |"
        )
    print()
    print("payload errors over their standard errors (mass; com x, y, z), per seed:")
    for r in rows:
        if "z" in r:
            print(f"  seed {r['seed']}, {r['flow']}: " + ", ".join(f"{z:+.2f}" for z in r["z"]))


if __name__ == "__main__":
    main()
