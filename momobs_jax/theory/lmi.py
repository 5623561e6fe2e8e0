r"""The certificate's linear matrix inequalities, and a batched interior-point search for them.

:mod:`momobs_jax.theory.certify` states the proof; this module holds its arithmetic. For one
joint the gains ``k = (k1, k2, k3, k4)`` and bounds ``d = (d1, d2, d3, d4)`` are first made
dimensionless (time by ``s``, ``p~`` by ``a``: ``k1 = k2 = 1``, ``k1 = 1`` for the SOSM), and
the coordinates ``zeta`` are then *balanced*: ``zeta = B zeta~`` with

    B = diag((2 k3 + 1/2)^-1/2, (k4 + 1/2)^-1/2, 1)        (SOSM: B22 = 1)

the square roots of the diagonal of the classic Lyapunov matrix ``1/2 [[4 k3 + k1^2, ...],
[., 2 k4 + k2^2, .], [., ., 2]]`` (Moreno & Osorio 2008), so that a certificate's matrix has
a diagonal of order one whatever the gain ratios (``S2 / T2^2`` or ``S1 / T1^2`` of 1e7 need
matrix entries over seven decades in unbalanced coordinates, where a fixed tolerance on the
smallest eigenvalue rejected valid certificates). A congruence by a positive diagonal keeps
every inequality's sign, so nothing is lost by it.

The search (:func:`search`) maximises ``eps`` subject to, in balanced coordinates,

    P~ - eps E >= 0,    -(B Q1m_v B) - eps E >= 0  (16 vertices v),
    -(B Q2_w B)[1:, 1:] - eps / 100 I >= 0  (4 vertices w, SOSML),   tau_v >= 0,  trace P~ = 1

(``Q1m_v`` affine in ``P`` and the S-procedure multiplier ``tau_v``) by a log-barrier method:
damped Newton steps on ``-t eps - sum log det G_i - sum log tau_v`` with ``t`` multiplied by
``mu`` every ``inner`` steps, from a strictly feasible start (any ``P`` with ``eps`` low
enough). Each multiplier ``tau_v`` enters one block only, so it is eliminated from every
Newton system (a Schur complement on a diagonal): the systems are 6 x 6 (SOSM: 3 x 3). It
runs ``jit``-compiled and vmapped over any number of joints at once, in float64.

What it returns is *checked*, never trusted: :func:`verify` recomputes every block in
float64 with numpy, bounds the rounding of that computation, and accepts only margins above
the bound (a scale-aware acceptance: no fixed tolerance).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

#: the 16 vertices of the box of ``(a1, a3, b2, b4)``: ``k -> k - sign * (d1, d3, d2, d4)``
SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
#: the vertices where ``Q2'`` is checked (it depends on ``(a3, b4)`` only)
Q2_VERTICES = np.nonzero((SIGNS[:, 0] < 0) & (SIGNS[:, 2] < 0))[0]
_M = np.zeros((3, 3))
_M[0, 1] = _M[1, 0] = 1.0  # zeta^T M zeta = 2 zeta1 zeta2 = 2 |zeta1|^3 >= 0 on trajectories
_U = np.finfo(np.float64).eps


def normalise(k, d, sosm: bool):
    """Dimensionless gains and bounds and the scalings ``(s, a)``: time ``t = s tau``,
    ``p~ = a y1``, ``sigma - tau_e = (a / s) y2`` (each ``(..., 4)`` -> ``(..., 4)``)."""
    k1, k2, k3, k4 = np.moveaxis(np.asarray(k, float), -1, 0)
    d1, d2, d3, d4 = np.moveaxis(np.asarray(d, float), -1, 0)
    s = 1.0 / k1 if sosm else 1.0 / k2
    a = (s * k1) ** 2
    kn = np.stack([s * k1 / np.sqrt(a), s * k2, s * s * k3 / a, s * s * k4], -1)
    dn = np.stack([s * d1 / np.sqrt(a), s * s * d2 / a, s * d3, s * s * d4], -1)
    return kn, dn, s, a


def balance(kn, sosm: bool, xp=np):
    """The balancing diagonal ``B`` (module docstring) of normalised gains ``(..., 4)``."""
    b1 = (2 * kn[..., 2] + 0.5) ** -0.5
    b2 = xp.ones_like(b1) if sosm else (kn[..., 3] + 0.5) ** -0.5
    return xp.stack([b1, b2, xp.ones_like(b1)], -1)


def _vertex_gains(kn, dn, xp):
    """``(..., 16, 4)``: the gains at every vertex (``k - sign * (d1, d3, d2, d4)``)."""
    dv = xp.stack([dn[..., 0], dn[..., 2], dn[..., 1], dn[..., 3]], -1)
    return kn[..., None, :] - xp.asarray(SIGNS) * dv[..., None, :]


def _a_matrices(kv, xp):
    """``A1``, ``A2`` (:mod:`momobs_jax.theory.certify`) at gains ``(..., 4)``."""
    k1, k2, k3, k4 = (kv[..., i] for i in range(4))
    z = 0 * k1
    A1 = xp.stack([xp.stack([-k1 / 2, z, z + 0.5], -1), xp.stack([z, -k1, z], -1),
                   xp.stack([-k3, z, z], -1)], -2)  # fmt: skip
    A2 = xp.stack([xp.stack([-k2 / 2, z, z], -1), xp.stack([z, -k2, z + 1], -1),
                   xp.stack([z, -k4, z], -1)], -2)  # fmt: skip
    return A1, A2


def vertex_matrices(kn, dn):
    """``(A1, A2)`` at every vertex, ``(..., 16, 3, 3)`` each (numpy)."""
    return _a_matrices(_vertex_gains(np.asarray(kn, float), np.asarray(dn, float), np), np)


def _moved(Q2, xp):
    """The part of ``|zeta1| zeta^T Q2 zeta`` that is a quadratic form on the trajectories."""
    q00, q01, q02 = Q2[..., 0, 0], Q2[..., 0, 1], Q2[..., 0, 2]
    z = 0 * q00
    return xp.stack([xp.stack([z, q00 / 2, z], -1), xp.stack([q00 / 2, 2 * q01, q02], -1),
                     xp.stack([z, q02, z], -1)], -2)  # fmt: skip


def lyapunov_blocks(kn, dn, P, tau, xp=np):
    """``(Q1m, Q2)`` of every vertex, ``(..., 16, 3, 3)`` each, for normalised gains and
    bounds ``(..., 4)``, a matrix ``P`` ``(..., 3, 3)`` and multipliers ``tau`` ``(..., 16)``:
    ``Q1m = Q1 + moved(Q2) + tau M`` with ``Qi = Ai^T P + P Ai`` (all in one basis)."""
    A1, A2 = _a_matrices(_vertex_gains(kn, dn, xp), xp)
    P = P[..., None, :, :]
    Q1 = xp.swapaxes(A1, -1, -2) @ P + P @ A1
    Q2 = xp.swapaxes(A2, -1, -2) @ P + P @ A2
    return Q1 + _moved(Q2, xp) + tau[..., None, None] * xp.asarray(_M), Q2


# -- the search ---------------------------------------------------------------------------


def _unpack(x, sosm: bool):
    """The balanced ``P~`` (trace 1), the balanced multipliers and ``eps`` of a search point
    (globals ``(P~11, P~22, P~12, P~13, P~23, eps)``, SOSM ``(P~11, P~13, eps)``)."""
    if sosm:
        p11, p13, eps = x[0], x[1], x[2]
        z = 0 * p11
        P = jnp.stack([jnp.stack([p11, z, p13]), jnp.stack([z, z, z]),
                       jnp.stack([p13, z, 1 - p11])])  # fmt: skip
        return P, eps
    p11, p22, p12, p13, p23, eps = (x[i] for i in range(6))
    P = jnp.stack([jnp.stack([p11, p12, p13]), jnp.stack([p12, p22, p23]),
                   jnp.stack([p13, p23, 1 - p11 - p22])])  # fmt: skip
    return P, eps


def _blocks(x, tau_t, kn, dn, sosm: bool):
    """Every matrix that must be positive definite at the search point ``(x, tau_t)``, as
    ``(nb, 3, 3)`` (2 x 2 blocks padded with a unit): ``P~ - eps E``, the 16 vertex blocks,
    and (SOSML) the 4 ``Q2'`` blocks."""
    b = balance(kn, sosm, jnp)
    Pt, eps = _unpack(x, sosm)
    bb = jnp.outer(b, b)
    Q1m, Q2 = lyapunov_blocks(kn, dn, Pt / bb, tau_t / (b[0] * b[1]), jnp)
    idx = np.array([0, 2]) if sosm else np.arange(3)
    eye = jnp.eye(len(idx))

    def pad(G):  # (..., m, m) -> (..., 3, 3)
        if G.shape[-1] == 3:
            return G
        out = jnp.broadcast_to(jnp.eye(3), G.shape[:-2] + (3, 3))
        return out.at[..., :2, :2].set(G)

    sel = lambda G: G[..., idx[:, None], idx[None, :]]  # noqa: E731
    parts = [pad(sel(Pt) - eps * eye)[None], pad(-sel(Q1m * bb) - eps * eye)]
    if not sosm:
        Q2b = (Q2[Q2_VERTICES] * bb)[:, 1:, 1:]
        parts.append(pad(-Q2b - eps / 100 * jnp.eye(2)))
    return jnp.concatenate(parts)


