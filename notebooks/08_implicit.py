# %% [markdown]
# # 8. Chattering-free: the implicit (backward-Euler) sliding-mode observers
#
# The explicit Euler recursion of the paper makes the SOSM/SOSML chatter with a band of
# 1–3 S1·dt. The implicit discretisation (`discretization="implicit"`, `momobs_jax.observers.implicit`)
# solves each sample's set-valued equation exactly. Here, on the paper's single joint
# (m = 1 kg, explicit-Euler plant) with the paper's gains (set 1), over sample periods
# dt ∈ {1e-4, 1e-3, 1e-2} s and velocity-noise powers 0 … 5 µW (variance per sample), we
# compare: chattering band (no noise), estimate noise std, lag behind a slow sine, detection
# delay of a 20 N step at 3 N, and tracking RMSE; then the same observers on arm7 in the demo's
# scenarios (impact, sustained contact). **Claims tested**: the implicit form removes numerical
# chattering (goal: ≥ 10x smaller band without noise at 1 kHz); what it does with noise is
# measured, whichever way it goes.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
SEEDS = 4 if SMALL else 32
DTS = (1e-4, 1e-3, 1e-2)
POWERS = (0.0, 5e-9, 5e-8, 5e-7, 5e-6)
DURATION = 3.0
GAINS = {"SOSML": mo.PAPER_GAINS[1]["SOSML"], "SOSM": mo.PAPER_GAINS[1]["SOSM"]}
DISC = ("explicit", "implicit")
OMEGA = 6.0  # rad/s: the sine's frequency (slope 30 N/s < S1)
jax.config.update("jax_enable_x64", True)  # float64: the no-noise band is not the rounding of p


def signals(dt):
    """A 20 N step at 1.0 s (band, noise before it, detection), then from 2.0 s a slow sine of
    slope 30 N/s < S1 (lag, RMSE)."""
    t = np.arange(int(round(DURATION / dt))) * dt
    tau_e = np.where(t >= 1.0, 20.0, 0.0) + np.where(t >= 2.0, 5 * np.sin(OMEGA * (t - 2.0)), 0.0)
    p = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * dt])  # explicit-Euler point mass
    return t, tau_e, p


def run_all(dt, gains, disc):
    """Every noise power x seed at once (one jit(vmap)): estimates ``(P, S, T)``. On the unit
    point mass ``p = qd`` and ``beta = 0`` (what ``point_mass(1.0).observer_input`` gives)."""
    t, tau_e, p = signals(dt)
    noise = jax.random.normal(jax.random.PRNGKey(0), (len(POWERS), SEEDS, t.size))
    qd = jnp.asarray(p) + jnp.sqrt(jnp.asarray(POWERS))[:, None, None] * noise

    def one(q):
        z = jnp.zeros((t.size, 1), q.dtype)
        return mo.observe(gains, mo.ObserverInput(z, z, q[:, None]), dt, discretization=disc).tau_ext[:, 0]

    return t, tau_e, np.asarray(jax.jit(jax.vmap(jax.vmap(one)))(qd))


def measures(t, tau_e, est, dt):
    """Band (no-noise chattering, peak to peak in a steady window), noise std before the
    step, detection delay at 3 N, lag behind the sine (its fitted phase / omega: sub-sample
    resolution) and the sine's tracking RMSE. Plain numpy on one estimate."""
    quiet = (t > 0.5) & (t < 1.0)
    steady = (t > 1.5) & (t < 2.0)
    sine = t > 2.3
    over = np.nonzero((t >= 1.0) & (np.abs(est) > 3.0))[0]
    tau = t[sine] - 2.0
    basis = np.stack([np.sin(OMEGA * tau), np.cos(OMEGA * tau), np.ones_like(tau)], axis=1)
    a, b, _ = np.linalg.lstsq(basis, est[sine], rcond=None)[0]
    return {
        "band": float(np.ptp(est[steady])),
        "noise": float(np.std(est[quiet])),
        "delay": float(t[over[0]] - 1.0) if over.size else np.inf,
        "lag": float(np.arctan2(-b, a) / OMEGA),
        "rmse": float(np.sqrt(np.mean((est[sine] - tau_e[sine]) ** 2))),
    }


