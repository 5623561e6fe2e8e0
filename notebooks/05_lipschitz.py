# %% [markdown]
# # 5. Lipschitz bounds and Theorem 1's region
#
# (a) The empirical tracking region over (L, S1): an SOSML (and the SOSM, its nonlinear part
# alone) observing a sinusoidal τ_e of slope L, without noise. (b) The empirical convergence
# region over (T1, S1) and over (T2, S2), from a vmapped Monte Carlo of initial errors
# (p̃_0, σ_0 − τ_e,0) under a τ_e of slope L, against Theorem 1's sufficient region for the
# same δ = (0, L, 0, 0): the unit-consistent (corrected) form, the form as printed, and the
# searched Lyapunov certificate `certify`. **Claim tested**: 5 (an SOSML tracks a τ_e whose
# slope stays below what S1 was designed for; above it, it loses it); and how conservative
# Theorem 1 is, and how much of the empirical region a searched certificate recovers.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import momobs_jax as mo

SMALL = os.environ.get("MOMOBS_NOTEBOOK_SIZE", "full") == "small"
NG, NIC = (6, 8) if SMALL else (16, 32)
dt, A = 1e-3, 5.0
t = np.arange(2500) * dt
robot = mo.point_mass(1.0)


def sine_inputs(L):
    """Observer inputs of the point mass under A sin(2 pi f t) with slope L = 2 pi f A."""
    tau_e = A * np.sin(L / A * t)
    qd = np.concatenate([[0.0], np.cumsum(tau_e[:-1]) * dt])[:, None]
    return robot.observer_input(np.zeros_like(qd), qd, np.zeros_like(qd)), jnp.asarray(tau_e)


# %% [markdown]
# ## (a) Tracking region over (L, S1)
# Tracked: RMSE after 1 s below 5 % of the amplitude.

# %%
Ls = np.geomspace(5, 400, NG)
S1s = np.geomspace(5, 800, NG)


def rmse_grid(linear):
    out = np.zeros((NG, NG))
    for i, L in enumerate(Ls):
        inputs, truth = sine_inputs(L)

        def one(s1):
            g = mo.SOSMLGains(s1, 1.6 * jnp.sqrt(s1), 1600.0 * linear + 1e-9, 80.0 * linear + 1e-9)
            est = mo.observe(g, inputs, dt).tau_ext[:, 0]
            return jnp.sqrt(jnp.mean(jnp.where(t > 1.0, est - truth, 0.0) ** 2) / jnp.mean(t > 1.0))

        out[i] = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(S1s)))
    return out / A


rel_sosml, rel_sosm = rmse_grid(1.0), rmse_grid(0.0)
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
for ax, rel, name in ((axes[0], rel_sosm, "SOSM (no linear part)"), (axes[1], rel_sosml, "SOSML (S2 = 1600, T2 = 80)")):
    im = ax.pcolormesh(S1s, Ls, rel < 0.05, shading="nearest", cmap="Greens", vmin=0, vmax=1.5)
    ax.plot(S1s, S1s, "k--", label="L = S1")
    ax.set(xscale="log", yscale="log", xlabel="S1 [1/s²]", ylabel="slope L of tau_e [N/s]", title=f"{name}: tracked (green)")
    ax.legend()
plt.show()

# %%
def boundary_ratio(rel):
    """Per L, the smallest S1 that tracks, divided by L."""
    ratios = []
    for i, L in enumerate(Ls):
        ok = np.nonzero(rel[i] < 0.05)[0]
        if ok.size:
            ratios.append(S1s[ok[0]] / L)
    return np.array(ratios)


r_sosm, r_sosml = boundary_ratio(rel_sosm), boundary_ratio(rel_sosml)
print("SOSM : smallest tracking S1 / L per L =", np.round(r_sosm, 2))
print("SOSML: smallest tracking S1 / L per L =", np.round(r_sosml, 2))

# %% [markdown]
# ## (b) Convergence region against Theorem 1
# Error dynamics started from random (p̃_0, σ_0 − τ_e,0) in [−1, 1] N·s × [−20, 20] N; a grid
# point converges if every start ends (last 0.3 s) within 0.05 N·s and 5 S1 dt + 0.05 N.

# %%
L = 10.0
inputs, truth = sine_inputs(L)
delta = mo.Delta(0.0, L, 0.0, 0.0)
rng = np.random.default_rng(0)
x10 = jnp.asarray(rng.uniform(-1, 1, NIC))
x20 = jnp.asarray(rng.uniform(-20, 20, NIC))
last = t > t[-1] - 0.3


