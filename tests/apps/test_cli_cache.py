"""The command line keeps JAX's persistent compilation cache in the user's cache folder."""

import jax

from momobs_jax.apps import cli


def test_cli_turns_on_the_user_cache_and_respects_the_opt_outs(monkeypatch, tmp_path):
    before = (
        jax.config.jax_compilation_cache_dir,
        jax.config.jax_persistent_cache_min_compile_time_secs,
    )
    try:
        for name in ("JAX_COMPILATION_CACHE_DIR", "MOMOBS_NO_CACHE"):
            monkeypatch.delenv(name, raising=False)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("MOMOBS_NO_CACHE", "1")
        cli._compilation_cache()
        assert jax.config.jax_compilation_cache_dir is None
        monkeypatch.delenv("MOMOBS_NO_CACHE")
        monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "")  # JAX's own switch: left to JAX
        cli._compilation_cache()
        assert jax.config.jax_compilation_cache_dir is None
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
        cli._compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "momobs-jax" / "jax")
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
