"""A contact particle filter over time, in the spirit of Manuelli & Tedrake's contact
particle filter (CPF: "Localizing external contact using proprioceptive sensors", IROS 2016).

Particles are candidate points (indices into a :class:`~.candidates.Candidates` set). Per
sample ``k`` (``q_k``, ``tau_k``):

1. *motion*: each particle moves to one of its ``K`` nearest candidates on the same link
   with probability ``move``, and with probability ``jump`` to a candidate drawn from this
   sample's own fit (``exp(-r^2 / (2 sigma^2))`` over all candidates, ``r`` the per-sample
   residual of :func:`~.localize.localize`; a data-driven re-seeding, so that a filter that
   started on a weak signal or locked onto the wrong link recovers);
2. *measurement*: the particle's force is the damped least squares of ``J_i^T f = tau_i``
   over the samples so far, each weighted by ``lambda^(k - i)`` (``lambda = exp(-1 /
   memory)``, ``memory`` in samples; ``memory = 0``: this sample alone, the CPF's per-sample
   solve and :func:`~.localize.localize`'s), kept in the push cone; its residual ``r_k =
   |J_k^T f - tau_k|`` weighs it, ``w <- w exp(-r_k^2 / (2 sigma^2))``;
3. *resampling* (systematic) when the effective sample size falls below half the particles.

The memory is what single samples cannot give: on a link whose chain has fewer than 5
joints, every candidate explains one sample's ``n_b < 5`` torques with some force; a force
held while the arm moves must explain them all with one vector, and only the right point
does (the CPF's per-sample QP, ``memory = 0``, has only the cone to tell them apart). The
force is kept in the link's frame (a contact that moves and turns with the link, as
:mod:`.scenarios` draws them); a force fixed in the world is followed through the
forgetting.

The filter is a pair of pure functions (:func:`init`, :func:`step`) over
:class:`FilterState`; :func:`run` scans ``step`` over a trajectory (jit it, ``vmap`` it
over seeds); :func:`track` is the checked, compiled edge.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from momobs_jax.contact._common import (
    Setup,
    _cone,
    body_names,
    cached,
    candidate_forces,
    check_samples,
)
from momobs_jax.contact._kinematics import kinematics, point_jacobians, solve_sym3
from momobs_jax.contact.candidates import Candidates, contact_candidates
from momobs_jax.robots.robot import Robot


class FilterParams(NamedTuple):
    """The filter's parameters (each a number or a traced scalar: ``vmap``/``grad``-able).

    Attributes:
      sigma: the residual's scale in the weights (N·m): about the estimate's error.
      memory: the force's forgetting time constant (samples; 0: each sample alone).
      penalty: per sample, the log-weight cost of each joint in a link's chain (a prior for
        the proximal link that explains the torques with fewer joints, against distal links
        that fit the noise on joints a proximal contact leaves at 0; 0: none).
      move: per-sample probability of moving to a neighbouring candidate.
      jump: per-sample probability of a jump to a candidate drawn from the sample's fit.
      friction: the push cone's coefficient.
      damping: the least squares' damping, relative to ``trace(A) / 3``.
    """

    sigma: float | jax.Array = 0.1
    memory: float | jax.Array = 50.0
    penalty: float | jax.Array = 0.0
    move: float | jax.Array = 0.2
    jump: float | jax.Array = 0.05
    friction: float | jax.Array = 0.5
    damping: float | jax.Array = 1e-6


class FilterState(NamedTuple):
    """``P`` particles: ``candidate`` ``(P,)`` their candidates' indices, ``log_w``
    ``(P,)`` normalised log weights, ``info`` ``(P, 3, 3)`` and ``vec`` ``(P, 3)`` the
    discounted sums of ``G^T G`` and ``G^T tau`` (``G = J^T R_b``: the force's least
    squares in the link's frame), ``key`` the PRNG key."""

    candidate: jax.Array
    log_w: jax.Array
    info: jax.Array
    vec: jax.Array
    key: jax.Array


class FilterOut(NamedTuple):
    """Per sample: ``candidate`` the candidate carrying the most weight (the estimate), ``point``
    ``(3,)`` it in the world (m), ``force`` ``(3,)`` its heaviest particle's force (N),
    ``residual`` that particle's ``r_k`` (N·m), ``spread`` the weighted RMS distance of the
    particles from ``point`` (m), ``ess`` the effective sample size before resampling."""

    candidate: jax.Array
    point: jax.Array
    force: jax.Array
    residual: jax.Array
    spread: jax.Array
    ess: jax.Array


class Tables(NamedTuple):
    """Static per candidate set: the :class:`~.localize.Setup` and ``neighbours`` ``(C, K)``,
    each candidate's ``K`` nearest on the same link (itself first)."""

    setup: Setup
    neighbours: np.ndarray


def neighbours(cand: Candidates, k: int = 8) -> np.ndarray:
    """``(C, k)`` each candidate's ``k`` nearest candidates on its own link (itself first;
    repeated where a link has fewer than ``k``), by distance in the link's frame."""
    out = np.zeros((len(cand.body), k), int)
    for b in np.unique(cand.body):
        ids = np.nonzero(cand.body == b)[0]
        p = cand.point[ids]
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        if order.shape[1] < k:
            order = np.pad(order, ((0, 0), (0, k - order.shape[1])), mode="edge")
        out[ids] = ids[order]
    return out


def _world(s: Setup, d, index):
    b = jnp.asarray(s.body)[index]
    R = d.xmat[b]
    x = d.xpos[b] + jnp.einsum("pij,pj->pi", R, jnp.asarray(s.point)[index])
    nu = jnp.einsum("pij,pj->pi", R, jnp.asarray(s.normal)[index])
    return b, x, nu


def _logits(s: Setup, params: FilterParams, d, tau):
    """``-r^2 / (2 sigma^2)`` of every candidate at one sample (``r`` localize's residual)."""
    b, x, nu = _world(s, d, jnp.arange(len(s.body)))
    J = point_jacobians(s.chain, d, b, x)
    _, r = candidate_forces(J, tau, nu, params.friction, params.damping)
    return -0.5 * (jnp.where(jnp.isfinite(r), r, 1e9) / params.sigma) ** 2


def _draw(key, logits, k: int):
    """``k`` indices drawn in proportion to ``exp(logits)`` by the inverse CDF (``O(C + k
    log C)``; ``random.categorical``'s Gumbel trick draws ``k x C`` numbers)."""
    cdf = jnp.cumsum(jnp.exp(logits - jnp.max(logits)))
    u = jax.random.uniform(key, (k,), dtype=cdf.dtype) * cdf[-1]
    return jnp.clip(jnp.searchsorted(cdf, u), 0, logits.shape[0] - 1)


def init(tables: Tables, params: FilterParams, q0, tau0, key, particles: int) -> FilterState:
    """``particles`` particles drawn over all candidates in proportion to their weight at
    the first sample (``exp(-r^2 / (2 sigma^2))``, ``r`` :func:`~.localize.localize`'s
    residual), no force history."""
    s = tables.setup
    logits = _logits(s, params, kinematics(s.model, q0), tau0)
    key, sub = jax.random.split(key)
    index = _draw(sub, logits, particles)
    dtype = logits.dtype
    return FilterState(index, jnp.full(particles, -jnp.log(particles), dtype),
                       jnp.zeros((particles, 3, 3), dtype), jnp.zeros((particles, 3), dtype),
                       key)  # fmt: skip


def _systematic(key, log_w):
    """Systematic resampling: ``P`` indices, particle ``i`` about ``P w_i`` times."""
    P = log_w.shape[0]
    u = (jax.random.uniform(key, dtype=log_w.dtype) + jnp.arange(P, dtype=log_w.dtype)) / P
    cdf = jnp.cumsum(jnp.exp(log_w))
    return jnp.clip(jnp.searchsorted(cdf, u * cdf[-1]), 0, P - 1)


def step(tables: Tables, params: FilterParams, state: FilterState, q, tau):
    """One sample: motion, measurement, resampling (module docstring).

    Returns ``(state, FilterOut)``."""
    s = tables.setup
    P, C = state.candidate.shape[0], len(s.body)
    key, k_move, k_nb, k_jump, k_res = jax.random.split(state.key, 5)
    # 1. motion; the jumps drawn from this sample's own fit over all candidates (the
    # likelihood of localize's per-sample solve): a data-driven re-seeding, which keeps the
    # filter from doing worse than single samples when it started on a weak signal
    d = kinematics(s.model, q)
    u = jax.random.uniform(k_move, (P,))
    nb = jnp.asarray(tables.neighbours)[
        state.candidate, jax.random.randint(k_nb, (P,), 0, tables.neighbours.shape[1])
    ]
    jump = u > 1.0 - params.jump
    index = jnp.where(u < params.move, nb, state.candidate)
    index = jnp.where(jump, _draw(k_jump, _logits(s, params, d, tau), P), index)
    # a jump starts without force history and at the least weight: it must earn its weight
    # over the next samples (at its own weight, on a proximal link it would fit this one
    # sample exactly and outweigh the particles that explain the whole history)
    info = jnp.where(jump[:, None, None], 0.0, state.info)
    vec = jnp.where(jump[:, None], 0.0, state.vec)
    prior_w = jnp.where(jump, jnp.min(state.log_w), state.log_w)
    # 2. measurement: the discounted least squares of the force, in the cone
    b, x, _ = _world(s, d, index)
    R = d.xmat[b]  # (P, 3, 3)
    J = point_jacobians(s.chain, d, b, x)  # (P, n, 3), world force
    G = jnp.einsum("pni,pij->pnj", J, R)  # the same for the force in the link's frame
    tau = tau.astype(J.dtype)
    lam = jnp.where(params.memory > 0, jnp.exp(-1.0 / jnp.maximum(params.memory, 1e-30)), 0.0)
    info = lam * info + jnp.einsum("pni,pnj->pij", G, G)
    vec = lam * vec + jnp.einsum("pni,n->pi", G, tau)
    scale = jnp.trace(info, axis1=1, axis2=2)[:, None, None] / 3.0 + 1e-12
    f = solve_sym3(info + params.damping * scale * jnp.eye(3, dtype=J.dtype), vec)
    f = jax.vmap(_cone, in_axes=(0, 0, None))(f, jnp.asarray(s.normal)[index], params.friction)
    r = jnp.linalg.norm(jnp.einsum("pni,pi->pn", G, f) - tau, axis=1)
    f = jnp.einsum("pij,pj->pi", R, f)  # (world)
    r = jnp.where(jnp.isfinite(r), r, 1e9)
    joints = jnp.asarray(s.chain.mask.sum(axis=1))[jnp.asarray(s.body)[index]]
    log_w = prior_w - 0.5 * (r / params.sigma) ** 2 - params.penalty * joints
    log_w = log_w - jax.nn.logsumexp(log_w)
    w = jnp.exp(log_w)
    # the estimate: the candidate carrying the most weight, its heaviest particle
    mass = jax.ops.segment_sum(w, index, num_segments=C)
    best = jnp.argmax(mass)
    heaviest = jnp.argmax(jnp.where(index == best, w, -1.0))
    spread = jnp.sqrt(jnp.sum(w * jnp.sum((x - x[heaviest]) ** 2, axis=1)))
    ess = 1.0 / jnp.sum(w**2)
    out = FilterOut(best, x[heaviest], f[heaviest], r[heaviest], spread, ess)
    # 3. resampling, when the weights have degenerated
    pick = _systematic(k_res, log_w)
    again = ess < P / 2
    pick = jnp.where(again, pick, jnp.arange(P))
    log_w = jnp.where(again, -jnp.log(P).astype(log_w.dtype), log_w[pick])
    return FilterState(index[pick], log_w, info[pick], vec[pick], key), out


def run(tables: Tables, params: FilterParams, q, tau, key, particles: int) -> FilterOut:
    """:func:`init` on the first sample, then :func:`step` over all ``(T, n)`` samples
    (``lax.scan``). Pure: ``jit`` it with ``tables`` and ``particles`` closed over, ``vmap``
    it over ``q``, ``tau``, ``key`` (seeds) and ``params``."""
    state = init(tables, params, q[0], tau[0], key, particles)

    def body(st, x):
        return step(tables, params, st, *x)

    return jax.lax.scan(body, state, (q, tau))[1]


def _tables(s: Setup, cand: Candidates, k: int) -> Tables:
    return Tables(s, neighbours(cand, k))


def filter_program(robot: Robot, cand: Candidates, particles: int = 256, k: int = 8):
    """The compiled :func:`run` over a batch: ``fn(params, q (B, T, n), tau (B, T, n), keys
    (B, 2)) -> FilterOut`` with leading ``(B, T)``; ``params`` shared (one compile per
    shape)."""

    def build(s: Setup):
        tables = _tables(s, cand, k)

        def one(params, q, tau, key):
            return run(tables, params, q, tau, key, particles)

        return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))

    return cached(robot, cand, f"filter-{particles}-{k}", build)


