"""``momobs export GAINS --to c``: a C header of constants for the runtime ``momobs_observer.h``.

It defines the gains, sample period, thresholds and friction as initialiser macros and two
``static inline`` functions filling a ``momobs_config_d`` / ``momobs_config_f``::

    #define MOMOBS_IMPLEMENTATION
    #include "momobs_gains.h"       /* includes momobs_observer.h */
    momobs_config_d cfg; momobs_d obs;
    momobs_gains_config_d(&cfg);
    if (momobs_init_d(&obs, &cfg) != MOMOBS_OK) ...

Numbers are written in Python's shortest round-trip form, which a C compiler reads back as the
same double; text from the input (the file's path, notes quoting a robot's name) is escaped
for a C comment (``momobs_jax.export._format``), so no name can end the comment.
"""

from __future__ import annotations

import re

from momobs_jax.export._format import c_comment, c_string, provenance, real, reals
from momobs_jax.export.deploy import ExportError, load_deployment, require
from momobs_jax.observers.registry import c_runtime


def to_c_header(gains, *, prefix: str = "momobs_gains", **kwargs) -> str:
    """The constants header of a deployment (``load_deployment``'s arguments in ``kwargs``).

    Args:
      prefix: C identifier prefix of the macros and functions (``momobs_gains``).
    """
    if not (isinstance(prefix, str) and re.fullmatch(r"[a-z_][a-z0-9_]*", prefix)):
        raise ExportError(f"prefix must be a lower-case C identifier, got {prefix!r}")
    dep = load_deployment(gains, **kwargs)
    require(dep, "dt", "the C header")
    require(dep, "explicit", "the C header")
    P, n = prefix.upper(), dep.n
    kind, fields = c_runtime(dep.observer)  # the observers' registry
    guard = f"{P}_H"
    out = [
        "/*",
        f" * {c_comment(provenance(dep))}.",
        " * Constants for momobs_observer.h (define MOMOBS_IMPLEMENTATION in one .c file).",
        " * Units: dt in s; thresholds in N m (hinge) or N (slide); gains as in the paper.",
    ]
    out += [f" * note: {c_comment(note)}" for note in dep.notes]
    out += [" */", f"#ifndef {guard}", f"#define {guard}", "", '#include "momobs_observer.h"', ""]
    out += [
        f"#define {P}_KIND {kind}",
        f"#define {P}_N {n}",
        f"#define {P}_DT {real(float(dep.dt or 0.0))}",
        f"#define {P}_HAS_THRESHOLDS {0 if dep.thresholds is None else 1}",
        f"#define {P}_HAS_FRICTION {0 if dep.friction is None else 1}",
        f"#define {P}_HAS_STATE_THRESHOLDS {0 if dep.state_thresholds is None else 1}",
        f"#if MOMOBS_MAX_JOINTS < {n}",
        f"#error {c_string(f'{prefix}: {n} joints need MOMOBS_MAX_JOINTS >= {n}')}",
        "#endif",
        "",
    ]
    arrays = {}
    for name, field in fields.items():
        arrays[field] = getattr(dep.gains, name)
    if dep.thresholds is not None:
        arrays["threshold"] = dep.thresholds
    if dep.friction is not None:
        arrays.update(dep.friction._asdict())
    rule = dep.state_thresholds
    if rule is not None:  # h = threshold + threshold_qd |qd| + threshold_qdd |a| + ... |tau|
        arrays.update(threshold_qd=rule.qd_gain, threshold_qdd=rule.qdd_gain,
                      threshold_tau=rule.tau_gain)  # fmt: skip
    for field, values in arrays.items():
        out.append(f"#define {P}_{field.upper()} {{{reals(values)}}}")
    if rule is not None:
        out.append(f"#define {P}_QDD_CUTOFF {real(rule.qdd_cutoff)} /* Hz */")
    out.append("")
    for real_t, sfx, cast in (("double", "d", ""), ("float", "f", "(float)")):
        out.append(f"static inline void {prefix}_config_{sfx}(momobs_config_{sfx} *cfg)")
        out.append("{")
        for field in arrays:
            out.append(f"    static const {real_t} {field}[{n}] = {P}_{field.upper()};")
        out.append("    int j;")
        out.append(f"    momobs_config_default_{sfx}(cfg);")
        out.append(f"    cfg->kind = {P}_KIND;")
        out.append(f"    cfg->n = {P}_N;")
        out.append(f"    cfg->dt = {cast}{P}_DT;")
        out.append(f"    cfg->use_thresholds = {P}_HAS_THRESHOLDS;")
        out.append(f"    cfg->use_friction = {P}_HAS_FRICTION;")
        out.append(f"    cfg->use_state_thresholds = {P}_HAS_STATE_THRESHOLDS;")
        if rule is not None:
            out.append(f"    cfg->qdd_cutoff = {cast}{P}_QDD_CUTOFF;")
        out.append(f"    for (j = 0; j < {P}_N; ++j) {{")
        for field in arrays:
            out.append(f"        cfg->{field}[j] = {field}[j];")
        out.append("    }")
        out.append("}")
        out.append("")
    out.append(f"#endif /* {guard} */")
    return "\n".join(out) + "\n"
