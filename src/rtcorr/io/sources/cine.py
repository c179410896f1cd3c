"""Phantom ``.cine`` recordings: `Cine` (through pims' cine reader).

pims parses the header, the setup block and the tagged blocks, and unpacks each frame
(8/16-bit, 10 and 12-bit packed; monochrome or interpolated colour) when it is asked for;
nothing else is read. Colour frames are converted to grey (BT.601 weights). Compressed and
uninterpolated (raw Bayer) cines are refused: export them uncompressed from PCC.

*Times.* A cine records each frame's time in its ``image_time_only`` tagged block
(seconds since 1970 and a 32-bit fraction). A frame's time is its stamp minus the first
frame's. A cine without that block falls back to ``index / frame_rate``. A stamp that does
not follow its predecessor within reason (not later, or more than
``max(1000 frame periods, 1 hour)`` later, as in a file whose last entry was never
written) is replaced by the time the frame rate gives after the last good stamp; such
frames say so in their metadata (``time_source``) and the source's metadata lists them
(``implausible_time_stamps``). The frame rate is the setup's ``FrameRate``; the bit depth
is ``RealBPP``, the sensor's (10 bits stored in uint16, say).
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rtcorr.io.sources._base import (
    Frame,
    FrameSequence,
    describe_exception,
    fspath,
    import_optional,
)
from rtcorr.io.sources.errors import SourceOpenError

__all__ = ["Cine"]

_COMPRESSION = {0: "none", 1: "JPEG", 2: "uninterpolated (raw Bayer)"}
# A stamp more than this many frame periods (and more than _MAX_GAP_S) after the last good
# one is taken for garbage rather than a pause of the recording.
_MAX_PERIODS = 1000
_MAX_GAP_S = 3600.0


@functools.cache
def _reader_class() -> Any:
    """Pims' Cine, made to open files without time or exposure blocks."""
    pims_cine = import_optional("pims.cine", package="pims", purpose="reading Phantom .cine files")

    class _Cine(pims_cine.Cine):  # type: ignore[misc,name-defined]
        def _read_tagged_blocks(self) -> dict[str, Any]:
            blocks = super()._read_tagged_blocks() or {}
            blocks.setdefault("image_time_only", None)
            blocks.setdefault("exposure_only", None)
            return dict(blocks)

    return _Cine


def cine_times(
    stamps: list[tuple[Any, float]] | None, count: int, frame_rate: float | None
) -> tuple[list[float], list[str], list[int]]:
    """Return each frame's time, where it came from, and the implausible stamps replaced.

    Parameters
    ----------
    stamps : list of (datetime, float) or None
        pims' ``frame_time_stamps``: whole seconds as a datetime and the fraction.
    count : int
        Number of frames.
    frame_rate : float or None
        The nominal rate in Hz.

    Returns
    -------
    times : list of float
        Seconds since the first frame.
    sources : list of str
        ``"time block"`` or ``"frame rate"`` for each frame.
    replaced : list of int
        Indices whose stamp was implausible and replaced from the frame rate.
    """
    if not stamps or len(stamps) < count:
        nominal = [i / frame_rate if frame_rate else math.nan for i in range(count)]
        return nominal, ["frame rate"] * count, []
    absolute = [when.timestamp() + fraction for when, fraction in stamps[:count]]
    times = [0.0] * count
    sources = ["time block"] * count
    replaced: list[int] = []
    good = 0
    for i in range(1, count):
        step = absolute[i] - absolute[good]
        expected = (i - good) / frame_rate if frame_rate else math.inf
        limit = max(_MAX_PERIODS * expected, _MAX_GAP_S)
        if 0 < step <= limit:
            times[i] = absolute[i] - absolute[0]
            good = i
        elif frame_rate:
            times[i] = times[good] + (i - good) / frame_rate
            sources[i] = "frame rate"
            replaced.append(i)
        else:
            times[i] = math.nan
            sources[i] = "none"
            replaced.append(i)
    return times, sources, replaced


