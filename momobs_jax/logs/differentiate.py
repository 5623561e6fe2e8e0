"""Joint velocities from positions, for logs that carry none (KUKA FRI logs, many bags).

Three differentiators, each on a uniform grid of period ``dt`` (resample first) and each
with its error and lag stated (docs/logs.md, "Velocities"):

- :func:`central_difference`: ``(q[k+1] - q[k-1]) / (2 dt)``, one-sided first-order
  differences at the two ends. Zero lag; for ``q = sin(w t)`` it returns exactly
  ``cos(w t) sin(w dt) / dt`` (a gain ``sin(w dt) / (w dt)``: -0.16 % at 10 Hz and 1 kHz).
  Amplifies white position noise of std ``s`` to ``s / (sqrt(2) dt)``.
- :func:`savitzky_golay`: the slope of a least-squares polynomial of ``order`` over a centred
  window of ``window`` samples. Zero lag (offline: it looks ``window // 2`` samples ahead),
  exact for polynomials up to ``order``, much less noise than central differences.
- :func:`first_order`: the backward difference through a first-order low pass of cut-off
  ``cutoff`` Hz, ``v[k] = a v[k-1] + (1 - a) (q[k] - q[k-1]) / dt`` with ``a = exp(-2 pi
  cutoff dt)``. Causal (what a real-time controller sees); its lag at low frequency is
  ``a dt / (1 - a) + dt / 2`` (about ``1 / (2 pi cutoff)``), exact value from
  :func:`first_order_lag`.
"""

from __future__ import annotations

import jax
import numpy as np


def _check(q, dt, what: str):
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[:, None]
    if q.ndim != 2 or q.shape[0] < 3:
        raise ValueError(f"{what}: q must be (T, n) with T >= 3 samples, got shape {q.shape}")
    if not (isinstance(dt, (int, float, np.floating)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"{what}: dt must be a sample period in seconds > 0, got {dt!r}")
    return q


def central_difference(q, dt: float) -> np.ndarray:
    """``(T, n)`` velocities by central differences (zero lag; see the module doc)."""
    q = _check(q, dt, "central_difference")
    v = np.empty_like(q)
    v[1:-1] = (q[2:] - q[:-2]) / (2 * dt)
    v[0] = (q[1] - q[0]) / dt
    v[-1] = (q[-1] - q[-2]) / dt
    return v


def savgol_weights(window: int, order: int) -> np.ndarray:
    """Weights ``w`` (``(window,)``) such that ``sum_i w_i q[k - h + i] / dt`` is the slope
    at the centre of the least-squares polynomial of ``order`` through the window
    (``h = window // 2``): row 1 of the pseudo-inverse of the Vandermonde matrix."""
    if not (isinstance(window, int) and window >= 3 and window % 2 == 1):
        raise ValueError(f"window must be an odd integer >= 3 (samples), got {window!r}")
    if not (isinstance(order, int) and 1 <= order < window):
        raise ValueError(f"order must be an integer in [1, window), got {order!r}")
    h = window // 2
    x = np.arange(-h, h + 1, dtype=np.float64)
    V = np.vander(x, order + 1, increasing=True)
    return np.linalg.pinv(V)[1]


def savitzky_golay(q, dt: float, window: int = 15, order: int = 2) -> np.ndarray:
    """``(T, n)`` velocities: the slope of a local least-squares polynomial (zero lag, exact
    for polynomials up to ``order``). The ``window // 2`` samples at each end use the same
    polynomial evaluated off-centre (the fit of the first / last full window)."""
    q = _check(q, dt, "savitzky_golay")
    if q.shape[0] < window:
        raise ValueError(f"savitzky_golay: needs at least window = {window} samples")
    w = savgol_weights(window, order)
    h = window // 2
    T = q.shape[0]
    # centred windows as a (T - 2h, window) gather, then one matrix product per joint set
    idx = np.arange(T - window + 1)[:, None] + np.arange(window)[None, :]
    v = np.empty_like(q)
    v[h : T - h] = np.einsum("w,kwn->kn", w, q[idx]) / dt
    # the ends: derivative of the edge windows' polynomials at the edge samples
    x = np.arange(-h, h + 1, dtype=np.float64)
    V = np.vander(x, order + 1, increasing=True)
    P = np.linalg.pinv(V)  # (order+1, window): coefficients from samples
    powers = np.arange(1, order + 1)
    for edge, rows, xs in (
        (q[:window], slice(0, h), x[:h]),
        (q[-window:], slice(T - h, T), x[-h:]),
    ):
        c = P @ edge  # (order+1, n)
        D = powers[None, :] * xs[:, None] ** (powers[None, :] - 1)  # d/dx x^p at xs
        v[rows] = D @ c[1:] / dt
    return v


def first_order_coefficient(cutoff: float, dt: float) -> float:
    """``a = exp(-2 pi cutoff dt)``: the low pass's pole."""
    if not (np.isfinite(cutoff) and cutoff > 0):
        raise ValueError(f"cutoff must be a frequency in Hz > 0, got {cutoff!r}")
    return float(np.exp(-2 * np.pi * cutoff * dt))


def first_order_lag(cutoff: float, dt: float) -> float:
    """Group delay (s) at frequency 0 of :func:`first_order`: ``a dt / (1 - a) + dt / 2``
    (the low pass's ``a / (1 - a)`` samples plus half a sample of the backward difference)."""
    a = first_order_coefficient(cutoff, dt)
    return a * dt / (1 - a) + dt / 2


def first_order(q, dt: float, cutoff: float = 50.0) -> np.ndarray:
    """``(T, n)`` causal velocities: backward difference, first-order low pass at ``cutoff``
    Hz, started at the first difference (no start-up transient on a ramp). The recursion runs
    as a ``lax.scan`` in JAX's default float (float32 unless float64 is enabled)."""
    q = _check(q, dt, "first_order")
    a = first_order_coefficient(cutoff, dt)
    raw = np.diff(q, axis=0) / dt
    raw = np.concatenate([raw[:1], raw])

    def step(v, x):
        v = a * v + (1 - a) * x
        return v, v

    _, v = jax.lax.scan(step, raw[0], raw)
    return np.asarray(v, dtype=np.float64)


METHODS = {
    "central": central_difference,
    "savgol": savitzky_golay,
    "first_order": first_order,
}


def velocities(q, dt: float, method: str = "savgol", **options) -> np.ndarray:
    """Velocities by the named method (``"central"``, ``"savgol"`` or ``"first_order"``)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    return METHODS[method](q, dt, **options)


def with_velocities(log, method: str = "savgol", *, replace: bool = False, **options):
    """The log with ``qd`` derived from ``q`` by ``method`` (uniform stamps needed: resample
    first). A log that has velocities keeps them unless ``replace=True``."""
    from momobs_jax.logs.friction import uniform_dt

    if log.qd is not None and not replace:
        return log
    dt = uniform_dt(log.t, log.source or "log")
    return log._replace(qd=velocities(log.q, dt, method, **options))
