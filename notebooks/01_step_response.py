# %% [markdown]
# # 1. Step response (the paper's Fig. 5)
#
# FO, SOSM and SOSML on the paper's single joint (m = 1 kg), parameter sets 1 and 2, to a
# step of external force. **Claim tested** (docs/theory.md, claim 4): the SOSM rises
# *linearly* with slope ≈ S and then converges in finite time; the SOSML rises
# exponentially far from the origin and converges in finite time near it.
#
# Size: set `MOMOBS_NOTEBOOK_SIZE=small` for the quick version run by the test suite.

# %%
import os

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
result = mo.step_response(amplitude=20.0, duration=1.5 if SMALL else 2.0)

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
t = np.asarray(result.t)
for ax, s in zip(axes, (1, 2), strict=True):
    ax.plot(t, np.asarray(result.tau_ext[:, 0]), "k--", label="true")
    for kind in ("FO", "SOSM", "SOSML"):
        ax.plot(t, np.asarray(result.estimates[s, kind].tau_ext[:, 0]), label=kind)
    ax.set_title(f"parameter set {s}")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
axes[0].set_ylabel("estimate [N]")
axes[0].legend()
plt.show()

# %% [markdown]
# ## The SOSM's linear rise, measured
#
# Fit a line to the SOSM estimate between 10 % and 90 % of the step; compare its slope to S.
# For the SOSML, fit a line to ``log(A - estimate)`` in the first part of the rise: a straight
# line there means an exponential approach.

# %%
A, t0 = result.amplitude, result.t_step
findings = {}
for s in (1, 2):
    S = float(mo.PAPER_GAINS[s]["SOSM"].S)
    sosm = np.asarray(result.estimates[s, "SOSM"].tau_ext[:, 0])
    rising = (t > t0) & (sosm > 0.1 * A) & (sosm < 0.9 * A)
    slope = np.polyfit(t[rising], sosm[rising], 1)[0]
    sosml = np.asarray(result.estimates[s, "SOSML"].tau_ext[:, 0])
    early = (t > t0 + 0.01) & (sosml < 0.6 * A)
    fit = np.polyfit(t[early], np.log(A - sosml[early]), 1, full=True)
    resid = float(np.sqrt(fit[1][0] / early.sum()))
    m = {k: result.metrics[s, k] for k in ("FO", "SOSM", "SOSML")}
    findings[s] = dict(S=S, slope=slope, log_resid=resid, metrics=m)
    print(f"set {s}: SOSM slope {slope:.2f} N/s vs S = {S:g} N/s ({100 * (slope / S - 1):+.1f} %); "
          f"SOSML log-error fit residual {resid:.3f} (straight line: exponential)")
    for k, v in m.items():
        print(f"   {k:6s} rise to 90 % {1e3 * v.rise_time_90:6.1f} ms, within 1 % after "
              f"{1e3 * v.convergence_time_1pct:6.1f} ms, chattering {v.chattering_peak_to_peak:.3f} N")

# %% [markdown]
# ## What this notebook found
#
# The cell below prints the verdict in numbers (they are the notebook's result).

# %%
held = all(abs(f["slope"] / f["S"] - 1) < 0.05 and f["log_resid"] < 0.1 for f in findings.values())
print(f"Claim 4 {'HELD' if held else 'DID NOT HOLD'}: SOSM slopes "
      + ", ".join(f"{f['slope']:.1f} (S = {f['S']:g})" for f in findings.values())
      + "; SOSML rises exponentially (log-fit residuals "
      + ", ".join(f"{f['log_resid']:.3f}" for f in findings.values()) + ") and then stays "
      "within its chattering band.")
assert held