class Cine(FrameSequence):
    """A Phantom ``.cine`` file as a sequence.

    Parameters
    ----------
    source : str or path-like
        The ``.cine`` file.

    Raises
    ------
    SourceOpenError
        If the header cannot be read, or the cine is compressed or uninterpolated.
    MissingDependencyError
        If pims is missing: ``pip install 'rtcorr[io]'``.
    """

    format_name = "cine"
    format_title = "Phantom cine"
    extensions = (".cine",)

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept an existing ``.cine`` file that starts with ``CI``."""
        path = Path(source)
        if path.suffix.lower() not in cls.extensions:
            return "not a .cine file"
        if not path.is_file():
            return "does not exist"
        try:
            with open(path, "rb") as f:
                magic = f.read(2)
        except OSError as exc:
            return f"cannot read it: {describe_exception(exc)}"
        if magic != b"CI":
            return f"not a Phantom cine (starts with {magic!r}, not b'CI')"
        return None

    def __init__(self, source: str | os.PathLike[str]) -> None:
        text = fspath(source)
        reader = _reader_class()
        self._source = text
        try:
            self._cine = reader(text)
        except Exception as exc:
            raise SourceOpenError(
                f"cine: could not read the header of {text!r} ({describe_exception(exc)}); "
                "is the file complete?"
            ) from exc
        try:
            self._setup()
        except Exception:
            self._cine.close()
            raise

    def _setup(self) -> None:
        cine = self._cine
        text = self._source
        compression = int(cine.compression)
        colour = int(cine.cfa) != 0
        if compression != 0:
            raise SourceOpenError(
                f"cine: {text!r} is {_COMPRESSION.get(compression, compression)}-compressed; "
                "only uncompressed cines are read: export it uncompressed from PCC"
            )
        setup = cine.setup_fields_dict
        width, height = (int(n) for n in cine.frame_shape)
        self._count = len(cine)
        self._shape = (height, width)
        self._dtype = np.dtype(cine.pixel_type)
        rate = float(setup.get("frame_rate", 0) or 0)
        self._frame_rate = rate if rate > 0 else None
        real_bpp = int(setup.get("real_bpp", 0) or 0)
        stored = int(cine.bitmapinfo_dict["bi_bit_count"]) // (3 if colour else 1)
        self._bit_depth = real_bpp or stored
        self._times, self._time_sources, replaced = cine_times(
            cine.frame_time_stamps, self._count, self._frame_rate
        )
        self._exposures = cine.all_exposures
        stamps = cine.frame_time_stamps
        self._unix = (
            [when.timestamp() + fraction for when, fraction in stamps]
            if stamps and len(stamps) >= self._count
            else None
        )
        trigger = cine.trigger_time
        self._extra = {
            "camera_serial": setup.get("serial"),
            "camera_version": setup.get("camera_version"),
            "software_version": setup.get("software_version"),
            "colour": colour,
            "stored_bits": stored,
            "real_bpp": real_bpp or None,
            "shutter_ns": setup.get("shutter_ns"),
            "trigger_frame": setup.get("trig_frame"),
            "first_image_no": cine.header_dict.get("first_image_no"),
            "total_image_count": cine.header_dict.get("total_image_count"),
            "trigger_time": trigger["datetime"].isoformat()
            + f" + {trigger['second_fraction']:.9f} s",
            "time_stamps": "time block" if self._unix is not None else "frame rate",
            "implausible_time_stamps": replaced,
            "description": setup.get("description") or None,
        }

    def _description_extra(self) -> str:
        if self._extra["implausible_time_stamps"]:
            n = len(self._extra["implausible_time_stamps"])
            return f" ({n} implausible time stamp(s) replaced from the frame rate)"
        return ""

    def __len__(self) -> int:
        """Return the number of frames."""
        return self._count

    def _time(self, index: int) -> float:
        return self._times[index]

    def _read(self, index: int) -> Frame:
        meta: dict[str, Any] = {"time_source": self._time_sources[index]}
        if self._exposures is not None and index < len(self._exposures):
            meta["exposure_s"] = float(self._exposures[index])
        if self._unix is not None:
            meta["unix_time"] = self._unix[index]
        # pims' get_frame() needs the time and exposure blocks; _get_frame() reads pixels only.
        raw = np.asarray(self._cine._get_frame(index))
        return self._make_frame(index, self._times[index], raw, meta)

    def _close(self) -> None:
        self._cine.close()
