# %% [markdown]
# # 2. Noise amplification (the paper's Fig. 2)
#
# Estimate noise against the FO gain K_O and the SOSML gain S1, for link masses of 1 and
# 4 kg, under the paper's velocity noise (50 nW at 1 kHz): a Monte Carlo over noise seeds
# (one `vmap`ped study per mass), with 95 % confidence bands of the mean.
# **Claims tested**: 1 (FO noise ∝ K_O and ∝ inertia, eq. 11) and 2 (SOSML noise grows
# slightly with S1 and is almost insensitive to the link mass).

# %%
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
SEEDS = 8 if SMALL else 256
K_O = [10.0, 20.0, 35.0, 50.0, 65.0, 80.0, 100.0]
S1 = [10.0, 20.0, 40.0, 80.0, 160.0, 320.0]

gains = {f"FO{k:g}": {"K": k} for k in K_O}
gains |= {f"SOSML{s:g}": {"S1": s, "T1": 2 * s**0.5, "S2": 1600.0, "T2": 80.0} for s in S1}


def noise_study(mass):
    cfg = mo.check_study_config({
        "study": {"robot": "point_mass", "mass": mass, "duration": 2.0, "seeds": SEEDS,
                  "chunk": SEEDS, "settle": 0.3},
        "scenarios": [{"name": "free", "type": "free"}],
        "gains": gains,
    })  # fmt: skip
    result = mo.run_study(cfg, tempfile.mkdtemp(prefix="nb02_"), progress=False)
    return {g: result.sel(gain_set=g, metric="noise_std")[:, 0, 0, 0] for g in gains}


noise = {m: noise_study(m) for m in (1.0, 4.0)}

# %%
def band(samples):
    mean = samples.mean()
    half = 1.96 * samples.std(ddof=1) / np.sqrt(samples.size)
    return mean, mean - half, mean + half


fig, axes = plt.subplots(1, 2, figsize=(11, 4))
for m, style in ((1.0, "-"), (4.0, "--")):
    fo = np.array([band(noise[m][f"FO{k:g}"]) for k in K_O])
    sm = np.array([band(noise[m][f"SOSML{s:g}"]) for s in S1])
    axes[0].plot(K_O, fo[:, 0], style, marker="o", label=f"m = {m:g} kg")
    axes[0].fill_between(K_O, fo[:, 1], fo[:, 2], alpha=0.3)
    axes[1].plot(S1, sm[:, 0], style, marker="o", label=f"m = {m:g} kg")
    axes[1].fill_between(S1, sm[:, 1], sm[:, 2], alpha=0.3)
axes[0].set(xlabel="K_O [1/s]", ylabel="estimate-noise std [N]", title="FO")
axes[1].set(xlabel="S1 [1/s²]", ylabel="estimate-noise std [N]", title="SOSML (T1 = 2√S1, S2 = 1600, T2 = 80)", xscale="log", yscale="log")
for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend()
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
sigma = np.sqrt(50e-9)
fo1 = np.array([noise[1.0][f"FO{k:g}"].mean() for k in K_O])
fo4 = np.array([noise[4.0][f"FO{k:g}"].mean() for k in K_O])
ratio_theory = fo1 / (np.array(K_O) * 1.0 * sigma)  # eq. (11): std = K_O m sigma
mass_ratio_fo = fo4 / fo1
sm1 = np.array([noise[1.0][f"SOSML{s:g}"].mean() for s in S1])
sm4 = np.array([noise[4.0][f"SOSML{s:g}"].mean() for s in S1])
growth = np.polyfit(np.log(S1), np.log(sm1), 1)[0]
mass_ratio_sm = sm4 / sm1
claim1 = np.allclose(ratio_theory, 1.0, atol=0.1) and np.allclose(mass_ratio_fo, 4.0, rtol=0.1)
claim2_grows = growth > 0
claim2_mass = np.all(mass_ratio_sm < 2.0)
print(f"Claim 1 {'HELD' if claim1 else 'DID NOT HOLD'}: FO noise / (K_O m sigma) = "
      f"{ratio_theory.min():.2f}..{ratio_theory.max():.2f}; 4 kg / 1 kg = "
      f"{mass_ratio_fo.min():.2f}..{mass_ratio_fo.max():.2f}.")
print(f"Claim 2 {'HELD' if claim2_grows and claim2_mass else 'DID NOT HOLD'} in part: SOSML noise "
      f"grows as S1^{growth:.2f} (not 'slightly'); 4 kg / 1 kg = "
      f"{mass_ratio_sm.min():.2f}..{mass_ratio_sm.max():.2f} (the FO's: 4).")
assert claim1 and claim2_grows and claim2_mass
