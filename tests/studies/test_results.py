"""A study's results as a labelled xarray Dataset and a netCDF file."""

import json

import numpy as np
import xarray as xr

from momobs_jax.studies.results import DIMS, StudyResult


def _result():
    rng = np.random.default_rng(0)
    shape = (2, 5, 3, 2, 4, 3)
    coords = {
        "gain_set": ["FO25", "set1"],
        "seed": list(range(5)),
        "scenario": ["free", "bump", "press"],
        "perturbation": [0.0, 0.1],
        "joint": ["j1", "j2", "j3", "j4"],
        "metric": ["rmse", "noise", "delay@3"],
    }
    manifest = {"config_hash": "abc123", "coords": coords, "versions": {"jax": "x"}}
    return StudyResult(rng.standard_normal(shape).astype(np.float32), coords, manifest)


def test_to_xarray_selects_what_sel_selects_and_round_trips_through_netcdf(tmp_path):
    result = _result()
    ds = result.to_xarray()
    assert ds["values"].dims == DIMS
    for where in [
        dict(gain_set="set1", metric="delay@3"),
        dict(scenario="bump", joint="j3", perturbation=0.1),
        dict(seed=4, gain_set="FO25", scenario="press", metric="rmse"),
    ]:
        np.testing.assert_array_equal(ds["values"].sel(**where).values, result.sel(**where))
    assert json.loads(ds.attrs["manifest"]) == result.manifest
    path = tmp_path / "study.nc"
    ds.to_netcdf(path, engine="scipy")
    back = xr.open_dataset(path, engine="scipy")
    assert back["values"].dtype == np.float32
    np.testing.assert_array_equal(back["values"].values, result.values)  # bit for bit
    assert list(back["metric"].values) == ["rmse", "noise", "delay@3"]
    assert back.attrs["config_hash"] == "abc123"
    back.close()


def test_nanquantiles_equal_numpys_bit_for_bit():
    """The summary's quantiles by one sort equal ``np.nanquantile`` ("linear") exactly: NaNs
    anywhere, all-NaN slices, ties, one valid value, q = 0 and 1."""
    import warnings

    from momobs_jax.studies.results import nanquantiles

    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, 16, 3, 40))
    a[rng.random(a.shape) < 0.3] = np.nan
    a[0, :, 0, 0] = np.nan  # no valid seed
    a[1, :, 1, 1] = 5.0  # ties
    a[2, :, 2, 2] = np.nan
    a[2, 3, 2, 2] = 7.0  # one valid seed
    qs = (0.0, 0.05, 0.5, 0.95, 1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        expected = [np.nanquantile(a, q, axis=1) for q in qs]
    for q, got, want in zip(qs, nanquantiles(a, qs, axis=1), expected, strict=True):
        np.testing.assert_array_equal(got, want, err_msg=f"q = {q}")