def _det3(G):
    a, b, c = G[..., 0, 0], G[..., 0, 1], G[..., 0, 2]
    d, e, f = G[..., 1, 1], G[..., 1, 2], G[..., 2, 2]
    return a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)


def _pd3(G):
    """Sylvester's criterion for symmetric 3 x 3 matrices."""
    a, b, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 1]
    return (a > 0) & (a * d - b * b > 0) & (_det3(G) > 0)


def _inv3(G):
    a, b, c = G[..., 0, 0], G[..., 0, 1], G[..., 0, 2]
    d, e, f = G[..., 1, 1], G[..., 1, 2], G[..., 2, 2]
    A, Bc, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * Bc + c * C
    rows = [jnp.stack(r, -1) for r in ((A, Bc, C), (Bc, D, E), (C, E, F))]
    return jnp.stack(rows, -2) / det[..., None, None]


def _solve_one(kn, dn, x0, tau0, sosm: bool, outer: int, inner: int, mu: float, t0: float):
    """The barrier method for one joint from the search point ``(x0, tau0)`` (its ``eps``
    lowered until every block is strictly positive definite): ``outer`` stages of ``inner``
    damped Newton steps, ``t`` from ``t0`` times ``mu`` per stage. Returns ``(x, tau_t)``."""
    ng = 3 if sosm else 6
    nt = 0 if sosm else 16
    zero_t = jnp.zeros(16)
    G0 = _blocks(jnp.zeros(ng), zero_t, kn, dn, sosm)
    Gg = jax.vmap(lambda e: _blocks(e, zero_t, kn, dn, sosm) - G0)(jnp.eye(ng))  # (ng, nb,..)
    Gg = jnp.moveaxis(Gg, 0, 1)  # (nb, ng, 3, 3)
    # each vertex block j (rows 1..16) holds -tau_t[j] M: its own multiplier's coefficient
    Mt = -jnp.asarray(_M)
    cost = jnp.zeros(ng).at[-1].set(-1.0)  # minimise -eps

    G = _blocks(x0.at[-1].set(0.0), tau0, kn, dn, sosm)
    lam = jnp.linalg.eigvalsh(G)[:, 0]
    if not sosm:  # the Q2' blocks hold eps / 100
        lam = lam.at[17:].multiply(100.0)
    x0 = x0.at[-1].set(lam.min() - 1e-3 * jnp.maximum(1.0, jnp.abs(lam.min())))

    def G_of(x, tau):
        G = G0 + jnp.einsum("k,bkij->bij", x, Gg)
        if nt:
            G = G.at[1:17].add(tau[:, None, None] * Mt)
        return G

    def value(x, tau, t):
        G = G_of(x, tau)
        ok = jnp.all(_pd3(G))
        v = t * cost @ x - jnp.sum(jnp.log(jnp.abs(_det3(G))))
        if nt:
            ok = ok & jnp.all(tau > 0)
            v = v - jnp.sum(jnp.log(jnp.abs(tau)))
        return jnp.where(ok, v, jnp.inf)

    steps = 0.5 ** jnp.arange(16)

    def newton(carry, _):
        x, tau, t = carry
        Gi = _inv3(G_of(x, tau))
        Bg = jnp.einsum("bij,bkjl->bkil", Gi, Gg)  # (nb, ng, 3, 3)
        g = t * cost - jnp.einsum("bkii->k", Bg)
        H = jnp.einsum("bkij,blji->kl", Bg, Bg)
        if nt:  # eliminate the multipliers (each in one block: a diagonal Schur complement)
            Bt = Gi[1:17] @ Mt  # (16, 3, 3)
            gt = -jnp.einsum("jii->j", Bt) - 1 / tau
            Hgt = jnp.einsum("jkab,jba->kj", Bg[1:17], Bt)  # (ng, 16)
            Htt = jnp.einsum("jab,jba->j", Bt, Bt) + 1 / tau**2
            Hs = H - (Hgt / Htt) @ Hgt.T
            rs = g - Hgt @ (gt / Htt)
            dx = -jnp.linalg.solve(Hs + 1e-13 * jnp.trace(Hs) * jnp.eye(ng), rs)
            dt = -(gt + Hgt.T @ dx) / Htt
            slope = g @ dx + gt @ dt
        else:
            dx = -jnp.linalg.solve(H + 1e-13 * jnp.trace(H) * jnp.eye(ng), g)
            dt = jnp.zeros_like(tau)
            slope = g @ dx
        f0 = value(x, tau, t)
        fs = jax.vmap(lambda al: value(x + al * dx, tau + al * dt, t))(steps)
        good = jnp.isfinite(fs) & (fs <= f0 + 0.25 * steps * slope)
        i = jnp.argmax(good)
        al = jnp.where(good[i], steps[i], 0.0)
        return (x + al * dx, tau + al * dt, t), None

    def stage(carry, _):
        (x, tau, t), _ = jax.lax.scan(newton, carry, None, length=inner)
        return (x, tau, t * mu), None

    (x, tau, _), _ = jax.lax.scan(stage, (x0, tau0, jnp.asarray(t0)), None, length=outer)
    return x, tau


