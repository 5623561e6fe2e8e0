# %% [markdown]
# # 10. Which link, and where
#
# After "was there a contact?" comes "where?". From the estimated joint torques alone,
# `momobs_jax.localize` finds the contact link, the point on its surface and the force that
# best explain them, one sample at a time; `momobs_jax.contact.track` filters over time (a
# contact particle filter after Manuelli & Tedrake, IROS 2016), which is what the links near
# the base need: their Jacobians have too few columns for one sample to fix a point and a
# force. Here: random pushes of 10-30 N on arm7's links 3-7, each on a closed-loop run that
# follows a slow sinusoid (MuJoCo C, `contact.truth.simulate_contacts`), measured at the
# paper's velocity noise, the torques estimated by a first-order observer (K = 100 /s).
# **Claim tested**: none of the paper's; how well the estimated torques locate a push, per
# link (the full benchmark: `benchmarks/localize_targets.py`, benchmarks/RESULTS.md).

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import mujoco
import numpy as np

import momobs_jax as mo
from momobs_jax.contact import (
    ARM7_PUSHED,
    FilterParams,
    random_contacts,
    simulate_contacts,
    track,
)
from momobs_jax.contact.metrics import Estimate, metrics_by_link

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
N = 10 if SMALL else 64  # pushes
SPACING = 0.015 if SMALL else 0.005  # candidate points on the links' surfaces (m)
robot = mo.with_options(mo.load_robot("arm7"), contacts=False)  # no self-contacts
dt, n = robot.dt, robot.nv
T, W = int(0.8 / dt), int(0.2 / dt)  # each run, and the 200 ms after onset scored
key = jax.random.PRNGKey(0)
pushes = random_contacts(robot, key, N, bodies=ARM7_PUSHED, duration=(0.25, 0.4),
                         onset=(0.3, 0.4))  # fmt: skip
rng = np.random.default_rng(0)
q0 = robot.mj_model.key_qpos[0] + rng.normal(0, 0.2, (N, n))
refs = jax.vmap(lambda a, b: mo.sinusoid_reference(a, b, 0.5, T, dt))(
    jnp.asarray(q0), jnp.asarray(rng.uniform(-0.25, 0.25, (N, n)))
)
runs = simulate_contacts(robot, pushes, refs, jax.random.fold_in(key, 1), noise=mo.PAPER_NOISE)
est = jax.vmap(mo.observe, in_axes=(None, 0, None))(mo.FirstOrderGains(K=100.0),
                                                     jax.tree.map(jnp.asarray, runs.inputs), dt)
tau_hat = np.asarray(est.tau_ext)
links = sorted({robot.mj_model.body(int(b)).name for b in np.asarray(pushes.body)})
print(f"{N} pushes on {links}, "
      f"{float(np.min(np.linalg.norm(pushes.force, axis=1))):.0f}-"
      f"{float(np.max(np.linalg.norm(pushes.force, axis=1))):.0f} N")  # fmt: skip

# %% [markdown]
# ## One sample at a time, and filtered over 200 ms
#
# Each push's window starts at its onset. Single samples are scored every 5th sample from
# 50 ms on (the observer has caught up); the filter runs from the onset and is scored on its
# second half.

# %%
k0 = np.asarray(runs.truth.active).argmax(axis=1)
idx = k0[:, None] + np.arange(W)[None]


def window(a):
    a = np.asarray(a)
    return np.take_along_axis(a, idx[..., None] if a.ndim == 3 else idx, axis=1)


qw, tw = window(runs.trajectory.q_mes), window(tau_hat)
true_point, true_force = window(runs.truth.point), window(runs.truth.force)
body = np.asarray(pushes.body)
cand = mo.contact_candidates(robot, SPACING)
single = np.arange(int(0.05 / dt), W, 5)
loc = mo.localize(robot, qw[:, single].reshape(-1, n), tw[:, single].reshape(-1, n),
                  candidates=cand)  # fmt: skip
shape = (N, len(single))
one = Estimate(*(np.asarray(a).reshape(shape + np.shape(a)[1:])
                 for a in (loc.body, loc.point, loc.force)))  # fmt: skip
tr = track(robot, qw, tw, FilterParams(sigma=0.1, memory=100.0), candidates=cand,
           particles=64 if SMALL else 256, key=jax.random.fold_in(key, 2))  # fmt: skip
late = slice(W // 2, W)
filt = Estimate(*(np.asarray(a)[:, late] for a in (tr.body, tr.point, tr.force)))
by_single = metrics_by_link(one, body, true_point[:, single], true_force[:, single])
by_filter = metrics_by_link(filt, body, true_point[:, late], true_force[:, late])
names = {int(b): robot.mj_model.body(int(b)).name for b in by_single}
print(f"{'link':6s} {'pushes':>6s} | {'single: isolation':>17s} {'point med [cm]':>14s} | "
      f"{'filter: isolation':>17s} {'point med [cm]':>14s}")  # fmt: skip
for b in sorted(by_single):
    s, f = by_single[b], by_filter[b]
    print(f"{names[b]:6s} {int(np.sum(body == b)):6d} | {s.isolation:17.2f} "
          f"{100 * s.point_median:14.1f} | {f.isolation:17.2f} {100 * f.point_median:14.1f}")

# %% [markdown]
# ## Where, on the arm
#
# The arm at the first pushes' peak samples: the true point (black) and the filter's estimate
# (red), with their forces.

# %%
m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
fig = plt.figure(figsize=(12, 4))
for i in range(min(3, N)):
    ax = fig.add_subplot(1, 3, i + 1, projection="3d")
    k = W - 1
    d.qpos[:] = qw[i, k]
    mujoco.mj_kinematics(m, d)
    for b in range(1, m.nbody):
        a, z = d.xpos[m.body_parentid[b]], d.xpos[b]
        ax.plot(*np.stack([a, z]).T, color="0.3", lw=2)
    for p, f, c, label in ((true_point[i, k], true_force[i, k], "k", "true"),
                           (np.asarray(tr.point)[i, k], np.asarray(tr.force)[i, k], "tab:red",
                            "filter")):  # fmt: skip
        ax.scatter(*p, color=c, s=25, label=label)
        ax.quiver(*(p - 0.01 * f), *(0.01 * f), color=c, arrow_length_ratio=0.2)
    err = 100 * np.linalg.norm(np.asarray(tr.point)[i, k] - true_point[i, k])
    ax.set_title(f"push on {names[int(body[i])]}: {err:.1f} cm off", fontsize=9)
    if i == 0:
        ax.legend(fontsize=7)
plt.show()

# %% [markdown]
# ## Findings
#
# On the links whose chain has >= 5 joints (link5-link7), one sample gives a point and a force
# (5 equations or more for 5 unknowns) and the filter keeps it; on link4 the filter's memory of
# the force over the motion supplies the missing equations; link3 (3 joints) stays ambiguous:
# docs/contact.md says why.

# %%
distal = [b for b in by_filter if names[b] in ("link5", "link6", "link7")]
iso = np.mean([by_filter[b].isolation for b in distal])
med = np.median([by_filter[b].point_median for b in distal])
print(f"Claim: links 5-7, filtered: isolation {iso:.2f}, median point error {100 * med:.1f} cm")
assert iso >= 0.7 and med < 0.03, (iso, med)
