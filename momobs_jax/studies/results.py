"""A study's results: the labelled array ``values[gain_set, seed, scenario, perturbation,
joint, metric]``, read back from its folder, and its summary over seeds.

``results.npz`` is bound to its manifest: it carries the study's hash and a digest of the
manifest's coordinates with the values (an edited manifest, e.g. its gain sets reordered so
that the labels lie, or values from another study are refused), and a signature under the
user's key (:mod:`momobs_jax._signing`; a study written by another user or host loads with a
warning that only its integrity was checked)."""

from __future__ import annotations

import hashlib
import json
import warnings
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from momobs_jax import _atomic, _signing
from momobs_jax.studies.config import StudyConfigError
from momobs_jax.studies.storage import StudyWarning, read_manifest, write_json

DIMS = ("gain_set", "seed", "scenario", "perturbation", "joint", "metric")


class StudyResult(NamedTuple):
    """A finished study: ``values`` with dimensions :data:`DIMS` and their coordinates."""

    values: np.ndarray
    coords: dict
    manifest: dict

    def sel(self, **where) -> np.ndarray:
        """Values at named coordinates, e.g. ``sel(gain_set="FO25", metric="rmse")``; a
        metric may be given as a :class:`momobs_jax.studies.metrics.MetricKey`."""
        unknown = sorted(set(where) - set(DIMS))
        if unknown:
            raise KeyError(f"sel: no dimension {unknown}; the dimensions are {list(DIMS)}")
        index: list = []
        for dim in DIMS:
            if dim in where:
                labels = list(self.coords[dim])
                label = str(where[dim]) if dim == "metric" else where[dim]
                if label not in labels:
                    raise KeyError(f"{dim} has no '{label}'; it has {labels}")
                index.append(labels.index(label))
            else:
                index.append(slice(None))
        return self.values[tuple(index)]

    def to_xarray(self):
        """The results as a labelled ``xarray.Dataset``: the variable ``values`` over
        :data:`DIMS` with one coordinate per dimension (metric labels as strings, e.g.
        ``"delay@3"``), the manifest (config, versions) as a JSON attribute. Write it with
        ``.to_netcdf("study.nc")`` (netCDF3 through scipy, no other library) or
        ``.to_zarr(...)`` if zarr is installed; ``momobs study ... --netcdf`` writes
        ``results.nc`` beside ``results.npz``. Needs the ``studies`` extra (xarray)."""
        try:
            import xarray as xr
        except ModuleNotFoundError:
            raise ModuleNotFoundError(
                "to_xarray needs xarray: pip install 'momobs-jax[studies]'"
            ) from None
        coords = {dim: list(self.coords[dim]) for dim in DIMS}
        coords["metric"] = [str(m) for m in coords["metric"]]
        coords["gain_set"] = [str(g) for g in coords["gain_set"]]
        coords["scenario"] = [str(s) for s in coords["scenario"]]
        coords["joint"] = [str(j) for j in coords["joint"]]
        attrs = {"manifest": json.dumps(self.manifest, allow_nan=False), "dims": " ".join(DIMS)}
        if "config_hash" in self.manifest:
            attrs["config_hash"] = str(self.manifest["config_hash"])
        return xr.Dataset({"values": (DIMS, self.values)}, coords=coords, attrs=attrs)


def _bound(manifest: dict, values: np.ndarray) -> tuple:
    """What binds ``results.npz`` to its manifest: the study's hash, the coordinates (as
    JSON), the values' dtype, shape and bytes."""
    values = np.ascontiguousarray(values)
    coords = json.dumps(manifest["coords"], sort_keys=True, allow_nan=False)
    return ("momobs-results/1", str(manifest["config_hash"]), coords, str(values.dtype),
            repr(values.shape), values.tobytes())  # fmt: skip


def _digest(parts: tuple) -> str:
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def assemble(out: Path, manifest: dict, parts: list) -> StudyResult:
    """The finished chunks as one result, written to ``out`` (``results.npz``, ``summary.json``)."""
    values = np.concatenate(parts, axis=1)
    bound = _bound(manifest, values)
    digest, signature = _digest(bound), _signing.sign(*bound)
    _atomic.write(out / "results.npz", lambda f: np.savez(
        f, values=values, dims=np.array(DIMS), study=manifest["config_hash"], digest=digest,
        signature=signature))  # fmt: skip
    result = StudyResult(values, manifest["coords"], manifest)
    write_json(out / "summary.json", summarize(result))
    return result


