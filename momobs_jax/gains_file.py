"""The tuner's ``gains.json``: the one form gains travel in, from ``momobs tune`` to studies,
the demo and exporters. Its reader and its writer are here.

The file (:data:`FORMAT`, every key in :data:`RECORD`): ``"observer"`` (``"FO"``, ``"SOSM"``,
``"SOSML"`` or one registered from user code), its gains as per-joint lists named as the gain
types' fields (``S1``, ``T1``, ``S2``, ``T2`` for the SOSML, in :class:`momobs_jax.SOSMLGains`'
order), ``"joints"``, ``"discretization"``, ``"delta"``, Theorem 1's margins, the losses, and
the tuned first-order gain under ``"first_order": {"K_after": [...]}``. :func:`write_gains`
writes it (``momobs tune``, :mod:`momobs_jax.tuning.run`), checked against :data:`RECORD`;
:func:`load_gains` reads it back, checked.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from momobs_jax import _atomic
from momobs_jax._checks import check_number
from momobs_jax._toml import ConfigError
from momobs_jax.observers.implicit import DISCRETIZATIONS
from momobs_jax.observers.registry import KINDS

#: observer name -> gain type (the names ``momobs tune`` and the configs use): the observers'
#: registry, read live (an observer registered from user code is in it)
GAIN_KINDS: Mapping[str, Any] = KINDS


class GainsFileError(ConfigError):
    """A gains file that cannot be used; the message names the file and the fix."""


#: the version of gains.json's record that :func:`write_gains` writes
FORMAT = "momobs-gains/2"
_NUMBER = (int, float, type(None))  # null: a number that was not finite
_NONE = type(None)
#: every key of a gains.json record besides the observer's gains, with the types its value may
#: have (after non-finite numbers became null)
RECORD: dict[str, tuple[type, ...]] = {
    "format": (str,), "observer": (str,), "discretization": (str,), "joints": (int,),
    "delta": (dict,), "constraint": (str,), "pole_region": (dict, _NONE),
    "theorem1_form": (str,), "problem": (str,),
    "before": (str,), "loss_before": _NUMBER, "loss_after": _NUMBER, "loss_definition": (str,),
    "start_names": (list,), "start_losses": (list,), "start_losses_definition": (str,),
    "skipped_starts": (list,), "surrogate_loss_before": _NUMBER,
    "surrogate_loss_after": _NUMBER, "margins": (dict, _NONE), "theorem1_ok": (bool, _NONE),
    "paper_set1_theorem1_ok": (bool, _NONE), "paper_set1_certified": (bool, _NONE),
    "certificate": (dict, _NONE), "euler_stable": (list, _NONE),
    "euler_spectral_radius": (list,), "price_of_guarantee": (dict, _NONE),
    "metrics_before": (dict,), "metrics_after": (dict,), "steps": (int,), "best_start": (int,),
    "best_start_name": (str,), "wall_time_s": _NUMBER, "config": (dict,),
    "explicit_counterpart": (dict,), "first_order": (dict,),
    # tuned on a log (docs/logs.md, "Tuning on a log")
    "robot": (str,), "joint_names": (list,), "dt": _NUMBER, "log": (str,),
    "thresholds": (list,), "thresholds_definition": (str,), "false_alarm_rate": _NUMBER,
    "false_alarm_rate_measured": (list,), "quiet_ranges_s": (list,), "noise_std_Nm": (list,),
    "friction": (str,),
}  # fmt: skip
#: the keys every record holds (and the observer's gains)
REQUIRED = ("format", "observer", "discretization", "joints", "delta")


#: the largest gain (K, S, T, S1, T1, S2, T2) anything reads: the tuned and published sets
#: lie below 1e6, and a gain beyond 1e9 is a typo or a corrupted file, whatever its proofs say
GAIN_MAX = 1e9
#: the largest detection threshold, N·m (N for a slide joint or a Cartesian force)
THRESHOLD_MAX = 1e6


def _known(observer) -> bool:
    """Whether ``observer`` names a registered observer (a name: a string)."""
    return isinstance(observer, str) and observer in GAIN_KINDS


def _short(bound: float) -> str:
    return f"{bound:.0e}".replace("+0", "").replace("+", "")  # 1e+09 -> 1e9


def _exact(x: float) -> str:
    """``1e+30``, or every digit where the short form would round (1000000000.0000001)."""
    short = f"{float(x):g}"
    return short if float(short) == float(x) else repr(float(x))


def check_gain(where: str, x, error=GainsFileError) -> float:
    """One gain: a finite number, > 0 and at most :data:`GAIN_MAX`; ``error`` names ``where``
    (the file and the key) otherwise. Every gain read from a file or a study goes through
    here (:func:`gains_from_values`), and so do the exporters' gain pytrees."""
    check_number(where, x, low=0, low_open=True, error=error)
    if x > GAIN_MAX:
        raise error(
            f"{where} = {_exact(x)} is beyond {_short(GAIN_MAX)}: no observer runs with such a "
            "gain (a unit or exponent slip, or a damaged file); retune, or correct the value"
        )
    return float(x)