@functools.lru_cache(maxsize=8)
def _compiled(sosm: bool, outer: int, inner: int, mu: float, t0: float):
    one = functools.partial(_solve_one, sosm=sosm, outer=outer, inner=inner, mu=mu, t0=t0)
    return jax.jit(jax.vmap(one))


#: the full search: ``outer`` stages of ``inner`` Newton steps, ``t`` from 1 times ``mu`` per
#: stage (to ``t = 6^16 ~ 3e12``: the margin it leaves is below 1e-10 of the best ``eps``)
SEARCH = {"outer": 16, "inner": 10, "mu": 6.0, "t0": 1.0}
#: re-centring a certificate after a small change of the gains (the tuner's step): three
#: stages of four Newton steps, ``t`` from 1e3 to 1e5 (it stops short of the best ``eps`` by
#: up to 1e-3: a little conservative, ten times cheaper than the full search)
RECENTRE = {"outer": 3, "inner": 4, "mu": 10.0, "t0": 1e3}


def _to_point(P, tau, b, sosm):
    """Normalised ``(P, tau)`` -> the balanced search point ``(x, tau_t)`` (trace 1)."""
    Pt = P * (b[:, :, None] * b[:, None, :])
    tr = np.trace(Pt, axis1=-2, axis2=-1)
    tr = np.where(np.isfinite(tr) & (tr > 0), tr, 1.0)
    Pt = Pt / tr[:, None, None]
    tau_t = tau * (b[:, 0] * b[:, 1])[:, None] / tr[:, None]
    if sosm:
        x = np.stack([Pt[:, 0, 0], Pt[:, 0, 2], np.zeros(len(b))], -1)
        return x, np.zeros_like(tau_t)
    x = np.stack([Pt[:, 0, 0], Pt[:, 1, 1], Pt[:, 0, 1], Pt[:, 0, 2], Pt[:, 1, 2],
                  np.zeros(len(b))], -1)  # fmt: skip
    return x, np.maximum(tau_t, 1e-9)


