"""The command line keeps JAX's persistent compilation cache in the user's cache folder."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

STUDY = """
[study]
robot = "point_mass"
duration = 0.4
seeds = 2
chunk = 2
settle = 0.1
thresholds = [0.5]

[[scenarios]]
type = "free"

[gains.FO25]
K = 25.0
"""


def _run(tmp_path, out, **env):
    config = tmp_path / "study.toml"
    config.write_text(STUDY)
    environ = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    environ.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), **env)
    cmd = [sys.executable, "-m", "momobs_jax.apps.cli", "study", str(config), "--out",
           str(tmp_path / out), "--quiet"]  # fmt: skip
    subprocess.run(cmd, env=environ, cwd=ROOT, check=True, timeout=600, capture_output=True)


@pytest.mark.slow
def test_cli_fills_the_user_cache_and_opts_out(tmp_path):
    cache = tmp_path / "xdg" / "momobs-jax" / "jax"
    _run(tmp_path, "off", MOMOBS_NO_CACHE="1")
    assert not cache.exists()
    _run(tmp_path, "on")
    entries = list(cache.iterdir())
    assert entries, "no compiled executable was cached"
