"""Reading TOML configuration files with errors that say what to fix."""

from __future__ import annotations

import tomllib
from pathlib import Path


def read_toml(path, what: str, hint: str, error: type[Exception] = ValueError) -> dict:
    """Parse ``path``; ``FileNotFoundError`` (with ``hint``) if missing, ``error`` if not TOML."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at '{path}'; {hint}")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML ({err})") from err
