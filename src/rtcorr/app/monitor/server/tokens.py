"""Station and viewer tokens: made once, shown once, kept only as their SHA-256."""

from __future__ import annotations

import hashlib
import secrets

__all__ = ["hash_token", "new_token"]


def new_token() -> str:
    """Return a new token: 43 URL-safe characters, 256 random bits."""
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """Return what the database keeps of a token: its SHA-256, hex.

    A fast hash is enough: a token is 256 random bits, not a password to guess.
    """
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()