def load_study(out) -> StudyResult:
    """A finished study from its folder; errors name the file and what to do."""
    out = Path(out)
    path = out / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"no study in {out} (no manifest.json); run momobs study first")
    manifest = read_manifest(path)
    results = out / "results.npz"
    if not results.is_file():
        raise FileNotFoundError(
            f"{out} holds an unfinished study (no results.npz); run momobs study again to resume"
        )
    try:
        with np.load(results, allow_pickle=False) as z:
            values = z["values"]
            study = str(z["study"]) if "study" in z.files else None
            digest = str(z["digest"]) if "digest" in z.files else None
            signature = str(z["signature"]) if "signature" in z.files else None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise StudyConfigError(
            f"{results} is unreadable ({err}); delete it and run momobs study again (the "
            "chunks are kept)"
        ) from None
    again = "delete it and run momobs study again (the chunks are kept and verified)"
    if study != manifest["config_hash"]:
        raise StudyConfigError(
            f"{results} belongs to study {study}, the manifest to {manifest['config_hash']}: "
            f"not this study's results; {again}"
        )
    expected = tuple(len(manifest["coords"][d]) for d in DIMS)
    if values.shape != expected:
        raise StudyConfigError(
            f"{results} has shape {values.shape}, the manifest says {expected}; {again}"
        )
    bound = _bound(manifest, values)
    if digest is None or digest != _digest(bound):
        raise StudyConfigError(
            f"{results} does not match {path.name} (the coordinates or the values were edited, "
            f"or it was written by an older momobs-jax): {again}"
        )
    if signature is None or not _signing.verify(signature, *bound):
        warnings.warn(
            f"{results}: not signed with this user's key (another user's or host's study); its "
            "integrity against the manifest is checked, its origin is not",
            StudyWarning,
            stacklevel=2,
        )
    return StudyResult(values, manifest["coords"], manifest)


def nanquantiles(a, qs, axis: int) -> list[np.ndarray]:
    """``np.nanquantile(a, q, axis)`` for each ``q`` ("linear" method), by one sort of ``a``
    instead of one Python call per slice; an all-NaN slice gives NaN."""
    s = np.moveaxis(np.sort(a, axis=axis), axis, -1)  # NaNs sort last
    n = np.sum(~np.isnan(s), axis=-1, keepdims=True)
    out = []
    for q in qs:
        pos = q * np.maximum(n - 1, 0)
        lo = np.floor(pos).astype(np.intp)
        hi = np.minimum(lo + 1, np.maximum(n - 1, 0))
        a_lo, a_hi = np.take_along_axis(s, lo, -1), np.take_along_axis(s, hi, -1)
        t = pos - lo
        # numpy's lerp: from the nearer end, so that q = 1 gives the largest value exactly
        v = np.where(t >= 0.5, a_hi - (a_hi - a_lo) * (1 - t), a_lo + (a_hi - a_lo) * t)
        out.append(np.where(n > 0, v, np.nan)[..., 0])
    return out


def summarize(result: StudyResult) -> dict:
    """Per gain set, scenario, perturbation, joint and metric: mean, std and 5/50/95 %
    quantiles over seeds (infinite values, e.g. missed detections, counted apart)."""
    v = result.values
    finite = np.isfinite(v)
    masked = np.where(finite, v, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: metric undefined
        stats = {
            "mean": np.nanmean(masked, axis=1),
            "std": np.nanstd(masked, axis=1),
            **dict(
                zip(
                    ("q05", "q50", "q95"),
                    nanquantiles(masked, (0.05, 0.5, 0.95), axis=1),
                    strict=True,
                )
            ),  # fmt: skip
            "fraction_infinite": np.mean(np.isinf(v), axis=1),
        }
    c = result.coords
    out: dict = {}
    for gi, g in enumerate(c["gain_set"]):
        for si, s in enumerate(c["scenario"]):
            for pi, p in enumerate(c["perturbation"]):
                for mi, m in enumerate(c["metric"]):
                    key = f"{g}/{s}/perturbation={p:g}/{m}"
                    out[key] = {
                        k: [
                            None if not np.isfinite(x) else float(x) for x in arr[gi, si, pi, :, mi]
                        ]
                        for k, arr in stats.items()
                    }
    return {"dims": ["joint"], "joints": c["joint"], "seeds": len(c["seed"]), "stats": out}