class Track(NamedTuple):
    """:func:`track`'s result per sample (leading axes of ``q``): ``link`` names, ``body``
    ids, ``point`` ``(..., 3)`` world (m), ``force`` ``(..., 3)`` world (N), ``residual``
    (N·m), ``spread`` (m), ``ess``, and ``candidate`` the candidate's index."""

    link: np.ndarray
    body: np.ndarray
    point: np.ndarray
    force: np.ndarray
    residual: np.ndarray
    spread: np.ndarray
    ess: np.ndarray
    candidate: np.ndarray


#: the default parameters
DEFAULT_PARAMS = FilterParams()


def track(robot: Robot, q, tau_ext, params: FilterParams = DEFAULT_PARAMS, *, key=None,
          particles: int = 256, candidates: Candidates | None = None,
          spacing: float = 0.01) -> Track:  # fmt: skip
    """The contact filtered over a trajectory (module docstring).

    Args:
      robot: the robot.
      q, tau_ext: ``(T, n)`` one trajectory, or ``(B, T, n)`` a batch (seeds): positions and
        estimated external torques, over the contact (samples while it is held).
      params: :class:`FilterParams`.
      key: a PRNG key (default ``PRNGKey(0)``); a batch uses ``fold_in(key, b)``.
      particles: how many (>= 1).
      candidates, spacing: as for :func:`~.localize.localize`.

    Raises:
      ValueError: shapes, NaN, a bad parameter (naming it).
    """
    q, tau = np.asarray(q, float), np.asarray(tau_ext, float)
    if q.ndim not in (2, 3) or q.shape != tau.shape:
        raise ValueError(f"q and tau_ext must both be (T, {robot.nv}) or (B, T, {robot.nv}); "
                         f"got {q.shape} and {tau.shape}")  # fmt: skip
    check_samples(robot, q.reshape(-1, q.shape[-1]), tau.reshape(-1, tau.shape[-1]),
                  float(params.friction), float(params.damping))  # fmt: skip
    for name in ("sigma",):
        if not float(getattr(params, name)) > 0:
            raise ValueError(f"params.{name} must be > 0, got {getattr(params, name)!r}")
    if not float(params.memory) >= 0:
        raise ValueError(f"params.memory must be >= 0 samples, got {params.memory!r}")
    for name in ("move", "jump"):
        if not 0 <= float(getattr(params, name)) <= 1:
            raise ValueError(f"params.{name} must be a probability in [0, 1], got "
                             f"{getattr(params, name)!r}")  # fmt: skip
    if not isinstance(particles, int) or isinstance(particles, bool) or particles < 1:
        raise ValueError(f"particles must be a whole number >= 1, got {particles!r}")
    single = q.ndim == 2
    q3, tau3 = (q[None], tau[None]) if single else (q, tau)
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(q3.shape[0]))
    cand = candidates if candidates is not None else contact_candidates(robot, spacing)
    fn = filter_program(robot, cand, particles)
    params = FilterParams(*(jnp.asarray(p, jnp.result_type(float)) for p in params))
    out = jax.tree.map(np.asarray, fn(params, jnp.asarray(q3), jnp.asarray(tau3), keys))
    body = cand.body[out.candidate]
    res = Track(body_names(robot, body), body, out.point, out.force, out.residual, out.spread,
                out.ess, out.candidate)  # fmt: skip
    return jax.tree.map(lambda a: a[0], res) if single else res
