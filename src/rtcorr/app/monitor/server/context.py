"""What every part of a running server shares: its database, its store, its limits."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from rtcorr.app.monitor.server.database import Database
from rtcorr.app.monitor.server.store import DecodedImages, ImageStore

__all__ = ["Limits", "ServerContext"]


@dataclass(frozen=True)
class Limits:
    """What the server accepts.

    Attributes
    ----------
    max_upload_bytes : int
        Largest upload (an image or a log), bytes: a bigger ``Upload-Length`` is refused
        at creation (413), and no ``PATCH`` may carry the upload past it.
    max_log_bytes : int
        Largest log document, bytes.
    max_image_pixels : int
        Most pixels of an image, read from its header before it is decoded: a
        decompression bomb (a small file of a huge image) is refused unread.
    max_patch_bytes : int
        Largest body of one ``PATCH``.
    future_tolerance_s : float
        A ``captured_at`` further than this in the future (a station's clock gone wrong)
        is accepted and flagged.
    max_open_uploads : int
        Uploads a station may have in progress at once.
    """

    max_upload_bytes: int = 64 * 1024 * 1024
    max_log_bytes: int = 256 * 1024
    max_image_pixels: int = 64_000_000
    max_patch_bytes: int = 16 * 1024 * 1024
    future_tolerance_s: float = 600.0
    max_open_uploads: int = 64


@dataclass
class ServerContext:
    """A server's data folder, database, image store and limits."""

    data: Path
    db: Database
    store: ImageStore
    limits: Limits = field(default_factory=Limits)
    decoded: DecodedImages = field(default_factory=DecodedImages)

    @classmethod
    def open(
        cls, data: Path, url: str | None = None, limits: Limits | None = None
    ) -> ServerContext:
        """Open (and migrate) a server's database and store in `data`."""
        db = Database(Path(data), url)
        db.migrate()
        return cls(Path(data), db, ImageStore(Path(data)), limits or Limits())

    @property
    def uploads_dir(self) -> Path:
        """Where uploads in progress are written."""
        folder = self.data / "uploads"
        folder.mkdir(parents=True, exist_ok=True)
        return folder