def _from_point(x, tau_t, b, sosm):
    """The balanced search point -> normalised ``(P, tau)``."""
    n = len(b)
    Pt = np.zeros((n, 3, 3))
    if sosm:
        Pt[:, 0, 0], Pt[:, 0, 2], Pt[:, 2, 0], Pt[:, 2, 2] = x[:, 0], x[:, 1], x[:, 1], 1 - x[:, 0]
        tau_t = np.zeros((n, 16))
    else:
        p11, p22, p12, p13, p23 = (x[:, i] for i in range(5))
        Pt[:] = np.stack([np.stack([p11, p12, p13], -1), np.stack([p12, p22, p23], -1),
                          np.stack([p13, p23, 1 - p11 - p22], -1)], -2)  # fmt: skip
    return Pt / (b[:, :, None] * b[:, None, :]), tau_t / (b[:, 0] * b[:, 1])[:, None]


#: the smallest batch :func:`search` compiles for, on a GPU and on a CPU: every size is a
#: compile (about a second), and on a GPU padding costs nothing (benchmarks/certify_speed.py:
#: 7 to 1,344 rows re-centre in 2.0 to 6.5 ms on an H100), while a CPU's time grows with the
#: rows (16 re-centre in about 8 ms on the 2-core development machine)
GPU_ROWS, CPU_ROWS = 256, 16


