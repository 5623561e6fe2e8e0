"""One registry from gain type to observer: every dispatch on the gains' type reads it.

Each gain pytree class has one :class:`ObserverSpec` in :data:`OBSERVERS`: the observer's
name, the ``init``/``step`` pairs that run it (explicit Euler, and backward Euler where the
observer has that form), the gain pytree those steps take (the SOSM runs as the SOSML with
``S2 = T2 = 0``), and where Theorem 1's gains ``(k1, k2, k3, k4)`` are among its fields.
:func:`momobs_jax.observe`, :func:`momobs_jax.observe_stats` (its scan path and its Pallas
kernel), the explicit-Euler stability check, Theorem 1, the certificate and the tuner all
look the gains up here, so a new gain type needs one entry (and, to be tuned, a
parametrisation in ``momobs_jax.tuning``). Anything else is one ``TypeError`` naming the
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

from collections.abc import Callable
from typing import Any, NamedTuple

from momobs_jax.observers import first_order as _first_order
from momobs_jax.observers import implicit as _implicit
from momobs_jax.observers import sliding_mode as _sliding_mode
from momobs_jax.observers.gains import FirstOrderGains, SOSMGains, SOSMLGains, as_sosml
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
    """

    name: str
    gains: type
    explicit: Observer
    implicit: Observer | None
    canonical: Callable[[Any], Any]
    may_be_zero: tuple[str, ...]
    appendix: tuple[str, str | None, str, str | None] | None
    example: str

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


#: gain class -> :class:`ObserverSpec`, in the order error messages list them
OBSERVERS: dict[type, ObserverSpec] = {
    spec.gains: spec
    for spec in (
        ObserverSpec(
            name="FO",
            gains=FirstOrderGains,
            explicit=FIRST_ORDER,
            implicit=None,
            canonical=_identity,
            may_be_zero=(),
            appendix=None,
            example="momobs_jax.FirstOrderGains(K=25.)",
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
        ),
    )
}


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
    "OBSERVERS",
    "SLIDING_MODE",
    "SLIDING_MODE_IMPLICIT",
    "Observer",
    "ObserverSpec",
    "appendix_names",
    "observer_spec",
    "spec_named",
]
