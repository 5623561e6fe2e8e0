"""Number formatting shared by the exporters: every float written so that it reads back as the
same float64 (``repr``, the shortest round-trip form) and is typed as a float by YAML 1.1
parsers (ROS 2's, PyYAML) and C/C++ compilers (always a ``.`` or an exponent with ``.``)."""

from __future__ import annotations

import math


def real(x: float) -> str:
    """``170.59`` -> ``"170.59"``, ``1e-05`` -> ``"1.0e-05"``, ``3`` -> ``"3.0"``
    (PyYAML reads ``1e-05`` as a string: YAML 1.1 floats need the ``.``)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot export a non-finite number ({x})")
    s = repr(x)
    if "e" in s:
        mantissa, exponent = s.split("e")
        if "." not in mantissa:
            mantissa += ".0"
        s = f"{mantissa}e{exponent}"
    return s  # repr of a finite float always has a "." or an exponent


def reals(xs, sep: str = ", ") -> str:
    return sep.join(real(x) for x in xs)


def provenance(dep) -> str:
    """One line: where the numbers come from."""
    sha = f" (sha256 {dep.source_sha256[:16]})" if dep.source_sha256 else ""
    return f"{dep.observer} gains from {dep.source}{sha}, momobs-jax export"
