"""Photron high-speed recordings, ``.cih``/``.cihx`` + ``.mraw``: `Photron` (pyMRAW).

The header is parsed by pyMRAW (``get_cih``, ``check_exceptions``); the ``.mraw`` beside it
is memory-mapped and never read whole: 8 and 16-bit frames are mapped as pyMRAW's
``load_images`` maps them (a `numpy.memmap` in native byte order), 12-bit packed files as
bytes from which each frame's 1.5 bytes per pixel are unpacked by pyMRAW's own
``nb_read_uint12`` when the frame is asked for. (``pyMRAW.load_video`` unpacks a 12-bit
file whole, which a long recording does not fit.) The map covers 64 MB of the file at a
time, so that a long recording read to its end leaves no more than that resident. A frame
is returned as an ordinary array, a copy of its slice of the map.

*Honest times.* A Photron camera records at ``Record Rate(fps)`` and may save only every
``Save Step``-th frame (``skipFrame`` in a ``.cihx``). Consecutive saved frames are then
``save_step / record_rate`` s apart: the sequence's `frame_rate` is
``record_rate / save_step`` and frame ``i`` is at ``i * save_step / record_rate`` s. The
shared showcase file, recorded at 15,000 fps with a save step of 100, is a 150 fps
sequence, its frames 6.667 ms apart.

An ``.mraw`` shorter than the header says gives ``Frame(image=None, error=...)`` for the
frames it lacks. Only monochrome recordings are read (pyMRAW's limit).
"""

from __future__ import annotations

import os
import warnings
import xml.etree.ElementTree as ElementTree
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from rtcorr.io.sources._base import (
    Frame,
    FrameSequence,
    describe_exception,
    fspath,
    import_optional,
)
from rtcorr.io.sources.errors import SourceOpenError

#: Bytes of the file mapped at a time.
_WINDOW_BYTES = 64 * 2**20

__all__ = ["Photron"]


def _mraw_beside(path: Path) -> Path | None:
    for suffix in (".mraw", ".MRAW"):
        candidate = path.with_suffix(suffix)
        if candidate.is_file():
            return candidate
    return None


def _cihx_save_step(path: Path) -> int | None:
    """Return ``frameInfo/skipFrame`` of a ``.cihx`` (the save step), or None."""
    data = path.read_bytes()
    start, end = data.find(b"<cih>"), data.rfind(b"</cih>")
    if start < 0 or end < 0:
        return None
    root = ElementTree.fromstring(data[start : end + len(b"</cih>")].decode("utf-8", "ignore"))
    text = root.findtext("frameInfo/skipFrame")
    return int(text) if text and text.strip().lstrip("-").isdigit() else None


def _check_header(cih: dict[str, Any], text: str) -> None:
    """Refuse what pyMRAW cannot read, with a clearer message than its own."""
    file_format = str(cih.get("File Format", "MRaw")).strip()
    if file_format.lower() != "mraw":
        raise SourceOpenError(
            f"photron: {text!r} describes a recording saved as {file_format!r}, not MRaw: "
            "open the saved images (their folder) instead"
        )
    side = str(cih.get("EffectiveBit Side", "Lower")).strip()
    if side.lower() not in ("lower", "higher"):
        raise SourceOpenError(
            f"photron: 'EffectiveBit Side : {side}' in {text!r} is neither Lower nor Higher"
        )


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if number == number else None


