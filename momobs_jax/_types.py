"""Shape-annotated array aliases used across the library (jaxtyping).

``T`` is the number of samples, ``n`` the number of joints, ``R`` of runs, ``K`` of
thresholds. The test session checks them at run time (jaxtyping's import hook with beartype,
tests/conftest.py): within one call every dimension name binds to one size. Aliases live here,
outside modules with ``from __future__ import annotations``, where the dimension strings
would read as forward references.
"""

from typing import TYPE_CHECKING, Annotated, TypeAlias, TypeVar

import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, Shaped

_T = TypeVar("_T")


class _Validated:
    def __repr__(self) -> str:
        return "VALIDATED"


VALIDATED = _Validated()
#: ``Validated[T]``: an argument the function checks itself, with a one-line message naming it
#: (``T`` for the type checker); the tests' run-time check leaves it to that message.
Validated = Annotated[_T, VALIDATED]

Scalar = Float[ArrayLike, ""]
GainLeaf = Float[ArrayLike, "*n"]  # a scalar (broadcast to every joint) or one value per joint
JointVector = Float[Array, "n"]
JointMatrix = Float[Array, "n n"]
Series = Float[Array, "T n"]

Number = Float[Array, ""]
Numbers = Float[Array, "..."]
Index = Int[Array, ""]
if TYPE_CHECKING:
    # for mypy, jax arrays: the ArrayLike union (Python bools, complex...) has no common
    # arithmetic; at run time numpy arrays and Python numbers pass as well
    Signal: TypeAlias = Array | np.ndarray
    Mask: TypeAlias = Array | np.ndarray
    RunMask: TypeAlias = Array | np.ndarray
    Runs: TypeAlias = Array | np.ndarray
    RunPeaks: TypeAlias = Array | np.ndarray
    Thresholds: TypeAlias = Array | np.ndarray
    Values: TypeAlias = Array | np.ndarray
else:
    # metrics: one joint's (T,) series (an estimate, a truth, sample times), a (T,) mask
    Signal = Float[ArrayLike, "T"]
    Mask = Shaped[ArrayLike, "T"]  # bool or 0/1
    RunMask = Shaped[ArrayLike, "R T"]
    Runs = Float[ArrayLike, "R T n"]
    RunPeaks = Float[ArrayLike, "R"]
    Thresholds = Float[ArrayLike, "K"]
    Values = Shaped[ArrayLike, "..."]  # any shape and dtype (sums, counts, masks that broadcast)

__all__ = [
    "Array",
    "ArrayLike",
    "GainLeaf",
    "Index",
    "JointMatrix",
    "JointVector",
    "Mask",
    "Number",
    "Numbers",
    "RunMask",
    "RunPeaks",
    "Runs",
    "Scalar",
    "Series",
    "Signal",
    "Thresholds",
    "VALIDATED",
    "Validated",
    "Values",
]
