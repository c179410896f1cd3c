"""One multi-page TIFF file as a sequence: `TiffStack` (tifffile).

Each page (each 2-D plane of the file's image series) is a frame. When the series is stored
uncompressed and contiguously, as ImageJ and tifffile write stacks, the file is
memory-mapped and a frame is a slice of the map; otherwise each page is decoded when it is
asked for. Nothing is read at opening beyond the TIFF structure.

The frame rate is the ``fps`` option if given, else ImageJ's ``finterval`` (converted from
its ``tunit``) or ``fps`` entry, else unknown (times NaN). Pages of different sizes, which
only a file of several series can hold, give ``Frame(image=None, error=...)``.

A single-page ``.tif`` is a stack of one frame; a *folder* of TIFF files is an
`~rtcorr.io.sources.images.ImageFolder`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from rtcorr.io.sources._base import (
    Frame,
    FrameSequence,
    check_rate,
    describe_exception,
    fspath,
    import_optional,
    to_grey,
)
from rtcorr.io.sources.errors import SourceOpenError

__all__ = ["TiffStack"]

_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")  # classic and BigTIFF
_TIME_UNITS = {
    "s": 1.0,
    "sec": 1.0,
    "second": 1.0,
    "seconds": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "us": 1e-6,
    "µs": 1e-6,
    "ns": 1e-9,
    "min": 60.0,
    "h": 3600.0,
    "hr": 3600.0,
}


def _imagej_rate(meta: dict[str, Any] | None) -> tuple[float | None, str | None]:
    """Return (frame rate, where it came from) from ImageJ metadata."""
    if not meta:
        return None, None
    interval = meta.get("finterval")
    if interval is not None:
        unit = str(meta.get("tunit", "s")).strip().lower()
        scale = _TIME_UNITS.get(unit)
        try:
            seconds = float(interval) * scale if scale is not None else math.nan
        except (TypeError, ValueError):
            seconds = math.nan
        if math.isfinite(seconds) and seconds > 0:
            return 1.0 / seconds, f"ImageJ finterval={interval} {unit}"
    fps = meta.get("fps")
    try:
        rate = float(fps) if fps is not None else math.nan
    except (TypeError, ValueError):
        rate = math.nan
    if math.isfinite(rate) and rate > 0:
        return rate, f"ImageJ fps={fps}"
    return None, None


class TiffStack(FrameSequence):
    """A multi-page TIFF file (one or more pages) as a sequence.

    Parameters
    ----------
    source : str or path-like
        A ``.tif`` or ``.tiff`` file.
    fps : float, optional
        Frame rate in Hz; overrides the rate ImageJ metadata may give.

    Raises
    ------
    SourceOpenError
        If the file is not a readable TIFF.
    MissingDependencyError
        If tifffile is missing: ``pip install 'rtcorr[io]'``.

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib, tifffile
    >>> stack = np.arange(3 * 4 * 6, dtype=np.uint16).reshape(3, 4, 6)
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = pathlib.Path(tmp) / "stack.tif"
    ...     tifffile.imwrite(path, stack, imagej=True, metadata={"finterval": 0.01})
    ...     with TiffStack(path) as seq:
    ...         print(len(seq), seq.shape, seq.dtype, seq.frame_rate, int(seq[-1].image[0, 0]))
    3 (4, 6) uint16 100.0 48
    """

    format_name = "tiff"
    format_title = "TIFF stack"
    extensions = (".tif", ".tiff")

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept an existing ``.tif``/``.tiff`` file that starts like a TIFF."""
        path = Path(source)
        if path.suffix.lower() not in cls.extensions:
            return "not a .tif/.tiff file"
        if not path.is_file():
            return "a folder, not a TIFF file" if path.is_dir() else "does not exist"
        try:
            with open(path, "rb") as f:
                magic = f.read(4)
        except OSError as exc:
            return f"cannot read it: {describe_exception(exc)}"
        if magic not in _MAGIC:
            return f"not a TIFF file (starts with {magic!r}, not 'II*' or 'MM*')"
        return None

    def __init__(self, source: str | os.PathLike[str], *, fps: float | None = None) -> None:
        text = fspath(source)
        tifffile = import_optional("tifffile", package="tifffile", purpose="reading TIFF stacks")
        self._source = text
        self._memmap: npt.NDArray[Any] | None = None
        try:
            self._tif = tifffile.TiffFile(text)
        except Exception as exc:
            raise SourceOpenError(
                f"tiff: could not open {text!r} as a TIFF file: {describe_exception(exc)}"
            ) from exc
        try:
            self._setup(tifffile, fps)
        except Exception as exc:
            self._tif.close()
            if isinstance(exc, SourceOpenError):
                raise
            raise SourceOpenError(
                f"tiff: could not read the structure of {text!r}: {describe_exception(exc)}"
            ) from exc

    def _setup(self, tifffile: Any, fps: float | None) -> None:
        tif = self._tif
        series = tif.series
        if not series:
            raise SourceOpenError(f"tiff: {self._source!r} holds no image")
        if len(series) == 1:
            s = series[0]
            axes = s.axes
            shape = tuple(s.shape)
            row_axis = axes.index("Y")
            planar = "S" in axes[:row_axis]
            if planar:  # separate colour planes before the rows: read page by page
                self._count = len(tif.pages)
                self._per_page = True
            else:
                self._count = math.prod(shape[:row_axis])
                self._per_page = False
                self._frame_shape = shape[row_axis:]
                try:
                    mm = tifffile.memmap(self._source, series=0, mode="r")
                    self._memmap = np.asarray(mm).reshape(self._count, *self._frame_shape)
                except Exception:  # compressed, tiled or scattered: decode page by page
                    self._memmap = None
        else:  # several series: pages of different shapes; frames are pages
            self._count = len(tif.pages)
            self._per_page = True
        first = self._decode(0)
        grey = to_grey(first)
        self._shape = (int(grey.shape[0]), int(grey.shape[1]))
        self._dtype = np.dtype(grey.dtype).newbyteorder("=")
        page0 = tif.pages[0]
        bits = getattr(page0, "bitspersample", None)
        self._bit_depth = int(bits) if bits and self._dtype.kind in "ui" else None
        user_rate = check_rate(fps)
        meta = tif.imagej_metadata if tif.is_imagej else None
        file_rate, rate_from = _imagej_rate(meta)
        self._frame_rate = user_rate if user_rate is not None else file_rate
        if user_rate is not None:
            rate_from = "fps option"
        compression = getattr(page0, "compression", None)
        self._extra = {
            "pages": len(tif.pages) if not tif.is_imagej else self._count,
            "series_axes": series[0].axes,
            "imagej": bool(tif.is_imagej),
            "compression": getattr(compression, "name", str(compression)),
            "memory_mapped": self._memmap is not None,
            "frame_rate_from": rate_from,
        }

    def _decode(self, index: int) -> npt.NDArray[Any]:
        if self._memmap is not None:
            return np.array(self._memmap[index])
        if self._per_page:
            page = self._tif.pages[index]
            image = page.asarray()
            if getattr(page, "planarconfig", 1) == 2 and image.ndim == 3:
                image = np.moveaxis(image, 0, -1)
            return np.asarray(image)
        image = self._tif.asarray(key=index, series=0)
        return np.asarray(image).reshape(self._frame_shape)

    def __len__(self) -> int:
        """Return the number of frames (pages)."""
        return self._count

    def _read(self, index: int) -> Frame:
        return self._make_frame(index, self._nominal_time(index), self._decode(index))

    def _close(self) -> None:
        self._memmap = None
        self._tif.close()
