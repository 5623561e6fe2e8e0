"""A study's results: the labelled array ``values[gain_set, seed, scenario, perturbation,
joint, metric]``, read back from its folder, and its summary over seeds."""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from momobs_jax.studies.config import StudyConfigError
from momobs_jax.studies.storage import read_manifest, unique_tmp, write_json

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


def assemble(out: Path, manifest: dict, parts: list) -> StudyResult:
    """The finished chunks as one result, written to ``out`` (``results.npz``, ``summary.json``)."""
    values = np.concatenate(parts, axis=1)
    path = out / "results.npz"
    tmp = unique_tmp(path)
    with open(tmp, "wb") as f:
        np.savez(f, values=values, dims=np.array(DIMS), study=manifest["config_hash"])
    os.replace(tmp, path)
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
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise StudyConfigError(
            f"{results} is unreadable ({err}); delete it and run momobs study again (the "
            "chunks are kept)"
        ) from None
    expected = tuple(len(manifest["coords"][d]) for d in DIMS)
    if values.shape != expected:
        raise StudyConfigError(
            f"{results} has shape {values.shape}, the manifest says {expected}; delete it and "
            "run momobs study again"
        )
    return StudyResult(values, manifest["coords"], manifest)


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
            "q05": np.nanquantile(masked, 0.05, axis=1),
            "q50": np.nanquantile(masked, 0.5, axis=1),
            "q95": np.nanquantile(masked, 0.95, axis=1),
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