def converges(g):
    def one(e1, e2):
        def init(gains, first):
            s = mo.SLIDING_MODE.init(gains, first)
            return s._replace(p_hat=s.p_hat + e1, sigma=s.sigma + e2 + truth[0])

        est = mo.rollout(mo.Observer(init, mo.SLIDING_MODE.step), jax.tree.map(lambda x: jnp.full(1, x), g), inputs, dt)
        x1 = jnp.abs(est.p_hat[:, 0] - inputs.p[:, 0])
        x2 = jnp.abs(est.tau_ext[:, 0] - truth)
        return jnp.all(jnp.where(last, (x1 < 0.05) & (x2 < 5 * g.S1 * dt + 0.05), True))

    return jnp.all(jax.vmap(one)(x10, x20))


def region(make):
    """Empirical (Monte Carlo, 1 kHz) map over a grid of two gains, and the three sufficient
    conditions for the same delta: corrected Theorem 1, printed Theorem 1, the certificate."""
    a, b = np.meshgrid(*make.axes, indexing="ij")
    g = make(jnp.asarray(a.ravel()), jnp.asarray(b.ravel()))
    emp = np.asarray(jax.jit(jax.vmap(converges))(g)).reshape(a.shape)
    thm = np.asarray(mo.theorem1(g, delta).ok).reshape(a.shape)
    printed = np.asarray(mo.theorem1(g, delta, form="printed").ok).reshape(a.shape)
    cert = mo.certify(jax.tree.map(np.asarray, g), delta).ok.reshape(a.shape)
    return {"empirical": emp, "corrected": thm, "printed": printed, "certificate": cert}


def t1_s1(T1, S1):
    return mo.SOSMLGains(S1, T1, jnp.full_like(S1, 400.0), jnp.full_like(S1, 10.0))


t1_s1.axes = (np.geomspace(1, 60, NG), np.geomspace(5, 2000, NG))
t1_s1.labels = ("T1 [N^1/2 s^-1/2]", "S1 [N/s]")


def t2_s2(T2, S2):
    return mo.SOSMLGains(jnp.full_like(T2, 300.0), jnp.full_like(T2, 17.9), S2, T2)


t2_s2.axes = (np.geomspace(1, 150, NG), np.geomspace(10, 3e5, NG))
t2_s2.labels = ("T2 [1/s]", "S2 [1/s²]")
maps = {"(T1, S1), T2 = 10, S2 = 400": (t1_s1, region(t1_s1)), "(T2, S2), T1 = 17.9, S1 = 300": (t2_s2, region(t2_s2))}

fig, axes = plt.subplots(1, 2, figsize=(12, 5))
for ax, (name, (make, r)) in zip(axes, maps.items(), strict=True):
    xa, ya = make.axes
    GA, GB = np.meshgrid(xa, ya, indexing="ij")
    ax.pcolormesh(ya, xa, r["empirical"], shading="nearest", cmap="Blues", vmin=0, vmax=2.5)
    ax.plot([], [], "s", color="#9ecae1", ms=10, label="converged at 1 kHz (empirical)")
    ax.plot(GB[r["certificate"]], GA[r["certificate"]], "o", mfc="none", mec="darkorange", ms=9, mew=1.6, label="certify (searched Lyapunov)")
    ax.plot(GB[r["corrected"]], GA[r["corrected"]], "+", color="k", ms=9, mew=1.6, label="Theorem 1, corrected")
    ax.plot(GB[r["printed"]], GA[r["printed"]], "x", color="crimson", ms=6, mew=1.2, label="Theorem 1, as printed")
    ax.set(xscale="log", yscale="log", title=name, xlabel=make.labels[1], ylabel=make.labels[0])
axes[0].plot([80, 20], [17.9, 8.9], "r*", ms=13, label="paper sets 1, 2")
axes[1].plot([1600, 64], [80, 16], "r*", ms=13, label="paper sets 1, 2")
axes[0].legend(loc="lower right", fontsize=7)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## What this notebook found

