"""Images on disk, content-addressed: ``DATA/images/ab/abcdef….EXT`` by SHA-256.

A file is written under a temporary name, flushed to disk and renamed into place, so a
crash leaves either the whole file or none; the same bytes sent twice are stored once.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

__all__ = ["ImageStore", "sha256_of"]

_HEX = re.compile(r"[0-9a-f]{64}")


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    """Return the SHA-256 of a file, as 64 lower-case hex digits."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


class ImageStore:
    """The data folder's ``images/``: files by SHA-256.

    Parameters
    ----------
    data : Path
        The server's data folder.
    """

    def __init__(self, data: Path) -> None:
        self.root = Path(data) / "images"
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str, suffix: str = "") -> Path:
        """Return where the file of `sha256` is (or would be) kept.

        Raises
        ------
        ValueError
            If `sha256` is not 64 lower-case hex digits (a name that could leave the folder).
        """
        if not _HEX.fullmatch(sha256):
            raise ValueError(f"not a SHA-256 (64 lower-case hex digits): {sha256[:80]!r}")
        return self.root / sha256[:2] / f"{sha256}{suffix}"

    def find(self, sha256: str) -> Path | None:
        """Return the stored file of `sha256`, whatever its suffix, or None."""
        folder = self.path(sha256).parent
        if not folder.is_dir():
            return None
        for candidate in folder.iterdir():
            if candidate.name.split(".")[0] == sha256:
                return candidate
        return None

    def put(self, source: Path, sha256: str, suffix: str) -> Path:
        """Move a complete, checked file into the store (atomically); return its path.

        A file already stored under `sha256` is kept and `source` removed.
        """
        target = self.path(sha256, suffix)
        if target.exists():
            source.unlink(missing_ok=True)
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(source, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(source, target)
        return target
