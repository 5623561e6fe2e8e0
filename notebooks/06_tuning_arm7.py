# %% [markdown]
# # 6. Tuning arm7 under the certificate, and the noise-delay front
#
# arm7 at rest is hit by a padded impact on link 7, then presses on a sphere, with the
# paper's velocity noise. The tuner (`momobs tune`, `momobs_jax.tuning`) lowers a loss:
# tracking MSE where tracking is possible, plus the estimate noise in contact-free windows,
# plus a detection-delay term. Its default constraint is the SDP certificate
# (`momobs_jax.certify`). Every iterate is certified on every joint for δ = (0, 50 N·m/s,
# 0, 0), and explicit Euler stays stable at 1 kHz. The paper's set 1 is certified there,
# though outside Theorem 1, so the tuner starts from it.
#
# The second half asks which observer a user should pick. Each gain set of three families
# gives one point: the estimate noise, and the impact's detection delay at thresholds
# calibrated so that no contact-free window raises an alarm. The families are the first-order
# observer over K, and the SOSML's swept family in its explicit and implicit forms. The
# Pareto fronts, the shipped tuned sets and the paper's sets are drawn together.
# **Claims tested**: none of the paper's; this notebook measures what tuning and the choice
# of observer buy.

# %%
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo
from momobs_jax.tuning import LossWeights, tune
from momobs_jax.tuning.problems import arm7_problem
from momobs_jax.tuning.starts import choose_starts, family

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
problem = arm7_problem(seeds=2 if SMALL else 8)
n, dt = problem.n, problem.dt
weights = LossWeights(noise=1.0, delay=0.1, threshold=3.0)
delta = mo.Delta(*(jnp.broadcast_to(jnp.asarray(x, float), (n,)) for x in problem.delta))
starts = choose_starts("SOSML", delta, dt, n, "certificate", "explicit", (1.05,), problem.batch, weights)
steps = 10 if SMALL else 150
result = tune(starts.gains, problem.batch, dt, delta, weights=weights, steps=steps, progress=False,
              start_names=starts.names)
print(problem.description)
print("starts:", ", ".join(f"{m} {x:.4g}" for m, x in zip(starts.names, result.start_losses)))

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
for s, name in enumerate(starts.names):
    h = result.loss_history[:, s]
    axes[0].semilogy(np.where(h < 1e29, h, np.nan), label=name)
axes[0].set(xlabel="step", ylabel="smoothed surrogate loss", title="loss of each start")
axes[0].legend(fontsize=8)
for s, name in enumerate(starts.names):
    axes[1].plot(result.accepted[:, s], label=name)
axes[1].set(xlabel="step", ylabel="fraction of the step taken (mean of joints)",
            title="what the certificate let through", ylim=(-0.05, 1.05))
plt.show()

# %% [markdown]
# ## Noise against delay: three families, their fronts, the tuned and the paper's sets

# %%
tuned_dir = Path(mo.__path__[0]) / "studies" / "tuned"
explicit = json.loads((tuned_dir / "arm7_contact_impact.json").read_text())
implicit = json.loads((tuned_dir / "arm7_contact_impact_implicit.json").read_text())
as_gains = lambda d: mo.SOSMLGains(*(jnp.asarray(d[k], jnp.float32) for k in ("S1", "T1", "S2", "T2")))  # noqa: E731
named = {
    ("FO", "K_O = 25 (paper)"): mo.FirstOrderGains(K=jnp.full(n, 25.0)),
    ("FO", "FO tuned"): mo.FirstOrderGains(K=jnp.asarray(explicit["first_order"]["K_after"])),
    ("explicit", "set 1 (paper)"): mo.SOSMLGains(*(jnp.full(n, x) for x in (80.0, 17.9, 1600.0, 80.0))),
    ("explicit", "SOSML tuned"): as_gains(explicit),
    ("implicit", "set 1 (paper)"): mo.SOSMLGains(*(jnp.full(n, x) for x in (80.0, 17.9, 1600.0, 80.0))),
    ("implicit", "SOSML tuned"): as_gains(implicit),
}

batch = problem.batch
t = np.arange(batch.inputs.tau.shape[1]) * dt
onset = jnp.argmax(batch.onset > 0, axis=1)  # (B,): the impact's first sample
quiet = batch.quiet > 0
window = int(round(0.1 / dt))


def noise_and_delay(gains, form):
    """Noise: the estimate's RMS in contact-free windows (mean of joints, N·m). Delay: the
    impact's median detection delay (ms, first joint to cross) at per-joint thresholds
    just above every contact-free window's largest |estimate| (no false alarm in the
    batch); inf where an impact is missed within 0.1 s."""
    est = jax.vmap(lambda x: mo.observe(gains, x, dt, discretization=form).tau_ext)(batch.inputs)
    a = jnp.abs(est)
    noise = jnp.sqrt(jnp.sum(jnp.where(quiet[..., None], est**2, 0), axis=(0, 1)) / jnp.sum(quiet))
    thr = jnp.max(jnp.where(quiet[..., None], a, 0.0), axis=(0, 1)) * 1.0001
    k = jnp.arange(a.shape[1])[None, :, None]
    after = (k >= onset[:, None, None]) & (k < onset[:, None, None] + window)
    hit = after & (a > thr)
    first = jnp.where(hit.any(1), jnp.argmax(hit, axis=1), jnp.iinfo(jnp.int32).max)  # (B, n)
    delay = (jnp.min(first, axis=1) - onset).astype(jnp.float32)
    delay = jnp.where(delay < window, delay * dt * 1e3, jnp.inf)
    return jnp.mean(noise), jnp.median(delay)


