"""A video file as a sequence: `Video` (PyAV, the FFmpeg libraries).

Any container and codec FFmpeg decodes: FFV1 (lossless, 8 and 16-bit grey ``gray`` and
``gray16le``, or colour), H.264, MJPEG, and more. The first video stream is read.

*Grey.* Grey pixel formats are read as they are (uint8, or uint16 beyond 8 bits). For YUV
formats the image is the luma plane, which is the luminance the codec stored, brought to
full range by FFmpeg's scaler; RGB formats are converted with the BT.601 weights like
every other source. Lossy codecs (all but FFV1, HuffYUV, UT Video, PNG, raw...) are read
with a `LossyFormatWarning`: their compression biases DIC (thesis section 2.5).

*Times.* A frame's time is its presentation time stamp times the stream's time base,
counted from the first frame: the real timing of the file, variable frame rate included.

*Random access.* Reading frames in order decodes straight through. A jump seeks to the
key frame before the wanted frame and decodes forward to it, using an index of the
packets' time stamps built once, on the first jump, by reading the packets without
decoding them. The length is the stream's frame count from the container, or the number
of packets counted once (the same pass) when the container does not say.
"""

from __future__ import annotations

import os
import warnings
from fractions import Fraction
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
from rtcorr.io.sources.errors import LossyFormatWarning, SourceOpenError

__all__ = ["VIDEO_EXTENSIONS", "Video"]

VIDEO_EXTENSIONS = (
    ".avi",
    ".mkv",
    ".mp4",
    ".m4v",
    ".mov",
    ".webm",
    ".mpg",
    ".mpeg",
    ".ts",
    ".mts",
    ".wmv",
    ".flv",
    ".ogv",
    ".nut",
    ".mxf",
    ".y4m",
)

#: Codecs that keep every pixel value.
LOSSLESS_CODECS = frozenset(
    {
        "ffv1",
        "ffvhuff",
        "huffyuv",
        "utvideo",
        "magicyuv",
        "png",
        "apng",
        "rawvideo",
        "qtrle",
        "tiff",
        "zlib",
        "zmbv",
        "v210",
        "v410",
        "y41p",
        "yuv4",
        "r210",
        "r10k",
        "bmp",
        "dpx",
        "lagarith",
    }
)

_RGB_PREFIXES = (
    "rgb",
    "bgr",
    "argb",
    "abgr",
    "rgba",
    "bgra",
    "0rgb",
    "0bgr",
    "gbr",
    "x2rgb",
    "x2bgr",
)


def _output_format(pix_fmt: str, bits: int) -> tuple[str, str]:
    """Return (kind, the format to ask FFmpeg for) for a decoder pixel format."""
    wide = bits > 8
    if pix_fmt.startswith(("gray", "ya", "mono")):
        return "grey", "gray16le" if wide else "gray"
    if pix_fmt.startswith(_RGB_PREFIXES) or pix_fmt in ("pal8",):
        return "rgb", "rgb48le" if wide else "rgb24"
    return "luma", "gray16le" if wide else "gray"


