"""One registry from gain type to observer: every dispatch on the gains' type reads it.

Each gain pytree class has one :class:`ObserverSpec` in :data:`OBSERVERS`: the observer's
name, the ``init``/``step`` pairs that run it (explicit Euler, and backward Euler where the
observer has that form), the gain pytree those steps take (the SOSM runs as the SOSML with
``S2 = T2 = 0``), where Theorem 1's gains ``(k1, k2, k3, k4)`` are among its fields, a
working default, explicit Euler's stability, and its kind in the C runtime.
:func:`momobs_jax.observe`, :func:`momobs_jax.observe_stats` (its scan path and its Pallas
kernel), the explicit-Euler stability check, Theorem 1, the certificate, studies, the tuner
and the exporters all look the gains up here: nothing elsewhere branches on an observer's
type, so a new observer is one module and one :func:`register_observer` call, from user code
too (docs/observers.md, "Adding an observer"). Anything else is one ``TypeError`` naming the
known types.

Example:
  >>> import momobs_jax as mo
  >>> spec = observer_spec(mo.SOSMGains(S=80.0, T=22.4))
  >>> spec.name, spec.observer("implicit") is SLIDING_MODE_IMPLICIT, spec.linear
  ('SOSM', True, False)
  >>> spec.canonical(mo.SOSMGains(S=80.0, T=22.4))._fields
  ('S1', 'T1', 'S2', 'T2')
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np

from momobs_jax._checks import check_positive
from momobs_jax._types import Validated
from momobs_jax.observers import disturbance as _dob
from momobs_jax.observers import extended_state as _eso
from momobs_jax.observers import filtered_first_order as _filtered
from momobs_jax.observers import first_order as _first_order
from momobs_jax.observers import implicit as _implicit
from momobs_jax.observers import kalman as _kalman
from momobs_jax.observers import second_order as _second_order
from momobs_jax.observers import sliding_mode as _sliding_mode
from momobs_jax.observers.gains import (
    DOBGains,
    ESOGains,
    FilteredFOGains,
    FirstOrderGains,
    Gains,
    KalmanGains,
    SecondOrderGains,
    SOSMGains,
    SOSMLGains,
    SteadyKalmanGains,
    as_sosml,
)
from momobs_jax.observers.implicit import check_discretization


class Observer(NamedTuple):
    """A momentum observer as a pair of pure functions (optax-style).

    ``step`` is plain array arithmetic on the fields of its gain, state and input pytrees, so
    the same function runs in :func:`momobs_jax.rollout`'s ``lax.scan`` and inside the
    Pallas kernel of :func:`momobs_jax.observe_stats` (on ``(block, n)`` lanes of gain sets
    and ``(1, n)`` rows of inputs, which broadcast).

    Attributes:
      init: ``init(gains, first_sample) -> state``.
      step: ``step(gains, state, sample, dt, eps) -> (state, Estimate of that sample)``.
    """

    init: Callable[..., Any]
    step: Callable[..., Any]


FIRST_ORDER = Observer(_first_order.init, _first_order.step)
SLIDING_MODE = Observer(_sliding_mode.init, _sliding_mode.step)  # SOSM and SOSML
SLIDING_MODE_IMPLICIT = Observer(_implicit.init, _implicit.step)  # backward Euler
FILTERED_FIRST_ORDER = Observer(_filtered.init, _filtered.step)
SECOND_ORDER = Observer(_second_order.init, _second_order.step)
EXTENDED_STATE = Observer(_eso.init, _eso.step)
DISTURBANCE = Observer(_dob.init, _dob.step)
KALMAN = Observer(_kalman.init, _kalman.step)
STEADY_KALMAN = Observer(_kalman.steady_init, _kalman.steady_step)


class ObserverSpec(NamedTuple):
    """Everything the library needs to know about one gain type.

    Attributes:
      name: the observer's label in configs, tables and plots (``"FO"``, ``"SOSM"``...).
      gains: the gain pytree class.
      explicit: the explicit-Euler observer (the paper's discretisation).
      implicit: the backward-Euler observer, or ``None`` where the observer has one form
        (the first-order observer ignores ``discretization``).
      canonical: ``gains -> the gain pytree the observers' steps take`` (the SOSM as the
        SOSML with zero linear gains; the identity otherwise).
      may_be_zero: fields of the canonical gains that :func:`momobs_jax.observe_stats`
        accepts at 0 (the linear gains: 0 gives the SOSM); every other gain must be > 0.
      appendix: the field names of Theorem 1's ``(k1, k2, k3, k4)`` (``T1, T2, S1, S2``),
        ``None`` for a gain the type does not have (the SOSM: the limit ``k2 = k4 = 0``);
        ``None`` altogether where Theorem 1 does not apply (the first-order observer).
      example: how to build one, for error messages.
      default: ``default(n, dt) -> gains``: a working gain set for ``n`` joints at sample
        period ``dt`` (:func:`default_gains`).
      stability: ``stability(canonical gains with numpy leaves, dt) -> (radius, chatter)``:
        the spectral radius of explicit Euler's linear error map (NaN: no linear part,
        always stable) and the chattering scale of its switching terms (0: none); None:
        nothing is known (always reported stable).
      advice: ``advice(dt) -> str``, what to change where explicit Euler is unstable.
      c_kind: the C runtime's kind (``"MOMOBS_SOSML"``) and the map from the gains' fields
        to the runtime's (``{"S": "S1", ...}``); None: no C runtime.
      kernel: whether :func:`momobs_jax.observe_stats`' fused kernel may run its step (plain
        elementwise arithmetic on rows of gain sets and inputs); else the scan path.
      poles: ``poles(gains with numpy leaves, dt) -> (..., m)`` complex: the eigenvalues of
        explicit Euler's error map, for a linear observer (:func:`momobs_jax.
        discrete_poles`, the tuner's pole region); None: not a linear observer.
    """

    name: str
    gains: type
    explicit: Observer
    implicit: Observer | None
    canonical: Callable[[Any], Any]
    may_be_zero: tuple[str, ...]
    appendix: tuple[str, str | None, str, str | None] | None
    example: str
    default: Callable[[int, float], Any] | None = None
    stability: Callable[[Any, float], tuple] | None = None
    advice: Callable[[float], str] | None = None
    c_kind: tuple[str, dict[str, str]] | None = None
    kernel: bool = False
    poles: Callable[[Any, float], Any] | None = None

    @property
    def linear(self) -> bool:
        """True where the gains have eq. (10)'s linear terms (Theorem 1's ``k2``, ``k4``)."""
        return self.appendix is not None and self.appendix[1] is not None

    def observer(self, discretization: str = "explicit") -> Observer:
        """The observer of that discretisation (``"explicit"`` or ``"implicit"``); an
        observer with one form runs it for both."""
        check_discretization(discretization)
        if discretization == "implicit" and self.implicit is not None:
            return self.implicit
        return self.explicit


def _identity(gains):
    return gains


def _full(cls, **values):
    """``default(n, dt)`` of constant per-joint gains."""
    return lambda n, dt: cls(**{k: np.full(n, v) for k, v in values.items()})


def _plain(name: str, gains: type, explicit: Observer, example: str, *, default=None,
           stability=None, advice=None, c_kind=None, kernel=True, implicit=None,
           poles=None) -> ObserverSpec:  # fmt: skip
    """The spec of an observer outside Theorem 1 whose steps take its own gains, none of
    them 0: the first-order family, the Kalman filters, a user's plug-in. A linear observer
    gives its ``poles``; its stability is then their spectral radius."""
    if stability is None and poles is not None:
        stability = lambda g, dt: _first_order.radius_of(poles(g, dt))  # noqa: E731
    return ObserverSpec(name=name, gains=gains, explicit=explicit, implicit=implicit,
                        canonical=_identity, may_be_zero=(), appendix=None, example=example,
                        default=default, stability=stability, advice=advice, c_kind=c_kind,
                        kernel=kernel, poles=poles)  # fmt: skip


#: gain class -> :class:`ObserverSpec`, in the order error messages list them
OBSERVERS: dict[type, ObserverSpec] = {
    spec.gains: spec
    for spec in (
        _plain(
            "FO",
            FirstOrderGains,
            FIRST_ORDER,
            "momobs_jax.FirstOrderGains(K=25.)",
            default=_first_order.default_gains,
            poles=_first_order.euler_poles,
            advice=_first_order.euler_advice,
            c_kind=("MOMOBS_FO", {"K": "K"}),
        ),
        ObserverSpec(
            name="SOSM",
            gains=SOSMGains,
            explicit=SLIDING_MODE,
            implicit=SLIDING_MODE_IMPLICIT,
            canonical=as_sosml,
            may_be_zero=("S2", "T2"),
            appendix=("T", None, "S", None),
            example="momobs_jax.SOSMGains(S=80., T=22.4)",
            default=_full(SOSMGains, S=80.0, T=22.4),  # the paper's set 1
            stability=_sliding_mode.euler_stability,
            advice=_sliding_mode.euler_advice,
            c_kind=("MOMOBS_SOSM", {"S": "S1", "T": "T1"}),
            kernel=True,
        ),
        ObserverSpec(
            name="SOSML",
            gains=SOSMLGains,
            explicit=SLIDING_MODE,
            implicit=SLIDING_MODE_IMPLICIT,
            canonical=_identity,
            may_be_zero=("S2", "T2"),
            appendix=("T1", "T2", "S1", "S2"),
            example="momobs_jax.SOSMLGains(S1=80., T1=17.9, S2=1600., T2=80.)",
            default=_full(SOSMLGains, S1=80.0, T1=17.9, S2=1600.0, T2=80.0),  # set 1
            stability=_sliding_mode.euler_stability,
            advice=_sliding_mode.euler_advice,
            c_kind=("MOMOBS_SOSML", {"S1": "S1", "T1": "T1", "S2": "S2", "T2": "T2"}),
            kernel=True,
        ),
        _plain(
            "FFO",
            FilteredFOGains,
            FILTERED_FIRST_ORDER,
            "momobs_jax.FilteredFOGains(K=25., W=100.)",
            default=_filtered.default_gains,
            poles=_filtered.euler_poles,
            advice=_filtered.euler_advice,
            c_kind=("MOMOBS_FFO", {"K": "K", "W": "K2"}),
        ),
        _plain(
            "MO2",
            SecondOrderGains,
            SECOND_ORDER,
            "momobs_jax.SecondOrderGains(K1=100., K2=25.)",
            default=_second_order.default_gains,
            poles=_second_order.euler_poles,
            advice=_second_order.euler_advice,
            c_kind=("MOMOBS_MO2", {"K1": "K", "K2": "K2"}),
        ),
        _plain(
            "ESO",
            ESOGains,
            EXTENDED_STATE,
            "momobs_jax.ESOGains(W0=50.)",
            default=_eso.default_gains,
            poles=_eso.euler_poles,
            advice=_eso.euler_advice,
            c_kind=("MOMOBS_ESO", {"W0": "K"}),
        ),
        _plain(
            "DOB",
            DOBGains,
            DISTURBANCE,
            "momobs_jax.DOBGains(G=25.)",
            default=_dob.default_gains,
            poles=_dob.euler_poles,
            advice=_dob.euler_advice,
            c_kind=("MOMOBS_DOB", {"G": "K"}),
        ),
        _plain(
            "KF",
            KalmanGains,
            KALMAN,
            "momobs_jax.KalmanGains(Q=6.25e-3, R=1e-6)",
            default=_kalman.default_gains,
            poles=_kalman.poles,
            advice=_kalman.steady_advice,
            c_kind=("MOMOBS_KF", {"Q": "K", "R": "K2"}),
        ),
        _plain(
            "KFSS",
            SteadyKalmanGains,
            STEADY_KALMAN,
            "momobs_jax.steady_kalman_gains(Q=6.25e-3, R=1e-6, dt=1e-3)",
            default=_kalman.steady_default_gains,
            poles=_kalman.steady_poles,
            advice=_kalman.steady_advice,
            c_kind=("MOMOBS_KFSS", {"L1": "K", "L2": "K2"}),
        ),
    )
}
#: the observers built into the library (never unregistered)
BUILT_IN = tuple(spec.name for spec in OBSERVERS.values())


class _Kinds(Mapping):
    """The registered observers by name (``"FO"`` -> :class:`FirstOrderGains`), read live:
    an observer registered later is in it."""

    def __getitem__(self, name: object) -> type:
        for spec in OBSERVERS.values():
            if spec.name == name:
                return spec.gains
        raise KeyError(name)

    def __iter__(self) -> Iterator[str]:
        return iter([spec.name for spec in OBSERVERS.values()])

    def __len__(self) -> int:
        return len(OBSERVERS)

    def __repr__(self) -> str:
        return repr(tuple(self))


#: observer name -> gain type, live (configs, gains.json, CLI choices read it)
KINDS: Mapping[str, type] = _Kinds()


def observers() -> tuple[str, ...]:
    """The names of the registered observers, built-in and user-registered.

    Example:
      >>> import momobs_jax as mo
      >>> mo.observers()[:3]
      ('FO', 'SOSM', 'SOSML')
    """
    return tuple(KINDS)


def default_gains(name: str, n: int, dt: float):
    """A working gain set of observer ``name`` for ``n`` joints at sample period ``dt``
    (the paper's set 1 for the built-in observers, the first-order gain lowered where
    ``dt`` is too long for it); explicit Euler is stable for it at ``dt``.

    Example:
      >>> import momobs_jax as mo
      >>> mo.default_gains("SOSML", 2, 1e-3).S1
      array([80., 80.])
    """
    spec = spec_named(name)
    if spec.default is None:
        raise ValueError(f"observer {name!r} was registered without a default gain set")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive number of joints, got {n!r}")
    if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0):
        raise ValueError(f"dt must be a sample period > 0 in seconds, got {dt!r}")
    return spec.default(int(n), float(dt))


def c_runtime(name: str) -> tuple[str, dict[str, str]]:
    """``(kind, fields)`` of observer ``name`` in the C runtime: its ``momobs_kind``
    (``"MOMOBS_SOSML"``) and the map from its gains' fields to the runtime's config fields.

    Raises:
      ValueError: an unknown name, or an observer without a C runtime (user-registered ones).

    Example:
      >>> c_runtime("SOSM")
      ('MOMOBS_SOSM', {'S': 'S1', 'T': 'T1'})
    """
    spec = spec_named(name)
    if spec.c_kind is None:
        has = _one_of([s.name for s in OBSERVERS.values() if s.c_kind is not None])
        raise ValueError(f"observer {name} has no C runtime; the C, C++ and ROS 2 exports and "
                         f"OnlineObserver run {has}")  # fmt: skip
    return spec.c_kind


def two_forms() -> tuple[str, ...]:
    """The registered observers with an implicit (backward-Euler) form besides the explicit
    one (``discretization="implicit"`` applies to them only)."""
    return tuple(s.name for s in OBSERVERS.values() if s.implicit is not None)


def c_observers() -> tuple[str, ...]:
    """The registered observers that the C runtime runs (the exporters' choices)."""
    return tuple(s.name for s in OBSERVERS.values() if s.c_kind is not None)


def register_observer(
    name: str,
    gains_type: type,
    init: Callable[..., Any],
    step: Callable[..., Any],
    *,
    default: Callable[[int, float], Any] | None = None,
    implicit: Observer | None = None,
    stability: Callable[[Any, float], tuple] | None = None,
    advice: Callable[[float], str] | None = None,
    example: str | None = None,
    kernel: bool = False,
    poles: Callable[[Any, float], Any] | None = None,
) -> ObserverSpec:
    """Add an observer from user code: it then runs through :func:`momobs_jax.observe`,
    :func:`momobs_jax.observe_stats` (scan path; the kernel with ``kernel=True``),
    :func:`momobs_jax.estimate`, studies (a ``[gains.NAME]`` table of its fields) and
    ``momobs tune`` (``[observer] kind = NAME``, constraint ``"none"``), with no edit to the
    library (docs/observers.md, "Adding an observer").

    Args:
      name: its label in configs, tables and plots; new (not a registered name).
      gains_type: a ``NamedTuple`` class of gain leaves (each a scalar or ``(n,)``, > 0).
      init: ``init(gains, first: ObserverInput) -> state``.
      step: ``step(gains, state, x: ObserverInput, dt, eps=None) -> (state, Estimate)``, the
        estimate at sample ``k`` being the one before consuming it (as the built-in ones).
      default: ``default(n, dt) -> gains``, a working gain set (:func:`default_gains`).
      implicit: a second (implicit) form, run with ``discretization="implicit"``.
      stability: ``stability(gains, dt) -> (radius, chatter)`` of its explicit form
        (:class:`ObserverSpec`); None: always reported stable.
      advice: ``advice(dt) -> str`` for the instability warning.
      example: how to build its gains, for error messages.
      kernel: the fused kernel may run its step.
      poles: ``poles(gains, dt) -> (..., m)`` complex, the eigenvalues of a linear
        observer's error map: its stability (if ``stability`` is None) and the tuner's pole
        region (``[observer] pole_*``).

    Returns:
      its :class:`ObserverSpec`.

    Raises:
      ValueError, TypeError: a taken name or gain type, a gain type that is not a
        ``NamedTuple`` class, or functions that are not callable.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"name must be an identifier (e.g. 'KF'), got {name!r}")
    if name in KINDS:
        raise ValueError(f"an observer named {name!r} is registered already; choose another")
    if not (isinstance(gains_type, type) and issubclass(gains_type, tuple)
            and hasattr(gains_type, "_fields")):  # fmt: skip
        raise TypeError(f"gains_type must be a NamedTuple class, got {gains_type!r}")
    if gains_type in OBSERVERS:
        raise ValueError(f"{gains_type.__name__} is the gain type of {OBSERVERS[gains_type].name}")
    for label, f in (("init", init), ("step", step)):
        if not callable(f):
            raise TypeError(f"{label} must be a function, got {f!r}")
    spec = _plain(name, gains_type, Observer(init, step),
                  example or f"{gains_type.__name__}({', '.join(gains_type._fields)})",
                  default=default, stability=stability, advice=advice, kernel=kernel,
                  implicit=implicit, poles=poles)  # fmt: skip
    OBSERVERS[gains_type] = spec
    return spec


def unregister_observer(name: str) -> None:
    """Remove a user-registered observer (tests); the built-in ones stay."""
    if name in BUILT_IN:
        raise ValueError(f"{name} is built in")
    for cls, spec in list(OBSERVERS.items()):
        if spec.name == name:
            del OBSERVERS[cls]
            return
    raise ValueError(f"no observer named {name!r}")


def _one_of(names: list[str]) -> str:
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _lookup(gains) -> ObserverSpec | None:
    for cls in type(gains).__mro__:  # subclasses of a gain type run as that type
        if cls in OBSERVERS:
            return OBSERVERS[cls]
    return None


def observer_spec(gains, *, where: str = "gains") -> ObserverSpec:
    """The :class:`ObserverSpec` of a gain pytree.

    Raises:
      TypeError: not one of the registered gain types (the message lists them).
    """
    spec = _lookup(gains)
    if spec is None:
        known = _one_of([cls.__name__ for cls in OBSERVERS])
        raise TypeError(
            f"{where} must be {known}, got {type(gains).__name__}; build them e.g. as "
            f"{OBSERVERS[SOSMLGains].example}"
        )
    return spec


def appendix_names(gains, caller: str) -> tuple[str, str | None, str, str | None]:
    """The field names of Theorem 1's ``(k1, k2, k3, k4)`` in ``gains`` (``None`` for a gain
    the type does not have: the SOSM's ``k2 = k4 = 0``).

    Raises:
      TypeError: naming ``caller`` and the covered types (the full form first, then its
        limits), for gains Theorem 1 does not cover.
    """
    spec = _lookup(gains)
    if spec is None or spec.appendix is None:
        covered = sorted((s for s in OBSERVERS.values() if s.appendix), key=lambda s: not s.linear)
        raise TypeError(
            f"{caller} needs {_one_of([s.gains.__name__ for s in covered])} (the gains "
            f"Theorem 1 covers), got {type(gains).__name__}"
        )
    return spec.appendix


def observer_name(gains: Validated[Gains]) -> str:
    """The registered name of a gain pytree's observer (``"FO"``, ``"SOSM"``, ``"SOSML"``,
    or a user-registered one); ``TypeError`` for anything else."""
    return observer_spec(gains).name


def check_gains(gains: Validated[Gains], n: int | None = None, *, batch_ndim: int = 0) -> None:
    """Validate a gain pytree: its type, each leaf's shape and (if concrete) its values.

    Args:
      gains: a gain pytree.
      n: the number of joints; each leaf must then be a scalar or ``(n,)``.
      batch_ndim: number of leading batch axes on every leaf (0 for one gain set).

    Raises:
      TypeError: not a gain pytree, or a non-floating leaf.
      ValueError: a leaf of the wrong shape, or a non-positive / non-finite gain.
    """
    kind = observer_name(gains)  # TypeError for anything but a registered gain type
    for field, leaf in zip(gains._fields, gains, strict=True):
        name = f"{type(gains).__name__}.{field}"
        if leaf is None:
            raise ValueError(f"{name} is missing (None); every gain of a {kind} must be set")
        shape = np.shape(leaf)  # lists too (per-joint gains from a config)
        core = shape[batch_ndim:]
        if len(shape) < batch_ndim or len(core) > 1:
            raise ValueError(
                f"{name} must be a scalar or a vector of one gain per joint"
                f"{' after ' + str(batch_ndim) + ' batch axes' if batch_ndim else ''}, "
                f"got shape {shape}"
            )
        if n is not None and len(core) == 1 and core[0] != n:
            raise ValueError(
                f"{name} has {core[0]} entries but the inputs have n = {n} joints; "
                f"give one gain per joint or a scalar"
            )
        check_positive(name, leaf)


def spec_named(name: str) -> ObserverSpec:
    """The :class:`ObserverSpec` of an observer's name (``"FO"``, ``"SOSM"``, ``"SOSML"``).

    Raises:
      ValueError: an unknown name (the message lists the known ones).
    """
    for spec in OBSERVERS.values():
        if spec.name == name:
            return spec
    names = _one_of([repr(s.name) for s in OBSERVERS.values()])
    raise ValueError(f"observer must be {names}, got {name!r}")


__all__ = [
    "FIRST_ORDER",
    "check_gains",
    "observer_name",
    "KINDS",
    "c_observers",
    "c_runtime",
    "OBSERVERS",
    "default_gains",
    "observers",
    "register_observer",
    "unregister_observer",
    "SLIDING_MODE",
    "SLIDING_MODE_IMPLICIT",
    "Observer",
    "ObserverSpec",
    "appendix_names",
    "observer_spec",
    "spec_named",
]