class Photron(FrameSequence):
    """A Photron ``.cih``/``.cihx`` + ``.mraw`` recording, memory-mapped.

    Parameters
    ----------
    source : str or path-like
        The ``.cih`` or ``.cihx`` header; the ``.mraw`` of the same name must be beside it.

    Raises
    ------
    SourceOpenError
        If the header cannot be parsed, lacks an entry, or describes a colour or
        unsupported recording, or the ``.mraw`` holds no complete frame.
    MissingDependencyError
        If pyMRAW is missing: ``pip install 'rtcorr[io]'``.

    Notes
    -----
    `metadata` holds the camera's facts: ``record_rate``, ``save_step``, ``shutter``,
    ``camera``, ``date``, ``time``, ``start_frame``, ``trigger_mode``,
    ``effective_bit_depth`` and ``effective_bit_side``. Each frame's metadata gives its
    ``camera_frame``, ``start_frame + i * save_step``, the number the camera gave it.
    """

    format_name = "photron"
    format_title = "Photron MRAW"
    extensions = (".cih", ".cihx")

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept a ``.cih``/``.cihx`` file with its ``.mraw`` beside it."""
        path = Path(source)
        if path.suffix.lower() not in cls.extensions:
            return "not a .cih/.cihx file"
        if not path.is_file():
            return "does not exist"
        if _mraw_beside(path) is None:
            return f"no .mraw beside it (expected {path.with_suffix('.mraw')})"
        return None

    def __init__(self, source: str | os.PathLike[str]) -> None:
        text = fspath(source)
        pymraw = import_optional("pyMRAW", package="pyMRAW", purpose="reading Photron MRAW files")
        path = Path(text)
        self._source = text
        mraw = _mraw_beside(path)
        if mraw is None:
            raise SourceOpenError(
                f"photron: no .mraw beside {text!r} (expected {path.with_suffix('.mraw')})"
            )
        if path.suffix not in (".cih", ".cihx"):
            raise SourceOpenError(
                f"photron: pyMRAW reads only lower-case .cih/.cihx names; rename {path.name!r} "
                f"to {path.stem + path.suffix.lower()!r}"
            )
        try:
            with warnings.catch_warnings():
                # pyMRAW warns "Not 12bit image!" for every 8 or 16-bit file: not news.
                warnings.filterwarnings("ignore", message="Not 12bit image")
                cih = pymraw.get_cih(text)
                _check_header(cih, text)
                pymraw.check_exceptions(cih)
            rows = int(cih["Image Height"])
            cols = int(cih["Image Width"])
            total = int(cih["Total Frame"])
            bits = int(cih["Color Bit"])
        except KeyError as exc:
            raise SourceOpenError(f"photron: the header {text!r} lacks the entry {exc}") from exc
        except SourceOpenError:
            raise
        except Exception as exc:
            raise SourceOpenError(
                f"photron: could not parse the header {text!r}: {describe_exception(exc)}"
            ) from exc
        colour = str(cih.get("Color Type", "Mono")).strip().lower()
        if colour not in ("mono", "monochrome"):
            raise SourceOpenError(
                f"photron: {text!r} is a colour recording "
                f"('Color Type : {cih.get('Color Type')}'); "
                "pyMRAW reads monochrome MRAW only: save it from PFV as monochrome"
            )
        if bits not in (8, 12, 16):
            raise SourceOpenError(f"photron: 'Color Bit : {bits}' is not 8, 12 or 16")
        if path.suffix == ".cihx":
            save_step = _cihx_save_step(path) or 1
        else:
            save_step = int(_number(cih.get("Save Step", 1)) or 1)
        if save_step < 1:
            raise SourceOpenError(f"photron: 'Save Step : {save_step}' in {text!r} is not >= 1")
        record_rate = _number(cih.get("Record Rate(fps)"))
        if record_rate is not None and record_rate <= 0:
            record_rate = None

        if bits == 12 and (rows * cols) % 2:
            raise SourceOpenError(
                f"photron: a 12-bit frame of {cols}x{rows} px is not a whole number of bytes"
            )
        frame_bytes = rows * cols * bits // 8
        size = mraw.stat().st_size
        available = min(total, size // frame_bytes)
        if available < 1:
            raise SourceOpenError(
                f"photron: {mraw} ({size} bytes) holds no complete frame of {frame_bytes} bytes"
            )
        self._bits = bits
        self._frame_bytes = frame_bytes
        self._available = available
        self._count = total
        self._unpack12 = pymraw.nb_read_uint12
        self._shape = (rows, cols)
        self._mraw = mraw
        # The file is mapped a window at a time: the pages of a map count in the process's
        # resident memory once read, so a whole-file map of a long recording would grow
        # it by the file's size as the frames go by.
        self._window_frames = max(1, _WINDOW_BYTES // frame_bytes)
        self._window_start = -1
        self._window: npt.NDArray[Any] | None = None
        try:
            self._map(0)
        except Exception as exc:
            raise SourceOpenError(
                f"photron: could not map {mraw}: {describe_exception(exc)}"
            ) from exc

        self._dtype = np.dtype(np.uint8 if bits == 8 else np.uint16)
        self._bit_depth = bits
        self._record_rate = record_rate
        self._save_step = save_step
        self._frame_rate = record_rate / save_step if record_rate else None
        self._start_frame = int(_number(cih.get("Start Frame", 0)) or 0)
        self._extra = {
            "mraw": str(mraw),
            "record_rate": record_rate,
            "save_step": save_step,
            "shutter": cih.get("Shutter Speed(s)"),
            "camera": cih.get("Camera Type"),
            "date": cih.get("Date"),
            "time": cih.get("Time"),
            "start_frame": self._start_frame,
            "trigger_mode": cih.get("Trigger Mode"),
            "original_total_frame": cih.get("Original Total Frame"),
            "effective_bit_depth": cih.get("EffectiveBit Depth"),
            "effective_bit_side": cih.get("EffectiveBit Side"),
            "memory_mapped": True,
            "missing_frames": total - available,
        }

    def _description_extra(self) -> str:
        if self._record_rate is None:
            return ""
        return f" (recorded at {self._record_rate:g} fps, save step {self._save_step})"

    @property
    def record_rate(self) -> float | None:
        """The camera's recording rate in Hz (``Record Rate(fps)``)."""
        return self._record_rate

    @property
    def save_step(self) -> int:
        """Every ``save_step``-th recorded frame was saved."""
        return self._save_step

    def __len__(self) -> int:
        """Return the number of frames the header announces."""
        return self._count

    def _time(self, index: int) -> float:
        if self._record_rate is None:
            return float("nan")
        return index * self._save_step / self._record_rate

    def _read(self, index: int) -> Frame:
        meta = {"camera_frame": self._start_frame + index * self._save_step}
        if index >= self._available:
            return self._bad_frame(
                index,
                self._time(index),
                f"frame {index} is missing: {self._mraw} holds only {self._available} of the "
                f"{self._count} frames its header announces (truncated copy?)",
                meta,
            )
        if not self._window_start <= index < self._window_start + self._window_frames:
            self._map(index)
        assert self._window is not None
        data = self._window[index - self._window_start]
        if self._bits == 12:
            image = np.asarray(self._unpack12(np.asarray(data))).reshape(self._shape)
        else:
            image = np.array(data)
        return self._make_frame(index, self._time(index), image, meta)

    def _map(self, index: int) -> None:
        """Map the window of frames that holds frame `index`, unmapping the last one."""
        start = index - index % self._window_frames
        count = min(self._window_frames, self._available - start)
        self._window = None
        if self._bits == 12:
            shape: tuple[int, ...] = (count, self._frame_bytes)
            dtype: Any = np.uint8
        else:
            shape, dtype = (count, *self._shape), np.uint8 if self._bits == 8 else np.uint16
        # Native byte order, as pyMRAW's load_images maps 16-bit files.
        self._window = np.memmap(
            self._mraw, dtype=dtype, mode="r", offset=start * self._frame_bytes, shape=shape
        )
        self._window_start = start

    def _close(self) -> None:
        self._window = None