# %%
rows = {}
for name, g in GAINS.items():
    for disc in DISC:
        for dt in DTS:
            t, tau_e, est = run_all(dt, g, disc)
            for i, power in enumerate(POWERS):
                ms = [measures(t, tau_e, est[i, k], dt) for k in range(SEEDS if power > 0 else 1)]
                rows[name, disc, dt, power] = {m: float(np.median([x[m] for x in ms])) for m in ms[0]}

header = f"{'observer':6s} {'form':9s} {'dt':>7s} {'P [W]':>7s} {'band':>9s} {'noise':>9s} {'delay ms':>9s} {'lag ms':>7s} {'rmse':>8s}"
print(header)
for (name, disc, dt, power), r in rows.items():
    print(f"{name:6s} {disc:9s} {dt:7.0e} {power:7.0e} {r['band']:9.2e} {r['noise']:9.2e} "
          f"{1e3 * r['delay']:9.1f} {1e3 * r['lag']:7.1f} {r['rmse']:8.2e}")

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 4))
for disc, style in zip(DISC, ("-", "--"), strict=True):
    for dt, color in zip(DTS, ("C0", "C1", "C2"), strict=True):
        x = np.asarray(POWERS[1:])
        axes[1].plot(x, [rows["SOSML", disc, dt, P]["noise"] for P in POWERS[1:]], style, color=color, marker="o", label=f"{disc}, dt = {dt:g}")
        axes[2].plot(x, [1e3 * rows["SOSML", disc, dt, P]["lag"] for P in POWERS[1:]], style, color=color, marker="o")
    axes[0].bar([f"{dt:g}\n{disc[:4]}" for dt in DTS], [max(rows["SOSML", disc, dt, 0.0]["band"], 1e-16) for dt in DTS],
                color="C3" if disc == "explicit" else "C2", label=disc)
axes[0].set(yscale="log", title="SOSML chattering band, no noise [N]", xlabel="dt [s]")
axes[0].legend()
axes[1].set(xscale="log", yscale="log", xlabel="velocity-noise power [W]", ylabel="estimate noise std [N]", title="SOSML noise")
axes[1].legend(fontsize=7)
axes[2].set(xscale="log", xlabel="velocity-noise power [W]", ylabel="lag [ms]", title="SOSML lag behind a 30 N/s sine")
plt.tight_layout()
plt.show()

# %%
t, tau_e, p = signals(1e-3)
fig, ax = plt.subplots(figsize=(10, 3.5))
for disc in DISC:
    _, _, e = run_all(1e-3, GAINS["SOSML"], disc)
    ax.plot(t, e[0, 0], label=f"SOSML set 1, {disc}")
ax.plot(t, tau_e, "k:", label="true")
ax.set(xlim=(0.95, 1.6), xlabel="t [s]", ylabel="estimate [N]", title="20 N step, 1 kHz, no noise")
ax.legend()
plt.show()

# %% [markdown]
# ## arm7, the demo's scenarios
# The demo study's impact + contact scenario (30 N for 20 ms on link 7, then a sustained
# contact on a sphere) with the paper's set 1 in both forms, through the study runner (a gain
# set's `discretization = "implicit"`): noise floor before the impact, impact detection at
# 3 N·m and contact RMSE per observer.

# %%
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