# %%
def converges_fine(g):
    """The same starts and tau_e, the error dynamics (8) integrated at dt = 1e-5 s, or finer
    where explicit Euler's band would pass the tolerance: it grows like max(S1, T1^2) dt for
    stiff gains and like 2 S1^1.5 dt / T1 for lightly damped ones (S1 >> T1^2; measured 8 S1
    dt at S1 / T1^2 = 15, 19 S1 dt at 77). Is a point that fails at 1 kHz a discretisation
    effect (it converges here) or not?"""
    S1, T1 = float(g.S1), float(g.T1)
    dt_fine = min(1e-5, 5e-3 / max(S1, T1**2), 1e-2 * T1 / S1**1.5)
    n = int(round(t[-1] / dt_fine)) + 1
    keep = int(round(0.3 / dt_fine))

    def one(e1, e2):
        def step(x, k):
            x1, x2 = x
            rho2 = -L * jnp.cos(L / A * k * dt_fine)  # -d/dt tau_e
            dx1 = -g.T1 * jnp.sqrt(jnp.abs(x1)) * jnp.sign(x1) - g.T2 * x1 + x2
            dx2 = -g.S1 * jnp.sign(x1) - g.S2 * x1 + rho2
            x = (x1 + dt_fine * dx1, x2 + dt_fine * dx2)
            return x, jnp.where(k >= n - keep, (jnp.abs(x[0]) < 0.05) & (jnp.abs(x[1]) < 5 * g.S1 * dt_fine + 0.05), True)

        return jnp.all(jax.lax.scan(step, (e1, e2), jnp.arange(n))[1])

    return bool(jnp.all(jax.jit(jax.vmap(one))(x10, x20)))


shares = {}
for name, (make, r) in maps.items():
    emp = r["empirical"]
    a, b = np.meshgrid(*make.axes, indexing="ij")
    print(f"{name}: {emp.sum()} of {emp.size} grid points converged empirically (1 kHz, 2.5 s).")
    for key in ("corrected", "printed", "certificate"):
        c = r[key]
        shares[name, key] = (emp & c).sum() / max(emp.sum(), 1)
        print(f"   {key:12s} certifies {c.sum():3d}; covers {100 * shares[name, key]:.0f} % of the empirical region")
        missed = [(float(x), float(y)) for x, y in zip(a[c & ~emp], b[c & ~emp], strict=True)]
        if missed and key != "printed":
            rows = []
            for x, y in missed:
                gxy = make(jnp.asarray(x), jnp.asarray(y))
                t_bound = float(np.max(mo.certify(jax.tree.map(np.asarray, gxy), delta).settling_time(np.asarray(x10), np.asarray(x20))))
                rows.append((round(x, 1), round(y, 1), converges_fine(gxy), round(t_bound, 2)))
            n_fine = sum(1 for r in rows if r[2])
            n_slow = sum(1 for r in rows if not r[2] and r[3] > t[-1] - 0.3)
            print(f"      certified but not converged at 1 kHz: {len(missed)}: {n_fine} converge at dt <= 1e-5 s"
                  f" (discretisation), {n_slow} more have a certified settling time beyond the 2.2 s window")
            print(f"      (gain pair, converged at dt <= 1e-5 s?, certified settling-time bound over the starts [s]): {rows}")
            # a failure at 1e-5 s is explained only if the proof allows more time than the 2.2 s window
            shares[name, key + " unexplained"] = sum(1 for r in rows if not r[2] and r[3] <= t[-1] - 0.3)
    lost = r["corrected"] & ~r["certificate"]
    print(f"   corrected-Theorem-1 points the certificate misses: {int(lost.sum())}")
    assert not lost.any()
paper = {s: (bool(mo.theorem1(mo.PAPER_GAINS[s]["SOSML"], delta).ok), bool(mo.certify(mo.PAPER_GAINS[s]["SOSML"], delta).ok)) for s in (1, 2)}
print(f"Paper sets for L = {L:g}, (Theorem 1 corrected, certify): {paper} -- Theorem 1: both have p1 < p2 (so (4) is void) and fail (6)")
ratio = min(shares[n, "certificate"] / max(shares[n, "corrected"], 1e-9) for n in maps)
print(f"The certificate covers {ratio:.1f}x (at least) the corrected theorem's share of the empirical region"
      f" (at most {min(1 / max(shares[n, 'corrected'], 1e-9) for n in maps):.1f}x is possible: a share cannot pass 100 %).")
unexplained = {k: v for k, v in shares.items() if "unexplained" in k[1] and v}
print("Certified points that miss at 1 kHz converge at dt <= 1e-5 s (explicit Euler at 1 kHz: instability or chatter"
      " past the tolerance), or their certified settling time exceeds the 2.2 s the check allows (lightly damped"
      " S1 >> T1^2: finite but slow); unexplained:", unexplained or "none")
assert not unexplained
held = r_sosm.size > 0 and np.all(r_sosm >= 0.5) and np.all(r_sosm <= 4)
print(f"Claim 5 {'HELD' if held else 'DID NOT HOLD'}: the smallest S1 that tracks a sine of slope L "
      f"is {r_sosm.min():.2f}..{r_sosm.max():.2f} x L for the SOSM and "
      f"{r_sosml.min():.2f}..{r_sosml.max():.2f} x L for the SOSML with the paper's linear part; "
      "below that the estimate loses the signal.")
assert held
