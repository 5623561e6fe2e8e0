# %% [markdown]
# # 9. Every observer on one bench
#
# The FO and the SOSML of the paper, and five more families from the literature and the peer
# libraries: the filtered first-order observer (KDL's structure), the second-order momentum
# observer, the extended-state observer (Gao), the disturbance observer (Ohnishi) and the
# Kalman filter (Wahrburg et al.), time-varying and steady. Each family was tuned by
# `momobs tune tuning/configs/arm7_contact_impact.toml --observer KIND` on the same problem
# (the SOSML under the certificate; the linear ones Euler-stable), and the study
# `momobs_jax/studies/observers.toml` puts every tuned set, with the paper's FO and SOSML
# set 1, through the same Monte Carlo: a light touch on link 7 (5 N over 50 ms) at three
# velocity-noise powers, a sustained press for tracking, and the observer's model exact or
# with a 10 % inertia error per link. The table is `momobs_jax.studies.compare`'s
# (`momobs compare DIR` writes it), at thresholds calibrated per observer and joint on the
# contact-free runs: every observer at the same false-alarm rate.
# **Claim tested**: none of the paper's; which observer a user should pick.

# %%
import json
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo
from momobs_jax.studies.compare import compare, markdown, pareto_front

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
HERE = Path(mo.__file__).parent / "studies"
cfg = mo.load_study_config(HERE / "observers.toml")
if SMALL:
    cfg = cfg.with_seeds(3)
result = mo.run_study(cfg, tempfile.mkdtemp(prefix="nb09_"), progress=False)
c = compare(result)

# %% [markdown]
# ## How each family was tuned

# %%
print(f"{'family':6s} {'loss, default gains':>20s} {'tuned':>8s}  tuned gains (mean of joints)")
for g in cfg.gain_sets:
    if g.file is None or not g.name.endswith("_tuned") or g.name.startswith(("FO_", "SOSML")):
        continue
    rec = json.loads(Path(g.file).read_text())
    gains = ", ".join(f"{f} {np.mean(rec[f]):.3g}" for f in type(g.gains)._fields)
    print(f"{rec['observer']:6s} {rec['loss_before']:20.4g} {rec['loss_after']:8.4g}  {gains}")

# %% [markdown]
# ## The table

# %%
print(markdown(c))

# %% [markdown]
# ## Noise against delay, at each noise level; tracking with the exact and the wrong model

# %%
noises = sorted({n for r in c.rows for n in r.by_noise})
fig, axes = plt.subplots(1, len(noises) + 1, figsize=(5 * (len(noises) + 1), 4.2))
families = list(dict.fromkeys(r.observer for r in c.rows))
color = {k: f"C{i % 10}" for i, k in enumerate(families)}
for ax, n in zip(axes, noises, strict=False):
    pts = np.array([r.by_noise[n][:2] for r in c.rows])
    front = pareto_front(pts)
    for r, (x, y), f in zip(c.rows, pts, front, strict=True):
        ax.scatter(x, y, color=color[r.observer], s=60 if f else 25,
                   edgecolor="k" if f else "none", label=r.observer)  # fmt: skip
        ax.annotate(r.name, (x, y), fontsize=6, xytext=(3, 2), textcoords="offset points")
    ax.set(xscale="log", xlabel="noise std, mean of joints [N·m]",
           ylabel=f"{c.event}: mean delay [ms]", title=f"velocity-noise power {n:g}")  # fmt: skip
    ax.grid(alpha=0.3, which="both")
handles = {h.get_label(): h for h in axes[0].collections}
axes[0].legend(handles.values(), handles.keys(), fontsize=7)
perts = sorted({p for r in c.rows for p in r.model_error})
y = np.arange(len(c.rows))
axes[-1].barh(y, [r.rmse for r in c.rows], height=0.4, label="exact model")
for p in perts:
    axes[-1].barh(y + 0.4, [r.model_error[p][0] for r in c.rows], height=0.4,
                  label=f"{100 * p:g} % inertia error")  # fmt: skip
axes[-1].set_yticks(y + 0.2, [r.name for r in c.rows], fontsize=7)
axes[-1].set(xlabel="contact RMSE, mean of joints [N·m]")
axes[-1].legend(fontsize=7)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
for s in c.conclusions:
    print("-", s)
linear = [r for r in c.rows if r.observer not in ("SOSM", "SOSML")]
sliding = [r for r in c.rows if r.observer in ("SOSM", "SOSML")]
best_lin = min(linear, key=lambda r: r.delay_ms)
best_sm = min(sliding, key=lambda r: r.delay_ms)
quiet_lin = min(linear, key=lambda r: r.noise_std)
held = best_lin.delay_ms <= best_sm.delay_ms and quiet_lin.noise_std < min(
    r.noise_std for r in sliding
)
print(f"Claim (this study) {'HELD' if held else 'DID NOT HOLD'}: at equal false-alarm rates a "
      f"linear observer detects the {c.event} no later than the best sliding-mode one "
      f"({best_lin.name} {best_lin.delay_ms:.1f} ms against {best_sm.name} "
      f"{best_sm.delay_ms:.1f} ms) and is quieter ({quiet_lin.name} {quiet_lin.noise_std:.4f} "
      f"N·m against {min(r.noise_std for r in sliding):.4f}).")  # fmt: skip
assert all(np.isfinite(r.noise_std) and r.rmse > 0 for r in c.rows)
assert any(r.pareto for r in c.rows)
