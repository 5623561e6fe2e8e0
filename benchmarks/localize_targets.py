"""Issue 32's accuracy targets: isolation, contact point and force, single samples and the
particle filter, per link, on arm7 (pushes on links 3-7) or Menagerie's UR5e.

Each contact (10-30 N, inside a 0.3 friction cone, held >= 0.2 s, fixed on the link) acts on
a closed-loop run (MuJoCo C, ``contact.truth.simulate_contacts``) that follows a sinusoid
about a random pose, measured with the paper's velocity noise (power 5e-8); the torques come
from a first-order observer (K = 100 /s) on those measurements (``--source observer``), or
from the true external torque plus white noise of the observer's own noise floor, measured
before the contact (``--source floor``). Single samples: :func:`momobs_jax.localize` at every
5th sample from 50 to 200 ms after onset; the filter: :func:`momobs_jax.contact.filter.track`
from onset over 200 ms, scored on 100-200 ms, lock-on within 5 cm.

    python benchmarks/localize_targets.py [--robot arm7|ur5e] [--contacts 64]
        [--motion slow|fast] [--source observer|floor] [--spacing 0.005] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import emit, header

import momobs_jax as mo
from momobs_jax.contact._kinematics import chain
from momobs_jax.contact.filter import FilterParams, track
from momobs_jax.contact.localize import body_names
from momobs_jax.contact.metrics import Estimate, contact_metrics, metrics_by_link
from momobs_jax.contact.scenarios import ARM7_PUSHED, random_contacts
from momobs_jax.contact.truth import simulate_contacts

UR5E = Path(__file__).parents[1] / "tests/data/menagerie/universal_robots_ur5e/ur5e.xml"
UR5E_PUSHED = ("upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
MOTION = {"slow": (0.5, 0.25), "fast": (1.0, 0.3)}  # Hz, rad: the sinusoid's freq, amplitude


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm7", choices=["arm7", "ur5e"])
    ap.add_argument("--contacts", type=int, default=64)
    ap.add_argument("--motion", default="slow", choices=list(MOTION))
    ap.add_argument("--source", default="observer", choices=["observer", "floor"])
    ap.add_argument("--spacing", type=float, default=0.005)
    ap.add_argument("--particles", type=int, default=256)
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--memory", type=float, default=200.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.robot == "arm7":
        robot, pushed = mo.load_robot("arm7"), ARM7_PUSHED
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its visual meshes are not shipped
            robot = mo.load_robot(str(UR5E))
        pushed = UR5E_PUSHED
    # the plant without its own contacts (a random pose may touch itself: a second contact)
    robot = mo.with_options(robot, contacts=False)
    N, dt, n = args.contacts, robot.dt, robot.nv
    W = int(round(0.2 / dt))  # the window scored: 200 ms from onset
    T = int(round(0.8 / dt))
    key = jax.random.PRNGKey(args.seed)
    c = random_contacts(robot, key, N, bodies=pushed, duration=(0.25, 0.4), onset=(0.3, 0.4))
    rng = np.random.default_rng(args.seed)
    freq, amp = MOTION[args.motion]
    q0 = robot.mj_model.key_qpos[0] if robot.mj_model.nkey else np.zeros(n)
    lo, hi = robot.mj_model.jnt_range[robot.mj_model.dof_jntid].T
    limited = robot.mj_model.jnt_limited[robot.mj_model.dof_jntid].astype(bool)
    margin = 2 * amp + 0.1  # the sinusoid swings q0 + [0, 2 amp]
    q0 = q0 + rng.normal(0, 0.3, (N, n))
    q0 = np.where(limited, np.clip(q0, lo + margin, np.maximum(hi - margin, lo + margin)), q0)
    refs = jax.vmap(lambda a, b: mo.sinusoid_reference(a, b, freq, T, dt))(
        jnp.asarray(q0), jnp.asarray(rng.uniform(-amp, amp, (N, n))))  # fmt: skip
    t0 = time.perf_counter()
    runs = simulate_contacts(robot, c, refs, jax.random.fold_in(key, 1), noise=mo.PAPER_NOISE)
    t_sim = time.perf_counter() - t0
    gains = mo.FirstOrderGains(K=100.0)
    inputs = jax.tree.map(jnp.asarray, runs.inputs)
    est = jax.vmap(mo.observe, in_axes=(None, 0, None))(gains, inputs, dt)
    tau_hat = np.asarray(est.tau_ext)
    truth_tau = np.asarray(runs.trajectory.tau_ext)
    on = np.asarray(runs.truth.active)
    k0 = on.argmax(axis=1)
    floor = float(np.std(tau_hat[:, 100 : int(0.3 / dt)] - truth_tau[:, 100 : int(0.3 / dt)]))
    if args.source == "floor":
        tau_hat = truth_tau + rng.normal(0, floor, truth_tau.shape)
    idx = k0[:, None] + np.arange(W)[None]

    def window(a):
        a = np.asarray(a)
        return np.take_along_axis(a, idx[..., None] if a.ndim == 3 else idx, axis=1)

    qw, tw = window(runs.trajectory.q_mes), window(tau_hat)
    px, pf = window(runs.truth.point), window(runs.truth.force)
    lag = np.median(np.linalg.norm(tw - window(truth_tau), axis=2)[:, W // 4:]
                    / np.linalg.norm(window(truth_tau), axis=2)[:, W // 4:])  # fmt: skip
    body = np.asarray(c.body)
    cand = mo.contact_candidates(robot, args.spacing)
    single = np.arange(int(0.05 / dt), W, 5)
    t0 = time.perf_counter()
    loc = mo.localize(robot, qw[:, single].reshape(-1, n), tw[:, single].reshape(-1, n),
                      candidates=cand)  # fmt: skip
    t_loc = time.perf_counter() - t0
    shape = (N, len(single))
    loc_est = Estimate(*(np.asarray(a).reshape(shape + np.shape(a)[1:])
                         for a in (loc.body, loc.point, loc.force)))  # fmt: skip
    t0 = time.perf_counter()
    tr = track(robot, qw, tw, FilterParams(sigma=args.sigma, memory=args.memory),
               candidates=cand, particles=args.particles, key=jax.random.fold_in(key, 2))  # fmt: skip
    t_filt = time.perf_counter() - t0
    late = slice(W // 2, W)
    s_by = metrics_by_link(loc_est, body, px[:, single], pf[:, single])
    tr_est = Estimate(tr.body, tr.point, tr.force)
    f_by = metrics_by_link(Estimate(*(a[:, late] for a in tr_est)), body, px[:, late],
                           pf[:, late])  # fmt: skip
    lock = contact_metrics(tr, body, px, pf, dt=dt, tolerance=0.05).lock_on
    joints = chain(robot).mask.sum(axis=1)
    cmd = "python benchmarks/localize_targets.py " + " ".join(sys.argv[1:])
    lines = [header(str(jnp.result_type(float)), cmd.strip()), "",
             f"{robot.name}, {N} contacts, motion {args.motion} ({freq} Hz, +-{amp} rad), "
             f"source {args.source}: observer noise floor {floor:.3g} N m, its median relative "
             f"error in contact (50-200 ms) {100 * lag:.1f} %; {len(cand.body)} candidates "
             f"({args.spacing:g} m); filter {args.particles} particles, sigma {args.sigma:g}, "
             f"memory {args.memory:g} samples; fixed-point mismatch "
             f"{runs.mismatch.max():.1e} N m; sim {t_sim:.0f} s, localize {t_loc:.0f} s "
             f"({1e3 * t_loc / np.prod(shape):.2f} ms/sample), filter {t_filt:.0f} s", "",
             "| link | joints | contacts | single: isolation | point median / p90 [cm] | "
             "force median | filter: isolation | point median / p90 [cm] | force median | "
             "lock-on median [ms] (locked) |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for b in sorted(s_by):
        s, f = s_by[b], f_by[b]
        lk = lock[body == b]
        ok = np.isfinite(lk)
        lk_s = f"{1e3 * np.median(lk[ok]):.0f} ({ok.sum()}/{ok.size})" if ok.any() else \
            f"- (0/{ok.size})"  # fmt: skip
        name = body_names(robot, [b])[0]
        lines.append(
            f"| {name} | {joints[b]} | {int((body == b).sum())} | {s.isolation:.2f} | "
            f"{100 * s.point_median:.1f} / {100 * s.point_p90:.1f} | {100 * s.force_median:.0f} % "
            f"| {f.isolation:.2f} | {100 * f.point_median:.1f} / {100 * f.point_p90:.1f} | "
            f"{100 * f.force_median:.0f} % | {lk_s} |"
        )
    for label, sel in (("links with >= 5 joints", joints[body] >= 5),
                       ("links with < 5 joints", joints[body] < 5)):  # fmt: skip
        if not sel.any():
            continue
        s = contact_metrics(Estimate(*(a[sel] for a in loc_est)), body[sel],
                            px[sel][:, single], pf[sel][:, single])  # fmt: skip
        f = contact_metrics(Estimate(*(a[sel][:, late] for a in tr_est)), body[sel],
                            px[sel][:, late], pf[sel][:, late])  # fmt: skip
        lines.append(
            f"| **{label}** | | {int(sel.sum())} | {s.isolation:.2f} | "
            f"{100 * s.point_median:.1f} / {100 * s.point_p90:.1f} | {100 * s.force_median:.0f} % "
            f"| {f.isolation:.2f} | {100 * f.point_median:.1f} / {100 * f.point_p90:.1f} | "
            f"{100 * f.force_median:.0f} % | |"
        )
    emit("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