def check_threshold(where: str, x, error=GainsFileError) -> float:
    """One detection threshold: finite, > 0 and at most :data:`THRESHOLD_MAX` (N·m or N)."""
    check_number(where, x, low=0, low_open=True, error=error)
    if x > THRESHOLD_MAX:
        raise error(
            f"{where} = {_exact(x)} is beyond {_short(THRESHOLD_MAX)} N·m (N): such a threshold "
            "never detects anything (a unit or exponent slip?); recalibrate, or correct it"
        )
    return float(x)


def gains_from_values(label: str, kind, values: dict, n: int, error=GainsFileError):
    """A gain set of type ``kind`` from ``{field: number or per-joint list}``: every value
    finite, > 0 and at most :data:`GAIN_MAX` (:func:`check_gain`), scalar or one per joint
    of ``n``."""
    out = {}
    for key in kind._fields:
        value = values[key]
        vals = value if isinstance(value, list) else [value]
        if isinstance(value, list) and len(value) not in (1, n):
            raise error(
                f"{label} {key} has {len(value)} entries but the robot has {n} joints; give one "
                "per joint or a scalar"
            )
        if not vals:
            raise error(f"{label} {key} is an empty list")
        for x in vals:
            check_gain(f"{label} {key}", x, error)
        out[key] = np.asarray(value, dtype=float)
    return kind(**out)


def read_gains_file(path, n: int | None, observer: str | None, error, what: str = "the robot"):
    """The gains in ``path`` (``observer``: which of them; default the file's own) and its
    metadata; ``n``: the joint count they must fit (None: the file's own)."""
    path = Path(path)
    if path.is_dir():
        inside = path / "gains.json"
        raise error(
            f"'{path}' is a folder; expected the gains.json file of momobs tune"
            + (f" (this folder holds one: {inside})" if inside.is_file() else "")
        )
    if not path.is_file():
        raise error(f"file '{path}' does not exist; run momobs tune first")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(
            f"{path}: not valid JSON ({err}); expected the gains.json of momobs tune"
        ) from None
    if not (isinstance(data, dict) and _known(data.get("observer"))):
        raise error(
            f"{path}: not a gains.json of momobs tune (no 'observer' of {', '.join(GAIN_KINDS)})"
        )
    observer = data["observer"] if observer is None else observer
    if observer not in GAIN_KINDS:
        raise error(f"observer must be one of {', '.join(GAIN_KINDS)}, got {observer!r}")
    if observer == data["observer"]:
        values = data
    elif observer == "FO" and isinstance(data.get("first_order"), dict):
        values = {"K": data["first_order"].get("K_after")}
    else:
        held = [data["observer"]] + (["FO"] if "first_order" in data else [])
        raise error(f"{path}: holds {held} gains, not {observer}; choose one of them")
    joints = data.get("joints")
    if joints is not None and (isinstance(joints, bool) or not isinstance(joints, int)):
        raise error(f"{path}: 'joints' must be an integer, got {joints!r}")
    if n is not None and joints is not None and joints != n:
        raise error(f"{path}: tuned for {joints} joints, but {what} has {n}; tune for this robot")
    kind = GAIN_KINDS[observer]
    missing = [k for k in kind._fields if not isinstance(values.get(k), (list, int, float))]
    if missing:
        raise error(f"{path}: {observer} gains {missing} are missing or not numbers")
    lengths = {len(values[k]) for k in kind._fields if isinstance(values[k], list)}
    size = n if n is not None else (joints if joints is not None else max(lengths, default=1))
    if lengths - {1, size}:
        raise error(
            f"{path}: gains for {sorted(lengths)} joints, but {what} has {size}; tune for this "
            "robot"
        )
    form = data.get("discretization", "explicit") if values is data else "explicit"
    if form not in DISCRETIZATIONS:
        raise error(f"{path}: discretization must be one of {list(DISCRETIZATIONS)}")
    gains = gains_from_values(f"{path}: {observer}", kind, values, size, error)
    for key in ("thresholds", "wrench_thresholds"):  # the file's own, if it stores any
        stored = data.get(key)
        if stored is not None:
            for x in stored if isinstance(stored, list) else [stored]:
                check_threshold(f"{path}: {key}", x, error)
    if values is data and data.get("certificate") is not None:
        recheck_certificate(path, gains, data, error)
    meta = {k: v for k, v in data.items() if k not in GAIN_KINDS[data["observer"]]._fields}
    if values is not data:  # the tuned FO beside the file's own observer: its own records
        for k in ("thresholds", "wrench_thresholds", "false_alarm_rate_measured"):
            meta.pop(k, None)  # the other observer's, never the FO's
        meta.update({k: v for k, v in data["first_order"].items() if k not in kind._fields})
    meta.update(observer=observer, discretization=form, joints=size, path=str(path))
    return gains, meta