def search_device():
    """Where :func:`search` runs: the default device where it is a GPU (the batched Newton
    steps are wide and float64 is fast there), else the host's CPU (small dense systems)."""
    dev = jax.devices()[0]
    return dev if dev.platform == "gpu" else jax.devices("cpu")[0]


def search(kn, dn, sosm: bool, start=None, device=None):
    """The barrier method for ``N`` joints at once (normalised gains and bounds ``(N, 4)``):
    ``(P, tau)`` in the normalised (unbalanced) basis, ``(N, 3, 3)`` and ``(N, 16)``, for
    :func:`verify` to check. ``start``: ``(P, tau)`` of a nearby certificate (normalised for
    these gains), re-centred by a few Newton steps (:data:`RECENTRE`) instead of the full
    search (:data:`SEARCH`). Runs in float64 on ``device`` (default :func:`search_device`);
    the batch is padded to a power of two, at least ``GPU_ROWS`` or ``CPU_ROWS`` (one
    compile per size)."""
    kn, dn = np.asarray(kn, float), np.asarray(dn, float)
    n = kn.shape[0]
    b = balance(kn, sosm)
    if start is None:
        x0 = np.tile([0.5, 0.0, 0.0] if sosm else [1 / 3, 1 / 3, 0, 0, 0, 0.0], (n, 1))
        t0 = np.full((n, 16), 0.0 if sosm else 0.1)
        schedule = SEARCH
    else:
        x0, t0 = _to_point(start[0], start[1], b, sosm)
        schedule = RECENTRE
    device = device or search_device()
    least = GPU_ROWS if device.platform == "gpu" else CPU_ROWS  # one compile per size
    size = max(1 << max(n - 1, 0).bit_length(), least)
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], size - n, 0)])  # noqa: E731
    args = [pad(np.nan_to_num(a)) for a in (kn, dn, x0, t0)]
    with jax.enable_x64(True), jax.default_device(device):
        x, tau_t = _compiled(sosm, **schedule)(*args)
        x, tau_t = np.asarray(x)[:n], np.asarray(tau_t)[:n]
    return _from_point(x, tau_t, b, sosm)


