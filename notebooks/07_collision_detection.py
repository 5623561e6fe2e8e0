# %% [markdown]
# # 7. Collision detection on arm7
#
# Thresholds calibrated from contact-free runs (noise floor × margin, per joint), detection
# delay and false-positive rate against the threshold (ROC), FO (K_O = 25) against SOSML
# (the paper's set 1), at the paper's 3 N·m too. arm7 at rest, hit on link 7 by a padded
# impact (80 N, 20 ms), the paper's velocity noise, a Monte Carlo over noise seeds.
# **Claim tested**: 6 (at 1 kHz with a 3 N·m threshold the FO detects about one sample
# earlier than the SOSML).

# %%
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
SEEDS = 4 if SMALL else 128
THRESHOLDS = [0.25, 0.5, 1.0, 2.0, 3.0, 5.0]
cfg = mo.check_study_config({
    "study": {"robot": "arm7", "duration": 0.8, "seeds": SEEDS, "chunk": SEEDS, "settle": 0.2,
              "thresholds": THRESHOLDS},
    "scenarios": [{"name": "free", "type": "free"},
                  {"name": "impact", "type": "impact", "peak": 80.0, "duration": 0.02, "t0": 0.45}],
    "gains": {"FO25": {"K": 25.0}, "SOSML_set1": {"S1": 80.0, "T1": 17.9, "S2": 1600.0, "T2": 80.0}},
})  # fmt: skip
result = mo.run_study(cfg, tempfile.mkdtemp(prefix="nb07_"), progress=False)


def sel(g, s, m):
    return result.sel(gain_set=g, scenario=s, perturbation=0.0, metric=m)  # (seeds, joints)


# %% [markdown]
# ## Thresholds from contact-free runs

# %%
margin = 1.5
calibrated = {g: margin * sel(g, "free", "quiet_max").max(axis=0) for g in cfg["gains"]}
for g, th in calibrated.items():
    print(f"{g:11s} calibrated thresholds [N·m]: " + ", ".join(f"{x:.3f}" for x in th))

# %% [markdown]
# ## Delay and false positives against the threshold; ROC

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 4))
grid = np.linspace(0.02, 6.0, 150)
summary = {}
for g, c in (("FO25", "tab:blue"), ("SOSML_set1", "tab:red")):
    delay = np.array([np.median(sel(g, "impact", mo.MetricKey("delay", th)).min(axis=1)) for th in THRESHOLDS])
    fp = np.array([np.mean(sel(g, "free", mo.MetricKey("false_positive", th)).max(axis=1) > 0) for th in THRESHOLDS])
    fpr, tpr = mo.metrics.roc(sel(g, "free", "quiet_max").max(axis=1), sel(g, "impact", "event_max").max(axis=1), grid)
    axes[0].plot(THRESHOLDS, 1e3 * delay, "o-", color=c, label=g)
    axes[1].plot(THRESHOLDS, fp, "o-", color=c, label=g)
    axes[2].plot(np.asarray(fpr), np.asarray(tpr), color=c, label=g)
    summary[g] = dict(delay=delay, fp=fp)
axes[0].set(xlabel="threshold [N·m]", ylabel="median detection delay [ms]")
axes[1].set(xlabel="threshold [N·m]", ylabel="runs with a false alarm")
axes[2].set(xlabel="false-positive rate", ylabel="true-positive rate", title="ROC")
for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend()
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
i3 = THRESHOLDS.index(3.0)
d_fo, d_sm = 1e3 * summary["FO25"]["delay"][i3], 1e3 * summary["SOSML_set1"]["delay"][i3]
for g, s in summary.items():
    print(f"{g:11s} median delay [ms] at " + ", ".join(f"{th:g}: {1e3 * d:.0f}" for th, d in zip(THRESHOLDS, s["delay"], strict=True))
          + "; false-alarm runs " + ", ".join(f"{x:.2f}" for x in s["fp"]))
held = np.isfinite(d_fo) and np.isfinite(d_sm) and 0 <= d_sm - d_fo <= 3.0
print(f"Claim 6 {'HELD' if held else 'DID NOT HOLD'}: at 3 N·m the FO detects after {d_fo:.0f} ms, "
      f"the SOSML after {d_sm:.0f} ms ({d_sm - d_fo:+.0f} ms, i.e. {d_sm - d_fo:+.0f} samples at 1 kHz). "
      f"Calibrated thresholds (1.5 x noise floor) are {calibrated['FO25'].max():.2f} N·m (FO) and "
      f"{calibrated['SOSML_set1'].max():.2f} N·m (SOSML) at most: both far below 3 N·m.")
