# %% [markdown]
# # 4. Velocity-noise power (the paper's Fig. 4)
#
# Tracking (lag, amplitude) of a sinusoidal τ_e (5 N, 2 Hz) and estimate noise against the
# velocity-noise power, for the FO (K_O = 25) and the SOSML (S1 = 80, T1 = 2√80, S2 = 1600,
# T2 = 80), over noise seeds. **Claim tested**: 3 (the FO's phase lag does not change with
# the noise power, the SOSML's grows with it); and the paper's remark that the FO's noise
# grows with the power while the SOSML's "remains almost unaltered".

# %%
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
SEEDS = 8 if SMALL else 128
POWERS = [0.0, 50e-9, 5e-6] if SMALL else [0.0, 5e-9, 50e-9, 500e-9, 5e-6]
scenarios = []
for p in POWERS:
    scenarios.append({"name": f"sine@{p:g}", "type": "joint_sine", "amplitude": 5.0, "freq": 2.0, "t0": 0.0, "noise_power": p})
    scenarios.append({"name": f"free@{p:g}", "type": "free", "noise_power": p})
cfg = mo.check_study_config({
    "study": {"robot": "point_mass", "duration": 2.0, "seeds": SEEDS, "chunk": SEEDS, "settle": 0.5, "max_lag": 200},
    "scenarios": scenarios,
    "gains": {"FO25": {"K": 25.0}, "SOSML80": {"S1": 80.0, "T1": 2 * 80**0.5, "S2": 1600.0, "T2": 80.0}},
})  # fmt: skip
result = mo.run_study(cfg, tempfile.mkdtemp(prefix="nb04_"), progress=False)


def mean(g, s, m):
    return float(np.mean(result.sel(gain_set=g, scenario=s, metric=m)))


table = {
    g: {
        "lag_ms": [1e3 * mean(g, f"sine@{p:g}", "lag") for p in POWERS],
        "rmse": [mean(g, f"sine@{p:g}", "rmse") for p in POWERS],
        "noise": [mean(g, f"free@{p:g}", "noise_std") for p in POWERS],
    }
    for g in ("FO25", "SOSML80")
}

# %%
x = np.array(POWERS[1:])
fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
for g, c in (("FO25", "tab:blue"), ("SOSML80", "tab:red")):
    axes[0].semilogx(x, table[g]["lag_ms"][1:], "o-", color=c, label=g)
    axes[1].semilogx(x, table[g]["rmse"][1:], "o-", color=c, label=g)
    axes[2].loglog(x, table[g]["noise"][1:], "o-", color=c, label=g)
axes[0].set(xlabel="velocity-noise power [(m/s)²]", ylabel="lag [ms]")
axes[1].set(xlabel="velocity-noise power", ylabel="tracking RMSE [N]")
axes[2].set(xlabel="velocity-noise power", ylabel="estimate-noise std [N]")
for ax in axes:
    ax.grid(alpha=0.3)
    ax.legend()
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
fo, sm = table["FO25"], table["SOSML80"]
for i, p in enumerate(POWERS):
    print(f"P = {p:8.1e}: FO lag {fo['lag_ms'][i]:5.1f} ms, noise {fo['noise'][i]:.4f} N | "
          f"SOSML lag {sm['lag_ms'][i]:5.1f} ms, noise {sm['noise'][i]:.4f} N")
fo_lag_flat = max(fo["lag_ms"]) - min(fo["lag_ms"]) <= 1.0
sm_lag_grows = all(a <= b for a, b in zip(sm["lag_ms"], sm["lag_ms"][1:], strict=False)) and sm["lag_ms"][-1] > sm["lag_ms"][0] + 3
fo_noise_ratio = fo["noise"][-1] / fo["noise"][1]
sm_noise_ratio = sm["noise"][-1] / sm["noise"][1]
print(f"Claim 3 {'HELD' if fo_lag_flat and sm_lag_grows else 'DID NOT HOLD'}: FO lag "
      f"{min(fo['lag_ms']):.0f}..{max(fo['lag_ms']):.0f} ms over the powers; SOSML lag "
      f"{sm['lag_ms'][0]:.0f} -> {sm['lag_ms'][-1]:.0f} ms.")
gain = (POWERS[-1] / POWERS[1]) ** 0.5
print(f"Noise from {POWERS[1]:g} to {POWERS[-1]:g} (x{gain:.1f} in velocity-noise std): FO x{fo_noise_ratio:.1f}, SOSML "
      f"x{sm_noise_ratio:.1f} ('almost unaltered' {'held' if sm_noise_ratio < 0.5 * fo_noise_ratio else 'did not hold'}).")
assert fo_lag_flat and sm_lag_grows