# -- the check ----------------------------------------------------------------------------


def verify(kn, dn, P, tau, sosm: bool):
    """What a normalised certificate provably achieves, in float64 with a bound on the
    rounding: ``(eps_Q, lam_P, lam_max)`` per joint, ``(N,)`` each, in balanced coordinates
    -- ``eps_Q`` the smallest margin ``-lambda_max`` of the vertex blocks minus its rounding
    bound (``-inf`` where a ``Q2'`` block is not negative definite beyond its own bound),
    ``lam_P`` the smallest eigenvalue of ``P~`` minus its rounding bound, ``lam_max`` its
    largest eigenvalue. The certificate holds where ``eps_Q > 0`` and ``lam_P > 0``.

    The rounding bound of each block is ``16 u`` times the Frobenius norm of the same
    expression computed on absolute values (the standard bound on the error of sums of
    products, ``u`` the unit roundoff), plus ``4 u`` times the block's own norm (that of the
    symmetric eigensolver)."""
    kn, dn, P, tau = (np.asarray(a, float) for a in (kn, dn, P, tau))
    finite = np.all(np.isfinite(P), axis=(-2, -1)) & np.all(np.isfinite(tau), axis=-1)
    P = np.where(finite[:, None, None], (P + np.swapaxes(P, -1, -2)) / 2, np.eye(3))
    tau = np.where(finite[:, None], tau, 0.0)
    b = balance(kn, sosm)
    bb = b[:, :, None] * b[:, None, :]
    idx = np.array([0, 2]) if sosm else np.arange(3)
    sel = lambda G: G[..., idx[:, None], idx[None, :]]  # noqa: E731
    if sosm:
        P = P.copy()
        P[:, 1, :] = P[:, :, 1] = 0.0
        tau = np.zeros_like(tau)
    Q1m, Q2 = lyapunov_blocks(kn, dn, P, tau)
    # the same sums of products on absolute values (for the rounding bound)
    A1, A2 = _a_matrices(_vertex_gains(kn, dn, np), np)
    aP = np.abs(P)[:, None]
    aA1, aA2 = np.abs(A1), np.abs(A2)
    aQ2 = np.swapaxes(aA2, -1, -2) @ aP + aP @ aA2
    aQ1m = np.swapaxes(aA1, -1, -2) @ aP + aP @ aA1 + np.abs(_moved(aQ2, np)) \
        + np.abs(tau)[..., None, None] * _M  # fmt: skip

    def margin(G, aG):  # -lambda_max(G) minus the rounding bound, over the last two axes
        G, aG = sel(G * bb[:, None]), sel(aG * bb[:, None])
        bound = 16 * _U * np.linalg.norm(aG, axis=(-2, -1)) + 4 * _U * np.linalg.norm(
            G, axis=(-2, -1)
        )
        return -np.linalg.eigvalsh(G)[..., -1] - bound

    eps_Q = margin(Q1m, aQ1m).min(axis=-1)
    if not sosm:
        G2 = (Q2 * bb[:, None])[:, Q2_VERTICES, 1:, 1:]
        aG2 = (aQ2 * bb[:, None])[:, Q2_VERTICES, 1:, 1:]
        bound2 = 16 * _U * np.linalg.norm(aG2, axis=(-2, -1)) + 4 * _U * np.linalg.norm(
            G2, axis=(-2, -1)
        )
        m2 = -np.linalg.eigvalsh(G2)[..., -1] - bound2
        eps_Q = np.where(np.all(m2 > 0, axis=-1), eps_Q, -np.inf)  # Q2' < 0 strictly
    Pt = sel(P * bb)
    lam = np.linalg.eigvalsh(Pt)
    lam_P = lam[..., 0] - 16 * _U * np.linalg.norm(Pt, axis=(-2, -1))
    bad = ~finite | ~np.isfinite(eps_Q) | (tau.min(axis=-1) < 0)
    eps_Q = np.where(bad, -np.inf, eps_Q)
    return eps_Q, np.where(bad, -np.inf, lam_P), lam[..., -1]
