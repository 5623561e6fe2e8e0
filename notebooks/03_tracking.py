# %% [markdown]
# # 3. Tracking (the paper's Fig. 3)
#
# Phase lag and amplitude of the estimate of a sinusoidal external force (5 N, 2 Hz) on the
# single joint (m = 1 kg), without noise, against K_O (FO) and S1 (SOSML with T1 = 2√S1 and
# the linear part of K_O = 25: S2 = 1600, T2 = 80). **Claim tested**: 5 (the SOSML tracks a
# τ_e whose slope stays below what S1 allows; above it, it loses it) — here as amplitude
# and lag against S1 for a fixed slope of 2π·2·5 = 62.8 N/s.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
dt, A, f = 1e-3, 5.0, 2.0
t = np.arange(3000 if SMALL else 6000) * dt
tau_e = A * np.sin(2 * np.pi * f * t)
robot = mo.point_mass(1.0)
qd = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * dt])[:, None]  # explicit Euler
inputs = robot.observer_input(np.zeros_like(qd), qd, np.zeros_like(qd))
after = t > 1.0
truth = jnp.asarray(tau_e)


def tracking(est):
    lag = mo.metrics.lag(est, truth, dt, 200)
    amplitude = jnp.sqrt(jnp.mean(jnp.where(after, est, 0) ** 2) / jnp.mean(jnp.where(after, truth, 0) ** 2))
    return lag, amplitude


K_O = jnp.array([5.0, 10.0, 20.0, 25.0, 50.0, 80.0])
S1 = jnp.array([20.0, 40.0, 60.0, 80.0, 120.0, 200.0, 400.0])
fo = jax.vmap(lambda k: tracking(mo.observe(mo.FirstOrderGains(k), inputs, dt).tau_ext[:, 0]))(K_O)
sm = jax.vmap(lambda s: tracking(mo.observe(mo.SOSMLGains(s, 2 * jnp.sqrt(s), 1600.0, 80.0), inputs, dt).tau_ext[:, 0]))(S1)

# %%
fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex="col")
axes[0, 0].plot(K_O, 1e3 * np.asarray(fo[0]), "o-")
axes[1, 0].plot(K_O, np.asarray(fo[1]), "o-")
axes[0, 1].plot(S1, 1e3 * np.asarray(sm[0]), "o-", color="tab:red")
axes[1, 1].plot(S1, np.asarray(sm[1]), "o-", color="tab:red")
axes[0, 0].set(title="FO", ylabel="lag [ms]")
axes[0, 1].set(title="SOSML", ylabel="lag [ms]")
axes[1, 0].set(xlabel="K_O [1/s]", ylabel="amplitude ratio")
axes[1, 1].set(xlabel="S1 [1/s²]", ylabel="amplitude ratio")
for s1 in (2 * np.pi * f * A,):
    axes[1, 1].axvline(s1, color="k", ls=":", label="max slope of tau_e")
axes[1, 1].legend()
for ax in axes.flat:
    ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
slope = 2 * np.pi * f * A
fo_lag, fo_amp = 1e3 * np.asarray(fo[0]), np.asarray(fo[1])
sm_lag, sm_amp = 1e3 * np.asarray(sm[0]), np.asarray(sm[1])
for k, l, a in zip(np.asarray(K_O), fo_lag, fo_amp, strict=True):
    print(f"FO    K_O = {k:5.0f}: lag {l:5.1f} ms (first order: {1e3 * np.arctan(2 * np.pi * f / k) / (2 * np.pi * f):5.1f}), amplitude {a:.3f}")
for s, l, a in zip(np.asarray(S1), sm_lag, sm_amp, strict=True):
    print(f"SOSML S1  = {s:5.0f}: lag {l:5.1f} ms, amplitude {a:.3f}  ({'above' if s > slope else 'below'} the slope {slope:.1f})")
fast = np.asarray(S1) > 1.5 * slope
held = np.all(np.abs(sm_amp[fast] - 1) < 0.02) and np.all(sm_lag[fast] <= 5) and sm_amp[0] < 0.9
print(f"Claim 5 {'HELD' if held else 'DID NOT HOLD'}: with S1 above 1.5x the slope of tau_e "
      f"({slope:.0f} N/s) the SOSML tracks (amplitude {sm_amp[fast].min():.3f}..{sm_amp[fast].max():.3f}, "
      f"lag <= {sm_lag[fast].max():.0f} ms); at S1 = {float(S1[0]):g} it loses it (amplitude {sm_amp[0]:.2f}). "
      f"FO lag falls with K_O as a first-order filter ({fo_lag[0]:.0f} -> {fo_lag[-1]:.0f} ms).")
assert held
