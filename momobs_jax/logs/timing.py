"""Time stamps of a real log: jitter, gaps, repeated stamps; resampling to a uniform dt.

The observers run at one sample period ``dt`` (explicit or implicit Euler, docs/observers.md),
so a log is brought onto the grid ``t0 + k dt`` first (docs/logs.md, "Time stamps"):

- repeated stamps (``t[k+1] == t[k]``, a logger writing the same state twice) are dropped,
  the first row kept; time going backwards is refused (:func:`check_time`);
- ``q``, ``tau`` and the log's own estimate are interpolated linearly in time; ``qd`` too
  when the log has it (interpolating the logged velocity keeps its noise level; re-deriving
  it from the interpolated positions is :func:`momobs_jax.logs.with_velocities`);
- a gap (a step longer than ``gap_factor`` times the nominal ``dt``) is refused by default:
  interpolating across it invents a motion the robot did not make, and the observer would see
  its momentum jump. ``gaps="longest"`` keeps the longest gap-free stretch instead;
  ``gaps="interpolate"`` bridges them anyway (the report lists them, and the samples inside are
  flagged in :attr:`Resampled.filled`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from momobs_jax.logs.joint_log import Fix, JointLog, LogError, check_time


class TimingReport(NamedTuple):
    """What the time stamps of a log look like.

    Attributes:
      samples: rows of the log.
      duration: ``t[-1] - t[0]`` (s).
      dt: nominal sample period: the mean of the positive steps that are not gaps (s).
      rate: ``1 / dt`` (Hz).
      jitter_std: standard deviation of the positive steps that are not gaps, minus ``dt`` (s).
      jitter_max: largest ``|step - dt|`` over those steps (s).
      duplicates: repeated stamps (steps of exactly 0).
      backwards: steps < 0 (time going backwards).
      gaps: ``(start time, length)`` of every step longer than ``gap_factor * dt`` (s).
      gap_factor: the threshold used, in units of ``dt``.
    """

    samples: int
    duration: float
    dt: float
    rate: float
    jitter_std: float
    jitter_max: float
    duplicates: int
    backwards: int
    gaps: tuple[tuple[float, float], ...]
    gap_factor: float

    def summary(self) -> str:
        """One paragraph for a report or a terminal."""

        def us(x):  # stamps are rarely finer than a nanosecond: below is rounding
            return f"{1e6 * x:.3g}" if x >= 1e-9 else "0"

        gaps = ", ".join(f"{1e3 * g:.1f} ms at {t:.3f} s" for t, g in self.gaps[:5])
        more = f" (+{len(self.gaps) - 5} more)" if len(self.gaps) > 5 else ""
        return (
            f"{self.samples} samples over {self.duration:.3f} s, nominal dt {1e3 * self.dt:.4g} ms "
            f"({self.rate:.4g} Hz); jitter std {us(self.jitter_std)} us, max "
            f"{us(self.jitter_max)} us; {self.duplicates} repeated stamp(s), "
            f"{self.backwards} step(s) backwards; {len(self.gaps)} gap(s) > "
            f"{self.gap_factor:g} dt" + (f": {gaps}{more}" if self.gaps else "")
        )

    def as_dict(self) -> dict:
        d = self._asdict()
        d["gaps"] = [list(g) for g in self.gaps]
        return d


def timing_report(t, gap_factor: float = 1.5, source: str = "") -> TimingReport:
    """Analyse ``(T,)`` time stamps (s): nominal dt, jitter, repeated stamps, gaps.

    Nothing is refused here (time going backwards is counted); :func:`resample` decides.
    ``source`` (the log's) names the file in errors.
    """
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValueError(f"t must be (T,) with T >= 2 time stamps, got shape {t.shape}")
    if not gap_factor > 1:
        raise ValueError(f"gap_factor must be > 1 (in units of dt), got {gap_factor}")
    steps = np.diff(t)
    pos = steps[steps > 0]
    if pos.size == 0:
        raise ValueError(
            f"{source or 'log'}: time never advances: all {t.shape[0]} time stamps are "
            f"{t[0]:.9g} s; check the time column(s) and their scale (or the bag's stamp)"
        )
    # the median finds the gaps; the mean of the regular steps is the period (their sum
    # telescopes, so stamp jitter of std s costs only ~ s / count, where the median's error
    # is ~ s / sqrt(count))
    is_gap = steps > gap_factor * float(np.median(pos))
    regular = steps[(steps > 0) & ~is_gap]
    dt = float(np.mean(regular))
    dev = regular - dt
    gaps = tuple((float(t[k]), float(steps[k])) for k in np.flatnonzero(is_gap))
    return TimingReport(
        samples=int(t.shape[0]),
        duration=float(t[-1] - t[0]),
        dt=dt,
        rate=1.0 / dt,
        jitter_std=float(np.std(dev)) if dev.size else 0.0,
        jitter_max=float(np.max(np.abs(dev))) if dev.size else 0.0,
        duplicates=int(np.sum(steps == 0)),
        backwards=int(np.sum(steps < 0)),
        gaps=gaps,
        gap_factor=float(gap_factor),
    )


class Resampled(NamedTuple):
    """:func:`resample`'s result.

    Attributes:
      log: the log on the uniform grid ``t0 + k dt``.
      dt: the grid's period (s).
      report: the :class:`TimingReport` of the original stamps.
      filled: ``(T,)`` True for grid samples inside a gap that was bridged
        (``gaps="interpolate"``); all False otherwise.
    """

    log: JointLog
    dt: float
    report: TimingReport
    filled: np.ndarray


def _interp(t_new, t, x):
    if x is None:
        return None
    return np.stack([np.interp(t_new, t, x[:, j]) for j in range(x.shape[1])], axis=1)


def resample(
    log: JointLog,
    dt: float | None = None,
    *,
    gaps: str = "refuse",
    gap_factor: float = 1.5,
) -> Resampled:
    """Bring a log onto a uniform grid ``t[0] + k dt`` (see the module doc for how).

    Args:
      log: any :class:`JointLog` (time must not go backwards).
      dt: the grid's period (s); default: the log's nominal period (mean regular step).
      gaps: ``"refuse"`` (default: ``ValueError`` listing the gaps), ``"longest"`` (keep the
        longest stretch without gaps) or ``"interpolate"`` (bridge them).
      gap_factor: a step longer than ``gap_factor * dt`` (the nominal dt) is a gap.

    Returns:
      a :class:`Resampled` (the log, ``dt``, the timing report, the bridged samples).
    """
    if gaps not in ("refuse", "longest", "interpolate"):
        raise ValueError(f"gaps must be 'refuse', 'longest' or 'interpolate', got {gaps!r}")
    check_time(log.t, log.source)
    report = timing_report(log.t, gap_factor, log.source)
    if dt is None:
        dt = report.dt
    if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a sample period in seconds > 0, got {dt!r}")
    keep = np.concatenate([[True], np.diff(log.t) > 0])  # drop repeated stamps, keep the first
    log = log.select(keep)
    t = log.t
    steps = np.diff(t)
    is_gap = steps > gap_factor * report.dt
    if is_gap.any() and gaps == "refuse":
        raise LogError(
            f"{log.source or 'log'}: {int(is_gap.sum())} gap(s) in the time stamps ("
            + ", ".join(
                f"{1e3 * s:.1f} ms at {t[k]:.3f} s"
                for k, s in zip(np.flatnonzero(is_gap)[:3], steps[is_gap][:3], strict=True)
            )  # fmt: skip
            + "); pass ",
            Fix("gaps", "longest"),
            " to keep the longest stretch without one, or ",
            Fix("gaps", "interpolate"),
            " to bridge them",
        )
    if is_gap.any() and gaps == "longest":
        bounds = np.concatenate([[0], np.flatnonzero(is_gap) + 1, [t.shape[0]]])
        lengths = t[bounds[1:] - 1] - t[bounds[:-1]]
        i = int(np.argmax(lengths))
        log = log.select(slice(bounds[i], bounds[i + 1]))
        t = log.t
        is_gap = np.zeros(t.shape[0] - 1, bool)
    n_new = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    if n_new < 2:
        raise ValueError(f"{log.source or 'log'}: shorter than two samples at dt = {dt:g} s")
    t_new = t[0] + np.arange(n_new) * dt
    filled = np.zeros(n_new, bool)
    for k in np.flatnonzero(is_gap):
        filled |= (t_new > t[k]) & (t_new < t[k + 1])
    out = JointLog(
        t_new,
        _interp(t_new, t, log.q),
        _interp(t_new, t, log.qd),
        _interp(t_new, t, log.tau),
        _interp(t_new, t, log.tau_ext_ref),
        log.joints,
        log.source,
    )
    return Resampled(out, float(dt), report, filled)