def recheck_certificate(path, gains, data: dict, error) -> None:
    """Re-check the certificate a gains.json stores (``"certificate"``: ``P`` and ``tau`` per
    joint, for the file's gains and ``"delta"``) with :func:`momobs_jax.verify_certificate`:
    an edited gain, bound or matrix is refused, naming the joints."""
    from momobs_jax.theory.certify import verify_certificate

    cert, delta = data["certificate"], data.get("delta")
    try:
        if not isinstance(delta, dict) or not isinstance(cert, dict):
            raise TypeError("not objects")
        d = tuple(np.asarray(delta[k], dtype=np.float64) for k in ("d1", "d2", "d3", "d4"))
        P = np.asarray(cert["P"], dtype=float)
        tau = np.asarray(cert["tau"], dtype=float)
        ok = np.asarray(verify_certificate(gains, d, P, tau).ok)
    except (TypeError, KeyError, ValueError) as err:
        raise error(
            f"{path}: 'certificate' or 'delta' is malformed ({err}); re-run momobs tune, or "
            "remove 'certificate' to use the gains without a guarantee"
        ) from None
    if not ok.all():
        raise error(
            f"{path}: the stored certificate does not prove these gains for the stored delta on "
            f"joint(s) {np.nonzero(~ok)[0].tolist()} (was the file edited?); re-run momobs "
            "tune, or remove 'certificate' to use the gains without a guarantee"
        )


def load_gains(path, robot=None, *, observer: str | None = None):
    """Read a ``gains.json`` written by ``momobs tune``: the gain set and its metadata.

    Checked before use: the file exists and is the tuner's JSON, the gains are numbers,
    finite, > 0 and at most :data:`GAIN_MAX`, one per joint (or one for all), and fit
    ``robot`` if given; stored thresholds are finite, > 0 and at most
    :data:`THRESHOLD_MAX`; a stored certificate (``momobs tune`` under ``constraint =
    "certificate"``) still proves the gains for the stored ``delta``
    (:func:`momobs_jax.verify_certificate`).

    Args:
      path: the file.
      robot: a :class:`momobs_jax.Robot` or a joint count the gains must fit (optional).
      observer: ``"FO"`` reads the file's tuned first-order gain (``momobs tune`` with
        ``compare_fo``); default: the file's own observer.

    Returns:
      ``(gains, metadata)``: a :class:`~momobs_jax.FirstOrderGains`,
      :class:`~momobs_jax.SOSMGains` or :class:`~momobs_jax.SOSMLGains` of float arrays
      ``(n,)``, and a dict with ``observer``, ``discretization`` (the form the gains were
      tuned for), ``joints``, ``path`` and the file's other records (``delta``,
      ``theorem1_ok``, losses, ``config``, ...).

    Raises:
      GainsFileError: naming the file and what is wrong.
    """
    n = None if robot is None else (robot if isinstance(robot, int) else robot.nv)
    return read_gains_file(path, n, observer, GainsFileError)


def write_gains(path, record: dict) -> Path:
    """Write ``record`` to ``path`` as gains.json: checked against :data:`RECORD` (its
    ``"format"`` :data:`FORMAT`, the keys of :data:`REQUIRED`, the observer's gains finite,
    > 0 and one per joint or one for all, no key the format does not have), non-finite
    numbers as null, atomically (:mod:`momobs_jax._atomic`). Returns ``path``.

    Raises:
      GainsFileError: naming the key; nothing is written.
    """
    path = Path(path)
    data, _ = _atomic.with_nulls(record)
    if data.get("format") != FORMAT:
        raise GainsFileError(
            f"{path}: a gains record must have format {FORMAT!r}, got {data.get('format')!r}; "
            "nothing written"
        )
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise GainsFileError(f"{path}: the gains record has no {missing}; nothing written")
    if not _known(data["observer"]):
        raise GainsFileError(
            f"{path}: observer must be one of {', '.join(GAIN_KINDS)}, got "
            f"{data['observer']!r}; nothing written"
        )
    kind = GAIN_KINDS[data["observer"]]
    unknown = [k for k in data if k not in RECORD and k not in kind._fields]
    if unknown:
        raise GainsFileError(f"{path}: {FORMAT} has no key {unknown}; nothing written")
    for key, types in RECORD.items():
        if key in data and (not isinstance(data[key], types) or (
                bool not in types and isinstance(data[key], bool))):  # fmt: skip
            names = "/".join("null" if t is _NONE else t.__name__ for t in types)
            raise GainsFileError(
                f"{path}: '{key}' must be {names}, got {data[key]!r:.60}; nothing written"
            )
    if data["joints"] < 1:
        raise GainsFileError(
            f"{path}: 'joints' must be >= 1, got {data['joints']}; nothing written"
        )
    if data["discretization"] not in DISCRETIZATIONS:
        raise GainsFileError(
            f"{path}: discretization must be one of {list(DISCRETIZATIONS)}; nothing written"
        )
    missing = [k for k in kind._fields if k not in data]
    if missing:
        raise GainsFileError(f"{path}: {data['observer']} gains {missing} are missing")
    gains_from_values(f"{path}: {data['observer']}", kind, data, data["joints"])
    return _atomic.write_json(path, data)