config = f"""
[study]
robot = "arm7"
duration = 1.6
seeds = {2 if SMALL else 32}
chunk = {2 if SMALL else 16}
noise_power = 50e-9
settle = 0.2
thresholds = [3.0]
band = 0.5
track_after = 0.8

[[scenarios]]
name = "impact_contact"
type = "impact_contact"
peak = 30.0
duration = 0.02
t0 = 0.45
contact_t0 = 0.7

[gains.explicit]
S1 = 80.0
T1 = 17.9
S2 = 1600.0
T2 = 80.0

[gains.implicit]
S1 = 80.0
T1 = 17.9
S2 = 1600.0
T2 = 80.0
discretization = "implicit"
"""
folder = Path(tempfile.mkdtemp())
(folder / "implicit.toml").write_text(config)
result = mo.run_study(mo.load_study_config(folder / "implicit.toml"), folder / "out", progress=False)
arm = {}
for g in ("explicit", "implicit"):
    noise = result.sel(gain_set=g, scenario="impact_contact", metric="noise_std")
    delay = result.sel(gain_set=g, scenario="impact_contact", metric="delay@3")
    rmse = result.sel(gain_set=g, scenario="impact_contact", metric="rmse")
    first = np.nanmin(np.where(np.isfinite(delay), delay, np.nan), axis=-1)  # over joints
    arm[g] = {"noise": float(np.nanmean(noise)), "detected": float(np.mean(np.isfinite(first))),
              "delay": float(np.nanmedian(first)) if np.isfinite(first).any() else np.inf,
              "rmse": float(np.nanmean(rmse))}
    print(f"arm7 {g:9s}: noise std {arm[g]['noise']:.4f} N·m; first event (the impact, or the "
          f"press that follows) detected at 3 N·m in {100 * arm[g]['detected']:.0f} % of runs, "
          f"median {1e3 * arm[g]['delay']:.0f} ms after the impact; contact RMSE {arm[g]['rmse']:.3f} N·m")

# %% [markdown]
# ## What this notebook found

# %%
b_exp = rows["SOSML", "explicit", 1e-3, 0.0]["band"]
b_imp = rows["SOSML", "implicit", 1e-3, 0.0]["band"]
ratio = b_exp / max(b_imp, 1e-300)
print(f"Chattering band without noise at 1 kHz (SOSML set 1): explicit {b_exp:.3g} N "
      f"({b_exp / (80 * 1e-3):.2f} S1 dt), implicit {b_imp:.2g} N: {ratio:.1e}x smaller.")
for dt in DTS:
    e, i = rows["SOSML", "explicit", dt, 5e-8], rows["SOSML", "implicit", dt, 5e-8]
    print(f"dt = {dt:g} s, 50 nW: noise std explicit {e['noise']:.3g} N vs implicit {i['noise']:.3g} N; "
          f"lag {1e3 * e['lag']:.1f} vs {1e3 * i['lag']:.1f} ms; step detected after "
          f"{1e3 * e['delay']:.1f} vs {1e3 * i['delay']:.1f} ms; sine RMSE {e['rmse']:.3g} vs {i['rmse']:.3g} N")
# float32, as studies and the GPU kernel run: the implicit estimate is sigma_k = sigma_k-1 - w/dt,
# so the rounding of p (ulp ~ 2e-6 N·s near p = 20 N·s) sets a floor of about ulp / dt
t32, tau32, p32 = signals(1e-3)
z32 = jnp.zeros((t32.size, 1), jnp.float32)
inp32 = mo.ObserverInput(z32, z32, jnp.asarray(p32, jnp.float32)[:, None])
b32 = {d: float(np.ptp(np.asarray(mo.observe(GAINS["SOSML"], inp32, 1e-3, discretization=d).tau_ext[:, 0])[(t32 > 1.5) & (t32 < 2.0)])) for d in DISC}
print(f"In float32 the band at 1 kHz is {b32['explicit']:.3g} N explicit vs {b32['implicit']:.3g} N implicit "
      f"({b32['explicit'] / b32['implicit']:.0f}x): the implicit one is then the rounding of p / dt.")
worse = [P for P in POWERS[1:] if rows["SOSML", "implicit", 1e-3, P]["noise"] > rows["SOSML", "explicit", 1e-3, P]["noise"]]
print("With noise at 1 kHz the implicit estimate is", "noisier" if worse else "no noisier",
      f"than the explicit one at powers {worse}" if worse else "at every power tried")
held = ratio >= 10
print(f"Claim (issue 17) {'HELD' if held else 'DID NOT HOLD'}: >= 10x smaller chattering band without noise at 1 kHz.")
assert held