class Video(FrameSequence):
    """A video file as a sequence, decoded with PyAV.

    Parameters
    ----------
    source : str or path-like
        A video file (``.avi``, ``.mkv``, ``.mp4``, ``.mov``, ...).

    Raises
    ------
    SourceOpenError
        If FFmpeg cannot open the file or it holds no video stream.
    MissingDependencyError
        If PyAV is missing: ``pip install 'rtcorr[io]'``.

    Warns
    -----
    LossyFormatWarning
        When the codec is lossy (H.264, MJPEG, ...).
    """

    format_name = "video"
    format_title = "video"
    extensions = VIDEO_EXTENSIONS

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept an existing file whose extension is a video container's."""
        path = Path(source)
        if path.suffix.lower() not in cls.extensions:
            return f"not a video file ({', '.join(cls.extensions[:8])}, ...)"
        if not path.is_file():
            return "a folder, not a video file" if path.is_dir() else "does not exist"
        return None

    def __init__(self, source: str | os.PathLike[str]) -> None:
        text = fspath(source)
        self._av = import_optional("av", package="av", purpose="reading video files")
        self._source = text
        try:
            self._container = self._av.open(text)
        except Exception as exc:
            raise SourceOpenError(
                f"video: FFmpeg could not open {text!r}: {describe_exception(exc)}"
            ) from exc
        try:
            self._setup()
        except Exception as exc:
            self._container.close()
            if isinstance(exc, SourceOpenError):
                raise
            raise SourceOpenError(
                f"video: could not read the video stream of {text!r}: {describe_exception(exc)}"
            ) from exc

    def _setup(self) -> None:
        container = self._container
        if not container.streams.video:
            raise SourceOpenError(f"video: {self._source!r} holds no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        self._stream = stream
        self._time_base = Fraction(stream.time_base) if stream.time_base else None
        rate = stream.average_rate or stream.guessed_rate
        self._frame_rate = float(rate) if rate else None
        codec = stream.codec_context
        pix_fmt = codec.format.name if codec.format is not None else "yuv420p"
        bits = max((c.bits for c in codec.format.components), default=8) if codec.format else 8
        self._kind, self._out = _output_format(pix_fmt, bits)
        self._bit_depth = bits
        self._codec = codec.name
        self._pts_index: list[int] | None = None
        count = int(stream.frames or 0)
        if count <= 0:
            self._pts_index = self._index_packets()
            count = len(self._pts_index)
        if count <= 0:
            raise SourceOpenError(f"video: {self._source!r} holds no video frame")
        self._count = count
        # Decode the first frame: its size and dtype are the source's, its pts is time 0.
        self._decoder: Any = None
        self._pending: Any = None
        self._next = 0
        first = self._decode_next()
        if first is None:
            raise SourceOpenError(f"video: no frame of {self._source!r} could be decoded")
        self._pending = first
        self._pts0 = first.pts
        image = np.asarray(first.to_ndarray(format=self._out))
        if image.ndim == 3:
            image = image[..., 0]
        self._shape = (int(image.shape[0]), int(image.shape[1]))
        self._dtype = np.dtype(image.dtype)
        lossless = self._codec in LOSSLESS_CODECS
        self._extra = {
            "container": container.format.name,
            "codec": self._codec,
            "pixel_format": pix_fmt,
            "grey_from": {"grey": "grey pixels", "luma": "luma plane", "rgb": "RGB, BT.601"}[
                self._kind
            ],
            "lossless": lossless,
            "time_base": str(self._time_base) if self._time_base else None,
            "frame_count_from": "container" if stream.frames else "packets counted",
        }
        if not lossless:
            warnings.warn(
                f"{self._source} is {self._codec}, a lossy codec: its compression smooths "
                "the speckle pattern and adds block artefacts that bias DIC displacements "
                "(thesis section 2.5); record lossless (FFV1, or PNG/TIFF images) instead",
                LossyFormatWarning,
                stacklevel=4,
            )

    def _index_packets(self) -> list[int]:
        """Return the sorted presentation time stamps of every packet of the stream."""
        stamps: list[int] = []
        with self._av.open(self._source) as container:
            stream = container.streams.video[0]
            for packet in container.demux(stream):
                stamp = packet.pts if packet.pts is not None else packet.dts
                if stamp is not None and packet.size:
                    stamps.append(int(stamp))
        stamps.sort()
        return stamps

    def _decode_next(self) -> Any:
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        if self._decoder is None:
            self._decoder = self._container.decode(self._stream)
        return next(self._decoder, None)

    def _seek(self, index: int) -> None:
        if self._pts_index is None:
            self._pts_index = self._index_packets()
        self._pending = None
        if index >= len(self._pts_index):
            raise EOFError(
                f"the container says {self._count} frames but holds {len(self._pts_index)}"
            )
        target = self._pts_index[index]
        self._container.seek(target, stream=self._stream, backward=True, any_frame=False)
        self._decoder = self._container.decode(self._stream)
        while True:
            frame = next(self._decoder, None)
            if frame is None:
                raise EOFError(f"the video ended before frame {index} (pts {target})")
            if frame.pts is None or frame.pts >= target:
                break
        if frame.pts is not None and frame.pts != target:
            raise EOFError(f"seeking found pts {frame.pts}, not {target}: a frame is missing")
        self._pending = frame
        self._next = index

    def _time(self, index: int) -> float:
        if self._pts_index is not None and index < len(self._pts_index) and self._time_base:
            return float((self._pts_index[index] - self._pts_index[0]) * self._time_base)
        return self._nominal_time(index)

    def __len__(self) -> int:
        """Return the number of frames."""
        return self._count

    def _read(self, index: int) -> Frame:
        try:
            if index != self._next:
                self._seek(index)
            frame = self._decode_next()
            if frame is None:
                raise EOFError(
                    f"the video ended after {index} frames; the container says {self._count}"
                )
            self._next = index + 1
        except Exception:
            self._next = -1  # the decoder's position is unknown: seek next time
            raise
        pts = frame.pts
        if pts is not None and self._pts0 is not None and self._time_base:
            time = float((pts - self._pts0) * self._time_base)
        else:
            time = self._time(index)
        image = frame.to_ndarray(format=self._out)
        return self._make_frame(
            index, time, image, {"pts": pts, "key_frame": bool(frame.key_frame)}
        )

    def _close(self) -> None:
        self._decoder = None
        self._pending = None
        self._container.close()
