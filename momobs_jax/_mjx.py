"""Importing MJX quietly: ``mujoco.mjx`` prints a line when the optional ``warp`` backend is
missing (it is not needed: we use MJX's JAX implementation)."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
