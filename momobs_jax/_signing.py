"""Signatures of what the package writes and later trusts: HMAC-SHA256 under the user's key.

A checksum that anyone can recompute proves integrity, not origin: a forged study chunk with
a recomputed SHA-256 was accepted. Files that are *resumed from* (a study's chunks) are
therefore signed with a secret only the user can read, and the signature covers the study's
identity, so a chunk of another study or an edited one never verifies.

The key: ``MOMOBS_SIGNING_KEY`` (hex, for several hosts that share a study folder), else
``$XDG_CONFIG_HOME/momobs-jax/signing.key`` (``~/.config/...``), 32 random bytes created on
first use in a folder of mode 0700 with the file of mode 0600. A key file or folder that
another user owns, or that others may read or write, or that is a symbolic link, is refused
with one line naming it: a key others can read signs nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from momobs_jax import _atomic

ENV = "MOMOBS_SIGNING_KEY"


class SigningKeyError(ValueError):
    """The signing key cannot be used safely; the message names the file and the fix."""


def key_path() -> Path:
    home = os.environ.get("XDG_CONFIG_HOME") or os.path.expanduser("~/.config")
    return Path(home) / "momobs-jax" / "signing.key"


def _private(path: Path, kind: str, mode: int) -> None:
    """Refuse ``path`` unless it is this user's, not a link, with no access for others."""
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise SigningKeyError(
            f"{path} is a symbolic link; the {kind} must be a real one: remove it"
        )
    if st.st_uid != os.getuid():
        raise SigningKeyError(
            f"{path} belongs to another user (uid {st.st_uid}); the {kind} must be yours: "
            f"remove it, or set {ENV}"
        )
    if stat.S_IMODE(st.st_mode) & ~mode:
        raise SigningKeyError(
            f"{path} has mode {stat.S_IMODE(st.st_mode):o}; others may use it: chmod "
            f"{mode:o} it (or remove it, a new key is made)"
        )


def signing_key() -> bytes:
    """The user's key (module docstring), made on first use."""
    given = os.environ.get(ENV)
    if given:
        try:
            key = bytes.fromhex(given)
        except ValueError:
            raise SigningKeyError(f"{ENV} must be a hex string (e.g. 64 hex digits)") from None
        if len(key) < 16:
            raise SigningKeyError(f"{ENV} must hold at least 16 bytes (32 hex digits)")
        return key
    path = key_path()
    folder = path.parent
    if not folder.exists():
        folder.mkdir(parents=True, mode=0o700, exist_ok=True)
    _private(folder, "key's folder", 0o700)
    if not path.exists() and not path.is_symlink():
        fd = _atomic.exclusive(path, secrets.token_bytes(32).hex(), mode=0o600)
        if fd is not None:
            os.close(fd)
    _private(path, "signing key", 0o600)
    try:
        key = bytes.fromhex(path.read_text().strip())
    except (ValueError, UnicodeDecodeError):
        raise SigningKeyError(f"{path} is not a key (hex); remove it, a new one is made") from None
    if len(key) < 16:
        raise SigningKeyError(f"{path} holds too short a key; remove it, a new one is made")
    return key


def sign(*parts: bytes | str) -> str:
    """HMAC-SHA256 of the parts (each length-prefixed, so their boundaries are signed too)."""
    mac = hmac.new(signing_key(), digestmod=hashlib.sha256)
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        mac.update(len(b).to_bytes(8, "little"))
        mac.update(b)
    return mac.hexdigest()


def verify(signature: str, *parts: bytes | str) -> bool:
    return hmac.compare_digest(str(signature), sign(*parts))
