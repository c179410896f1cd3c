"""Images on disk, content-addressed: ``DATA/images/ab/abcdef….EXT`` by SHA-256.

A file is written under a temporary name, flushed to disk and renamed into place, so a
crash leaves either the whole file or none; the same bytes sent twice are stored once.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

__all__ = ["DecodedImages", "ImageStore", "sha256_of"]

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

    def put(self, source: Path, sha256: str, suffix: str, *, synced: bool = False) -> Path:
        """Move a complete, checked file into the store (atomically); return its path.

        A file already stored under `sha256` is kept and `source` removed. `synced`: the
        caller has flushed `source` to disk already (an upload, at its last offset).
        """
        target = self.path(sha256, suffix)
        if target.exists():
            source.unlink(missing_ok=True)
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        if not synced:
            with open(source, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(source, target)
        return target


class DecodedImages:
    """Images just decoded by the upload's checks, kept for their analysis (once each).

    An upload is decoded to prove it is an image; its analysis, a moment later in the same
    process, takes the pixels from here instead of decoding the file again (a 640 × 480
    PNG: 4 ms, a fifth of the server's work on it). Bounded: the oldest go first, so a
    worker far behind decodes from the store as a worker of another process does.

    Parameters
    ----------
    max_bytes : int
        The pixels kept, at most.
    """

    def __init__(self, max_bytes: int = 64 * 1024 * 1024) -> None:
        self.max_bytes = max_bytes
        self._kept: OrderedDict[str, Any] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def put(self, sha256: str, pixels: Any) -> None:
        """Keep an image's pixels (not if they alone are over the bound)."""
        size = int(pixels.nbytes)
        if size > self.max_bytes:
            return
        with self._lock:
            if sha256 in self._kept:
                return
            self._kept[sha256] = pixels
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, oldest = self._kept.popitem(last=False)
                self._bytes -= int(oldest.nbytes)

    def take(self, sha256: str) -> Any | None:
        """Return an image's pixels and forget them; None when they are not kept."""
        with self._lock:
            pixels = self._kept.pop(sha256, None)
            if pixels is not None:
                self._bytes -= int(pixels.nbytes)
            return pixels
