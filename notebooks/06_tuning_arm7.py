# %% [markdown]
# # 6. Gain tuning on arm7
#
# From the paper's gains to per-joint gains tuned by gradient descent under Theorem 1
# (`tuning/`): arm7 at rest hit by a padded impact on link 7, then pressing on a sphere,
# with the paper's velocity noise. The loss: tracking MSE where tracking is possible, plus
# the estimate noise in contact-free windows, plus a detection-delay term. Every gain the
# tuner produces satisfies Theorem 1 (its unit-consistent form) for δ = (0, 50 N·m/s, 0, 0); a
# penalty keeps explicit Euler's linear part stable at 1 kHz (dt·S2 < 0.9·T2). The paper's
# set 1 does not satisfy Theorem 1.
# **Claims tested**: none of the paper's; this notebook measures what tuning buys.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo
from momobs_jax.tuning import LossWeights, tune
from momobs_jax.tuning.problems import arm7_problem

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
problem = arm7_problem(seeds=2 if SMALL else 8)
weights = LossWeights(noise=1.0, delay=0.1, threshold=3.0)
starts = [mo.PAPER_GAINS[1]["SOSML"]] + [mo.min_feasible_gains(problem.delta, s) for s in (1.05, 1.5)]
steps = 15 if SMALL else 150
result = tune(starts, problem.batch, problem.dt, problem.delta, weights=weights, steps=steps, progress=False)
fo = tune([mo.FirstOrderGains(25.0)], problem.batch, problem.dt, problem.delta, weights=weights, steps=steps, progress=False)
print(problem.description)

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
for s in range(result.loss_history.shape[1]):
    h = result.loss_history[:, s]
    axes[0].semilogy(np.where(h < 1e29, h, np.nan), label=f"SOSML start {s}")
axes[0].semilogy(fo.loss_history[:, 0], "k", label="FO from K_O = 25")
axes[0].set(xlabel="step", ylabel="smoothed surrogate loss", title="loss curves")
axes[0].legend(fontsize=8)
names = [f for f in result.margins._fields if f != "ok"]
margins = np.array([np.asarray(getattr(result.margins, f)) for f in names])
axes[1].imshow(np.log10(np.maximum(margins, 1e-6)), aspect="auto", cmap="viridis")
axes[1].set(yticks=range(len(names)), yticklabels=names, xlabel="joint", title="log10 Theorem 1 margins of the tuned gains")
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
paper, tuned = result.metrics_before["loss"], result.metrics_after["loss"]
best_start = min(result.start_losses)
print("tuned per-joint gains (joints 1..7):")
for f in ("S1", "T1", "S2", "T2"):
    print(f"  {f}: " + ", ".join(f"{x:.3g}" for x in np.asarray(getattr(result.gains, f))))
print(f"exact-observer loss: paper set 1 {paper:.3f} (infeasible for Theorem 1), best feasible "
      f"start {best_start:.3f}, tuned {tuned:.3f}; FO K_O = 25 {fo.metrics_before['loss']:.3f} -> "
      f"tuned FO {fo.metrics_after['loss']:.3f}. Theorem 1 holds on every joint: "
      f"{bool(np.all(result.margins.ok))}. Wall time {result.wall_time + fo.wall_time:.0f} s.")
assert bool(np.all(result.margins.ok)) and tuned <= best_start + 1e-9