def evaluate_family(fam, form):
    f = jax.jit(lambda g: noise_and_delay(g, form))
    out = jax.lax.map(f, fam, batch_size=4)
    return np.asarray(out[0]), np.asarray(out[1])


every = 8 if SMALL else 1
fams = {
    "FO": mo.FirstOrderGains(K=jnp.asarray(np.repeat(np.geomspace(3, 400, 8 if SMALL else 30)[:, None], n, 1))),
    "explicit": jax.tree.map(lambda x: x[::every], family("SOSML", delta, n)),
}
fams["implicit"] = fams["explicit"]
points = {form: evaluate_family(fam, "explicit" if form == "FO" else form) for form, fam in fams.items()}
marks = {key: tuple(float(v) for v in noise_and_delay(g, "explicit" if key[0] == "FO" else key[0]))
         for key, g in named.items()}


def front(noise, delay):
    """The Pareto front (lower noise and lower delay are better): the points no other beats
    on both, sorted by noise."""
    order = np.argsort(noise)
    best, keep = np.inf, []
    for i in order:
        if delay[i] < best:
            keep.append(i)
            best = delay[i]
    return noise[keep], delay[keep]


colors = {"FO": "tab:blue", "explicit": "tab:red", "implicit": "tab:purple"}
fig, ax = plt.subplots(figsize=(8, 5))
fronts = {}
for form, (noise, delay) in points.items():
    ok = np.isfinite(delay)
    ax.scatter(noise[ok], delay[ok], s=8, alpha=0.35, color=colors[form])
    fronts[form] = front(noise[ok], delay[ok])
    label = {"FO": "FO (K swept)", "explicit": "SOSML explicit (family)", "implicit": "SOSML implicit (family)"}[form]
    ax.step(*fronts[form], where="post", color=colors[form], lw=1.6, label=f"{label}: front")
for (form, name), (noise, delay) in marks.items():
    marker = "*" if "tuned" in name else "s"
    ax.scatter([noise], [delay], s=120, marker=marker, color=colors[form], edgecolor="k",
               label=f"{name} ({form if form != 'FO' else 'first order'})", zorder=5)
ax.set(xscale="log", xlabel="estimate noise in contact-free windows, RMS, mean of joints [N·m]",
       ylabel="impact detection delay, median [ms]",
       title="arm7: noise against delay at thresholds with no false alarm")
ax.grid(alpha=0.3, which="both")
ax.legend(fontsize=7, ncol=2)
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
paper, tuned = result.metrics_before["loss"], result.metrics_after["loss"]
print(f"certified tuning ({steps} steps): set 1 {paper:.4f} -> {tuned:.4f}; certified on every joint: "
      f"{bool(np.all(result.certificate.ok))}; Euler-stable: {bool(np.all(mo.discrete_stability(result.gains, dt).ok))}")
print(f"shipped (150 steps, 8 seeds): explicit SOSML {explicit['loss_after']:.4f}, implicit "
      f"{implicit['loss_after']:.4f}, FO {explicit['first_order']['loss_after']:.4f}, set 1 "
      f"{explicit['loss_before']:.4f} (explicit) / {implicit['loss_before']:.4f} (implicit)")
for (form, name), (noise, delay) in marks.items():
    print(f"  {form:>8} {name:<18} noise {noise:.4f} N·m, delay {delay:.1f} ms")


def delay_at(fr, level):
    """The front's delay at noise <= level (inf where no point is that quiet)."""
    noise, delay = fr
    ok = noise <= level
    return float(delay[ok].min()) if ok.any() else np.inf


levels = np.geomspace(min(f[0].min() for f in fronts.values()), max(f[0].max() for f in fronts.values()), 200)
better = [x for x in levels if delay_at(fronts["implicit"], x) < delay_at(fronts["FO"], x)]
if better:
    print(f"the implicit SOSML's front beats the FO's delay at equal noise for noise between "
          f"{min(better):.3g} and {max(better):.3g} N·m (at {len(better)} of {levels.size} levels)")
else:
    print("the implicit SOSML's front never beats the FO's delay at equal noise on this problem")
fo_t, im_t = marks[("FO", "FO tuned")], marks[("implicit", "SOSML tuned")]
print(f"tuned FO against tuned implicit SOSML: noise {fo_t[0]:.4f} vs {im_t[0]:.4f} N·m, delay "
      f"{fo_t[1]:.1f} vs {im_t[1]:.1f} ms")
assert bool(np.all(result.certificate.ok)) and tuned <= min(result.start_losses) * (1 + 1e-6)
assert bool(np.all(mo.discrete_stability(result.gains, dt).ok))
for fr in fronts.values():  # a front: noise up, delay down
    assert np.all(np.diff(fr[0]) >= 0) and np.all(np.diff(fr[1]) < 0)
print("loss: the fronts and the tuned sets above (Claims: none of the paper's)")
