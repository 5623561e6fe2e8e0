"""Torque-sensor offsets re-estimated online while the robot is known to be free, for a
deployed observer (docs/export.md, "Offsets online").

:class:`OffsetTracker` is :func:`momobs_jax.logs.offsets_update`'s recursion per sample in
numpy, for a real-time loop beside :class:`~momobs_jax.export.OnlineObserver`: while a
``free`` flag holds on two consecutive samples it accumulates the momentum balance the model
leaves unexplained,

    num_k = lam num_{k-1} + (p_k - p_{k-1} - dt (tau'_{k-1} + beta_{k-1}))
    den_k = lam den_{k-1} + dt

with ``tau'`` the known torque less the deployment's viscous and Coulomb compensation (not
its offsets: those are what is estimated), and its :attr:`~OffsetTracker.offset` is
``-num / den`` in the runtime's sign, ready for :meth:`OnlineObserver.set_offsets`.
``lam = 1`` is the mean over every free sample so far; ``lam = exp(-dt / horizon)`` follows a
drifting bias over ``horizon`` seconds.
"""

from __future__ import annotations

import math

import numpy as np

from momobs_jax.export.deploy import ExportError, ObserverFriction


class OffsetTracker:
    """Online offsets for an ``n``-joint deployment at period ``dt`` (module doc).

    Args:
      n: joints.
      dt: the sample period (s), > 0.
      horizon: the exponential window (s); None: a running mean over every free sample.
      friction: the deployment's :class:`ObserverFriction` (its viscous and Coulomb parts
        are taken off the known torque; its offsets are not), or None.

    Example:
      >>> import numpy as np
      >>> tr = OffsetTracker(1, dt=1e-3)
      >>> for k in range(3):  # p grows by dt * 0.5 more than tau + beta explains
      ...     _ = tr.update([0.0], [0.0], [5e-4 * k], free=True)
      >>> tr.offset.round(12).tolist(), tr.free_time
      ([-0.5], 0.002)
    """

    def __init__(self, n: int, dt: float, *, horizon: float | None = None,
                 friction: ObserverFriction | None = None):  # fmt: skip
        if not (isinstance(n, int) and n >= 1):
            raise ExportError(f"n must be a joint count >= 1, got {n!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ExportError(f"dt must be a sample period > 0 (s), got {dt!r}")
        if horizon is not None and not (isinstance(horizon, (int, float)) and horizon > 0):
            raise ExportError(f"horizon must be > 0 s (or None: a running mean), got {horizon!r}")
        self.n, self.dt = n, float(dt)
        self.forget = 1.0 if horizon is None else math.exp(-dt / horizon)
        self.friction = friction
        self.reset()

    @classmethod
    def for_observer(cls, observer, *, horizon: float | None = None) -> OffsetTracker:
        """A tracker for an :class:`~momobs_jax.export.OnlineObserver`'s deployment."""
        dep = observer.deployment
        return cls(dep.n, dep.dt, horizon=horizon, friction=dep.friction)

    def reset(self) -> None:
        """Forget everything: no free sample seen."""
        self._num = np.zeros(self.n)
        self._den = 0.0
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (p, tau' + beta) if free

    @property
    def free_time(self) -> float:
        """The (forgetting-weighted) free time behind the estimate, s; 0: none yet."""
        return self._den

    @property
    def offset(self) -> np.ndarray:
        """The offsets in the runtime's sign (``ObserverFriction.offset``), ``(n,)``; zeros
        before any free step."""
        return -self._num / self._den if self._den > 0 else np.zeros(self.n)

    def _vector(self, name: str, x) -> np.ndarray:
        a = np.asarray(x, np.float64).reshape(-1)
        if a.shape != (self.n,):
            raise ExportError(f"{name} must hold {self.n} values (one per joint), got {a.size}")
        if not np.all(np.isfinite(a)):
            raise ExportError(f"{name} must be finite, got {a.tolist()}")
        return a

    def update(self, tau, beta, p, qd=None, *, free: bool) -> np.ndarray:
        """Take one sample (each ``(n,)``: the known torque as given to the observer, beta,
        p; ``qd`` where the friction has viscous or Coulomb parts) and whether the robot is
        known to be contact-free now; the current :attr:`offset`."""
        tau, beta, p = (self._vector(k, v) for k, v in (("tau", tau), ("beta", beta), ("p", p)))
        fr = self.friction
        if fr is not None and (np.any(fr.viscous) or np.any(fr.coulomb)):
            if qd is None:
                raise ExportError("the friction's viscous and Coulomb parts need qd")
            v = self._vector("qd", qd)
            tau = tau - (np.asarray(fr.viscous) * v + np.asarray(fr.coulomb) *
                         np.tanh(v / np.asarray(fr.v_c)))  # fmt: skip
        if free and self._last is not None:
            p0, drive0 = self._last
            self._num = self.forget * self._num + (p - p0 - self.dt * drive0)
            self._den = self.forget * self._den + self.dt
        self._last = (p, tau + beta) if free else None
        return self.offset
