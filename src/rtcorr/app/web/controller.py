"""The live measurement app without its web page: `Controller`.

Everything the browser app does is here, in plain Python, so that it is tested without
HTTP and scripts may use it directly:

* one **acquisition thread** owns the source (a camera can be opened once). A live
  stream (a camera, the endless simulated specimen) runs all the time: each frame becomes
  the live view's latest frame and, while a measurement runs, is offered to its
  :class:`~rtcorr.app.web.feed.FrameRing` (dropped and counted when the measurement
  cannot keep up). A recording (a sized file) shows its first frame while the gauges are
  placed; START has the measuring process read it from that frame to its end at full
  speed, nothing dropped, and the live view shows the frames it hands back;
* the **measurement** is a :class:`~rtcorr.app.session.Session` in a process of its own
  (:mod:`rtcorr.app.web.measuring`), writing through the same crash-safe recorder as
  ``rtcorr measure``; it appends each sample to a ring in shared memory, which the page
  reads, so the page and the server never hold the measurement up;
* the **gauges** (points with stable ids, extensometers, the reference point, the scale)
  and the **settings** (N, κ, mode, sampling rate, saving frames, project), which become
  the :class:`~rtcorr.io.config.MeasurementConfig` of DESIGN.md: a set-up saved as TOML
  runs unchanged with ``rtcorr measure``;
* the **set-up aids**: the focus meter (mean intensity gradient of the frame or a
  region, thesis eq. 6.1) with a short history, and the pattern quality of a subset;
* the **project**: its past measurements and their files.

Errors are `GuiError` subclasses carrying the HTTP status the server answers with::

    GuiError (RtcorrError)
    ├── NotFoundError       404: an unknown id or measurement
    ├── ConflictError       409: the state forbids it (starting twice, editing while measuring)
    └── InvalidRequestError 422: a bad value (coordinates outside the frame, a subset that
                                 does not fit, a bad name)
"""

from __future__ import annotations

import collections
import datetime
import importlib.machinery
import json
import logging
import math
import pickle
import re
import struct
import sys
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rtcorr.app.session import Limits, SessionSummary
from rtcorr.app.web.feed import FrameRing, facts_of, ring_slots
from rtcorr.app.web.measuring import Job, MeasuringProcess, SampleRing, context, warm_up
from rtcorr.core.errors import DegenerateSubsetWarning, InvalidInputError, RtcorrError
from rtcorr.core.gauges import Extensometer, Point, Scale
from rtcorr.core.pattern import (
    DEFAULT_PEAK_MARGIN,
    entropy,
    mean_intensity_gradient,
    subset_quality,
)
from rtcorr.io.config import (
    MAX_EXTENSOMETERS,
    MAX_POINTS,
    CameraSettings,
    ConfigError,
    MeasurementConfig,
    check_gauge_name,
    loads_config,
)
from rtcorr.io.recorders import META_FILE, RESULTS_FILE
from rtcorr.io.sources import Frame, FrameSequence, FrameSource, open_source, realtime

__all__ = [
    "DEFAULT_SOURCE",
    "PREVIEW_HEADER",
    "ConflictError",
    "Controller",
    "GuiError",
    "InvalidRequestError",
    "NotFoundError",
    "Settings",
    "View",
]

log = logging.getLogger("rtcorr.gui")

#: The simulated specimen of ``rtcorr gui`` without SOURCE: a harmonic oscillation and a
#: slowly growing stretch, so that extensometers have something to show; 25 frames/s,
#: which the renderer sustains on a small machine.
DEFAULT_SOURCE = (
    "synthetic:?motion=harmonic+strain&amplitude_v=2&frequency=0.5&exx_rate=0.0005&fps=25"
)

#: Binary preview message: magic, frame index, time (s), width, height, x0, y0, step, bits.
#: The pixels follow, ``width * height`` bytes, row by row; display pixel ``(i, j)`` is
#: the image pixel ``(x0 + i * step, y0 + j * step)``.
PREVIEW_HEADER = struct.Struct("<4sIdHHHHHH")
PREVIEW_MAGIC = b"RTCF"

#: Samples kept for the live plots and for a page that connects during a measurement.
RING = 20_000
#: Focus readings kept for the history.
FOCUS_HISTORY = 120
#: Least seconds between two focus readings; while measuring, when focusing is done.
FOCUS_INTERVAL = 0.5
FOCUS_INTERVAL_MEASURING = 2.0
#: Seconds STOP waits for the results folder to be closed before it answers "closing".
STOP_WAIT = 30.0
#: Seconds between two polls of the camera's status.
STATUS_INTERVAL = 1.0
#: The displacement noise above which a subset counts as too plain, px.
PLAIN_CRLB = 0.01
#: A project's name (a folder): as a gauge's, spaces allowed inside; matched whole.
PROJECT_PATTERN = r"^[A-Za-z0-9_](?:[A-Za-z0-9_. \-]{0,62}[A-Za-z0-9_.\-])?$"
_PROJECT = re.compile(PROJECT_PATTERN[1:-1])
#: Most samples per second a setting may ask for, Hz.
MAX_RATE = 1e6


class GuiError(RtcorrError):
    """A request the app refuses; `status` is the HTTP status code of the answer."""

    status = 400


class NotFoundError(GuiError):
    """An id, measurement or file that does not exist."""

    status = 404


class ConflictError(GuiError):
    """The app's state forbids the request now (e.g. starting a second measurement)."""

    status = 409


class InvalidRequestError(GuiError):
    """A value the request carries is not valid."""

    status = 422


@dataclass(frozen=True)
class Settings:
    """What a measurement is made with, besides its gauges.

    Attributes
    ----------
    subset : int
        N, px.
    upsample : int
        κ.
    mode : {"small", "large"}
        Small- or large-displacement mode.
    rate : float or None
        Sampling rate, Hz; None measures every frame, as fast as the machine allows.
    save_frames : bool
        Keep every measured frame, losslessly, in ``frames/``.
    project : str
        The project: measurements go to ``OUT/PROJECT/<start time>``.
    """

    subset: int = 64
    upsample: int = 100
    mode: str = "small"
    rate: float | None = None
    save_frames: bool = False
    project: str = "default"

    def as_dict(self) -> dict[str, Any]:
        """Return the settings as plain JSON types."""
        return {
            "subset": self.subset,
            "upsample": self.upsample,
            "mode": self.mode,
            "rate": self.rate,
            "save_frames": self.save_frames,
            "project": self.project,
        }


@dataclass(frozen=True)
class View:
    """The region of the frame a page shows and the canvas it is drawn into.

    Attributes
    ----------
    x0, y0, x1, y1 : float
        The region in px (end exclusive); clipped to the frame.
    width, height : int
        The canvas in display pixels: the region is down-scaled to fit it.
    """

    x0: float = 0.0
    y0: float = 0.0
    x1: float = math.inf
    y1: float = math.inf
    width: int = 960
    height: int = 720


@dataclass
class _Point:
    id: str
    name: str
    x: float
    y: float

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "x": self.x, "y": self.y}


@dataclass
class _Extensometer:
    id: str
    name: str
    a: str  # point ids
    b: str

    def as_dict(self, points: dict[str, _Point]) -> dict[str, Any]:
        pa, pb = points[self.a], points[self.b]
        return {
            "id": self.id,
            "name": self.name,
            "a": self.a,
            "b": self.b,
            "length_px": math.hypot(pb.x - pa.x, pb.y - pa.y),
        }


@dataclass
class _Measurement:
    """One measurement as the server sees it: its process, its rings, how it ended."""

    folder: Path
    process: MeasuringProcess
    frames: FrameRing
    samples: SampleRing
    config: MeasurementConfig
    started: float
    device_dropped_at_start: int = 0
    done: bool = False
    #: STOP was asked: the folder is being closed.
    stopping: bool = False

    @property
    def reads_itself(self) -> bool:
        """True when the measuring process reads the recording (not the ring)."""
        return self.process.job.recording is not None

    @property
    def summary(self) -> SessionSummary | None:
        return self.process.summary

    @property
    def error(self) -> str | None:
        return self.process.error


def _check_name(name: Any, what: str) -> str:
    # The configuration's rule (rtcorr.io.config.NAME_PATTERN), the same for a file.
    try:
        return check_gauge_name(name, what)
    except ConfigError as error:
        raise InvalidRequestError(str(error)) from None


def _shown(value: Any, most: int = 40) -> str:
    """Return ``repr(value)`` cut to `most` characters: what an answer echoes of an input."""
    text = repr(value)
    return text if len(text) <= most else text[: most - 1] + "…"


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise InvalidRequestError(f"{what} must be a number (px), got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidRequestError(f"{what} must be a number (px), got {_shown(value)}") from None
    if not math.isfinite(number):
        raise InvalidRequestError(f"{what} must be a finite number (px), got {_shown(value)}")
    return number


def _to_8bit(image: np.ndarray[Any, Any], bit_depth: int | None) -> np.ndarray[Any, Any]:
    if image.dtype == np.uint8:
        return image
    if np.issubdtype(image.dtype, np.integer):
        bits = bit_depth or 8 * image.dtype.itemsize
        shift = max(bits - 8, 0)
        return np.clip(image >> shift, 0, 255).astype(np.uint8)
    finite = image[np.isfinite(image)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    scaled = (np.nan_to_num(image, nan=low) - low) * (255.0 / max(high - low, 1e-12))
    return np.clip(scaled, 0, 255).astype(np.uint8)


class Controller:
    """The state and the threads of the live measurement app.

    Parameters
    ----------
    source : str or FrameSource, optional
        What `rtcorr.io.sources.open_source` opens (a camera, a recording,
        ``synthetic:...``), or an open source, which the controller then owns and closes.
        Default: the simulated specimen `DEFAULT_SOURCE`.
    out : path, optional
        Where projects live: measurements are written to ``out/PROJECT/<start time>``.
    config : MeasurementConfig, optional
        Gauges and settings to start with (for example from a TOML file).
    settings : Settings, optional
        Sampling rate, saving frames and project to start with.

    Notes
    -----
    Call `start` (or use the controller as a context manager) to start acquiring and
    `close` to stop everything: a running measurement is stopped and its folder closed.
    """

    def __init__(
        self,
        source: str | FrameSource = DEFAULT_SOURCE,
        *,
        out: str | Path = "rtcorr-data",
        config: MeasurementConfig | None = None,
        settings: Settings | None = None,
    ) -> None:
        self._source = source if isinstance(source, FrameSource) else open_source(source)
        # What a measuring process opens a recording from itself: the text it was opened from.
        self._opened_from = None if isinstance(source, FrameSource) else source
        self.source_text = self._source.source
        self.recording = isinstance(self._source, FrameSequence)
        self.out = Path(out)
        self._lock = threading.RLock()
        self._settings = settings or Settings()
        self._points: dict[str, _Point] = {}
        self._extensometers: dict[str, _Extensometer] = {}
        self._reference: str | None = None
        self._px_per_mm: float | None = None
        # A config's [camera] table is kept as it came: the GUI does not edit it.
        self._camera_settings: CameraSettings | None = None
        self._next = {"pt": 1, "ex": 1}
        self.version = 0
        # The live view and the acquisition.
        self._latest: Frame | None = None
        self._frames_seen = 0
        self._fps = math.nan
        self._fps_mark = (time.monotonic(), 0)
        self._ended = False
        self._acquisition_error: str | None = None
        self._camera: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # The measurement and its ring of samples.
        self._measurement: _Measurement | None = None
        self._measurement_number = 0
        self._ring_lock = threading.Lock()
        self._publish_lock = threading.Lock()
        self._begin = threading.Event()
        self._rate_mark = (time.monotonic(), 0)
        self._rate = math.nan
        # The focus meter.
        self._focus_roi: tuple[int, int, int, int] | None = None
        self._focus: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=FOCUS_HISTORY
        )
        self._focus_at = -math.inf
        self._focus_lock = threading.Lock()
        self._settings = self._checked_settings(self._settings)
        if config is not None:
            self._load(config)
        self._camera = self._poll_status()

    # -- life cycle --------------------------------------------------------------------

    def start(self) -> Controller:
        """Start the acquisition thread (idempotent); return the controller."""
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._acquire, name="rtcorr-acquisition", daemon=True
                )
                self._thread.start()
                # The measuring processes' fork server imports the session meanwhile, so
                # that START forks one in milliseconds.
                threading.Thread(target=warm_up, name="rtcorr-warm-up", daemon=True).start()
        return self

    def close(self) -> None:
        """Stop a running measurement (its folder is closed properly) and the acquisition."""
        measurement = self._measurement
        if measurement is not None and not measurement.done:
            self._finish(measurement)
            if not measurement.process.wait(30):
                log.error("the measuring process did not end within 30 s; ended now")
                measurement.process.terminate()
                measurement.process.wait(5)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        if not self._thread or not self._thread.is_alive():
            self._source.close()
        if measurement is not None:
            with self._ring_lock:
                measurement.samples.close()
            if not self._thread or not self._thread.is_alive():
                measurement.frames.close()
            measurement.frames.unlink()

    def __enter__(self) -> Controller:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_for_frame(self, timeout: float = 10.0) -> Frame:
        """Wait until the live view has a frame; return it.

        Raises
        ------
        TimeoutError
            If no frame came within `timeout` seconds.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            frame = self._latest
            if frame is not None:
                return frame
            if self._acquisition_error:
                raise ConflictError(f"the source failed: {self._acquisition_error}")
            time.sleep(0.01)
        raise TimeoutError(f"no frame from {self._source.description} within {timeout:g} s")

    # -- acquisition -------------------------------------------------------------------

    def _poll_status(self) -> dict[str, Any]:
        try:
            return dict(self._source.status())
        except Exception as error:  # a driver that fails to report must not stop the view
            return {"error": str(error)}

    def _show(self, frame: Frame) -> None:
        if frame.image is not None:
            self._latest = frame
        self._frames_seen += 1

    def _acquire(self) -> None:
        try:
            if self.recording:
                self._acquire_recording()
            else:
                self._acquire_stream()
        except Exception as error:  # shown in the status; the server stays up
            log.exception("acquisition from %s failed", self._source.description)
            self._acquisition_error = f"{type(error).__name__}: {error}"
            measurement = self._measurement
            if measurement is not None and not measurement.done:
                # Told before the ring is finished: the measurement ends "failed" with
                # this error, not "complete".
                measurement.process.send_failure(
                    f"the source failed after {measurement.frames.offered} frames: "
                    f"{self._acquisition_error}"
                )
        finally:
            self._ended = True
            measurement = self._measurement
            if measurement is not None:
                self._finish(measurement)

    def _acquire_stream(self) -> None:
        source = self._source
        # A stream that is not a device (the simulated specimen) is replayed at its frame
        # rate, as a camera would deliver it; a device paces itself.
        paced = bool(source.frame_rate) and not self._camera
        frames: Iterator[Frame] = iter(realtime(source) if paced else source)
        polled = time.monotonic()
        for frame in frames:
            if self._stop.is_set():
                return
            self._show(frame)
            measurement = self._measurement
            if measurement is not None and not measurement.frames.closed:
                ring = measurement.frames
                if ring.finished:
                    # This thread is the ring's only writer: it lets go of it when done.
                    ring.close()
                else:
                    ring.offer(frame)
            now = time.monotonic()
            if now - polled >= STATUS_INTERVAL:
                polled = now
                self._camera = self._poll_status()
                if measurement is not None and not measurement.done:
                    self._count_device_drops(measurement)
                    measurement.process.send_status(self._camera)

    def _acquire_recording(self) -> None:
        # A recording is shown at its first frame; then, for each START, the frames its
        # measuring process hands back (or, for one it cannot open, all of them, here).
        source = self._source
        assert isinstance(source, FrameSequence)
        self._show_first_readable(source)
        while not self._stop.is_set():
            if not self._begin.wait(0.1):
                continue
            self._begin.clear()
            measurement = self._measurement
            if measurement is None:
                continue
            ring = measurement.frames
            if measurement.reads_itself:
                self._count_read(ring)
            else:
                for frame in source:
                    if self._stop.is_set() or not ring.offer(frame, block=True):
                        break
                    self._show(frame)
            ring.finish()
            with self._publish_lock:
                self._show_published(ring)
                ring.close()

    def _count_read(self, ring: FrameRing) -> None:
        # The measuring process reads the recording: count its frames for the fps shown.
        read = 0
        while not self._stop.is_set():
            last = ring.finished
            now = ring.read
            self._frames_seen += now - read
            read = now
            if last:
                return
            self._stop.wait(STATUS_INTERVAL / 4)

    def _show_published(self, ring: FrameRing) -> None:
        # The live view of a recording that its measuring process reads: the frame it
        # handed back, and a request for the next. Asked only when a preview is wanted,
        # so that with no page open neither process copies a frame. Under _publish_lock.
        frame = ring.published()
        if frame is not None:
            self._latest = frame

    def _show_first_readable(self, source: FrameSequence) -> None:
        for index in range(len(source)):
            frame = source.get_frame(index)
            if frame.image is not None:
                self._show(frame)
                return
        raise InvalidInputError(f"{source.description} holds no readable frame")

    # -- description -------------------------------------------------------------------

    def source_info(self) -> dict[str, Any]:
        """Describe the source and the acquisition: what the camera panel shows.

        Returns
        -------
        dict
            ``description``, ``kind`` (``"stream"`` or ``"recording"``), ``width``,
            ``height``, ``frame_rate`` (nominal), ``bit_depth``, ``dtype``, ``frames``
            (of a recording), ``fps`` (frames/s acquired now), ``frame`` (index of the
            live frame), ``ended``, ``error`` and ``camera`` (the driver's live status:
            model, exposure, frame rate, chip temperature... where reported).
        """
        source = self._source
        rows, cols = source.shape
        now = time.monotonic()
        mark_time, mark_count = self._fps_mark
        if now - mark_time >= 1.0:
            self._fps = (self._frames_seen - mark_count) / (now - mark_time)
            self._fps_mark = (now, self._frames_seen)
        latest = self._latest
        return {
            "description": source.description,
            "source": self.source_text,
            "kind": "recording" if self.recording else "stream",
            "width": cols,
            "height": rows,
            "frame_rate": source.frame_rate,
            "bit_depth": source.bit_depth,
            "dtype": str(source.dtype),
            "frames": len(source) if isinstance(source, FrameSequence) else None,
            "fps": None if math.isnan(self._fps) else round(self._fps, 2),
            "frame": None if latest is None else latest.index,
            "ended": self._ended,
            "error": self._acquisition_error,
            "camera": _jsonable(self._camera),
        }

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the frames."""
        return self._source.shape

    def latest(self) -> Frame | None:
        """Return the live view's current frame (None before the first)."""
        return self._latest

    # -- gauges ------------------------------------------------------------------------

    def _changed(self) -> None:
        self.version += 1

    def _editable(self) -> None:
        if self.measuring:
            raise ConflictError(
                "a measurement is running: stop it before changing points, extensometers or "
                "settings"
            )

    def _new_id(self, kind: str) -> str:
        number = self._next[kind]
        self._next[kind] += 1
        return f"{kind}{number}"

    def _free_name(self, prefix: str, taken: Iterable[str]) -> str:
        names = set(taken)
        k = 1
        while f"{prefix}{k}" in names:
            k += 1
        return f"{prefix}{k}"

    def _room(self, kind: str) -> None:
        count, most = (
            (len(self._points), MAX_POINTS)
            if kind == "point"
            else (len(self._extensometers), MAX_EXTENSOMETERS)
        )
        if count >= most:
            raise InvalidRequestError(f"{count} {kind}s placed: a set-up holds at most {most}")

    def _check_position(self, x: Any, y: Any, subset: int, what: str) -> tuple[float, float]:
        fx, fy = _finite(x, f"{what}: x"), _finite(y, f"{what}: y")
        rows, cols = self.shape
        if not (0 <= fx <= cols - 1 and 0 <= fy <= rows - 1):
            raise InvalidRequestError(
                f"{what} at ({fx:g}, {fy:g}) is outside the {cols} × {rows} px frame "
                f"(x from 0 to {cols - 1}, y from 0 to {rows - 1})"
            )
        left = round(fx) - subset // 2
        top = round(fy) - subset // 2
        if left < 0 or top < 0 or left + subset > cols or top + subset > rows:
            raise InvalidRequestError(
                f"the {subset} px subset of {what} at ({fx:g}, {fy:g}) does not fit in the "
                f"{cols} × {rows} px frame; place it at least {subset // 2} px from the edges "
                "or make N smaller"
            )
        return fx, fy

    def _point(self, point_id: str) -> _Point:
        try:
            return self._points[point_id]
        except KeyError:
            raise NotFoundError(
                f"no point with id {point_id!r}; points are {sorted(self._points)}"
            ) from None

    def _extensometer(self, gauge_id: str) -> _Extensometer:
        try:
            return self._extensometers[gauge_id]
        except KeyError:
            raise NotFoundError(
                f"no extensometer with id {gauge_id!r}; extensometers are "
                f"{sorted(self._extensometers)}"
            ) from None

    def _check_unique(self, name: str, kind: str, own: str | None = None) -> None:
        table = self._points if kind == "point" else self._extensometers
        for gauge in table.values():
            if gauge.name == name and gauge.id != own:
                raise ConflictError(f"a {kind} is already named {name!r} ({gauge.id})")

    def add_point(self, x: float, y: float, name: str | None = None) -> dict[str, Any]:
        """Place a tracked point (the centre of an N × N subset).

        Parameters
        ----------
        x, y : float
            Position in px.
        name : str, optional
            Its name in ``results.csv``; ``p1``, ``p2``... by default.

        Returns
        -------
        dict
            ``id``, ``name``, ``x``, ``y``.

        Raises
        ------
        InvalidRequestError
            For a position outside the frame, a subset that does not fit, a bad name.
        ConflictError
            For a name already taken, or while measuring.
        """
        with self._lock:
            self._editable()
            self._room("point")
            fx, fy = self._check_position(x, y, self._settings.subset, "the point")
            if name is None:
                name = self._free_name("p", [p.name for p in self._points.values()])
            self._check_unique(_check_name(name, "point"), "point")
            point = _Point(self._new_id("pt"), name, fx, fy)
            self._points[point.id] = point
            self._changed()
            return point.as_dict()

    def update_point(
        self,
        point_id: str,
        *,
        name: str | None = None,
        x: float | None = None,
        y: float | None = None,
    ) -> dict[str, Any]:
        """Rename or move a point; arguments left None are kept.

        Raises
        ------
        NotFoundError
            For an unknown id.
        InvalidRequestError, ConflictError
            As `add_point`.
        """
        with self._lock:
            self._editable()
            point = self._point(point_id)
            new_x = point.x if x is None else x
            new_y = point.y if y is None else y
            fx, fy = self._check_position(new_x, new_y, self._settings.subset, point.name)
            if name is not None:
                self._check_unique(_check_name(name, "point"), "point", own=point.id)
                point.name = name
            point.x, point.y = fx, fy
            self._changed()
            return point.as_dict()

    def delete_point(self, point_id: str) -> dict[str, Any]:
        """Delete a point, and the extensometers that end at it.

        Returns
        -------
        dict
            ``points`` and ``extensometers``: the ids deleted.
        """
        with self._lock:
            self._editable()
            self._point(point_id)
            gone = [g.id for g in self._extensometers.values() if point_id in (g.a, g.b)]
            for gauge_id in gone:
                del self._extensometers[gauge_id]
            del self._points[point_id]
            if self._reference == point_id:
                self._reference = None
            self._changed()
            return {"points": [point_id], "extensometers": gone}

    def add_extensometer(
        self,
        a: str | tuple[float, float],
        b: str | tuple[float, float],
        name: str | None = None,
    ) -> dict[str, Any]:
        """Place an extensometer between two points, given by id or as new ``(x, y)``.

        Parameters
        ----------
        a, b : str or (float, float)
            A point id, or a position where a new point is placed.
        name : str, optional
            ``e1``, ``e2``... by default.

        Returns
        -------
        dict
            The extensometer (``id``, ``name``, ``a``, ``b``, ``length_px``) and, under
            ``points``, its two points.

        Raises
        ------
        NotFoundError
            For an unknown point id.
        InvalidRequestError
            For the same point twice, a bad position or name.
        ConflictError
            For a name already taken, or while measuring.
        """
        with self._lock:
            self._editable()
            self._room("extensometer")
            if name is None:
                name = self._free_name("e", [g.name for g in self._extensometers.values()])
            self._check_unique(_check_name(name, "extensometer"), "extensometer")
            ends: list[str] = []
            created: list[str] = []
            try:
                for end, label in ((a, "a"), (b, "b")):
                    if isinstance(end, str):
                        self._point(end)
                        ends.append(end)
                    else:
                        try:
                            ex, ey = end
                        except (TypeError, ValueError):
                            raise InvalidRequestError(
                                f"extensometer end {label} must be a point id or [x, y], "
                                f"got {end!r}"
                            ) from None
                        made = self.add_point(ex, ey)
                        created.append(made["id"])
                        ends.append(made["id"])
                if ends[0] == ends[1]:
                    raise InvalidRequestError(
                        f"an extensometer needs two different points, got {ends[0]!r} twice"
                    )
                pa, pb = self._points[ends[0]], self._points[ends[1]]
                if (pa.x, pa.y) == (pb.x, pb.y):
                    raise InvalidRequestError(
                        f"the two ends coincide at ({pa.x:g}, {pa.y:g}); give two points apart"
                    )
            except GuiError:
                for point_id in created:
                    del self._points[point_id]
                raise
            gauge = _Extensometer(self._new_id("ex"), name, ends[0], ends[1])
            self._extensometers[gauge.id] = gauge
            self._changed()
            result = gauge.as_dict(self._points)
            result["points"] = [self._points[e].as_dict() for e in ends]
            return result

    def update_extensometer(self, gauge_id: str, *, name: str) -> dict[str, Any]:
        """Rename an extensometer."""
        with self._lock:
            self._editable()
            gauge = self._extensometer(gauge_id)
            self._check_unique(_check_name(name, "extensometer"), "extensometer", own=gauge_id)
            gauge.name = name
            self._changed()
            return gauge.as_dict(self._points)

    def delete_extensometer(self, gauge_id: str) -> dict[str, Any]:
        """Delete an extensometer (its points stay)."""
        with self._lock:
            self._editable()
            self._extensometer(gauge_id)
            del self._extensometers[gauge_id]
            self._changed()
            return {"points": [], "extensometers": [gauge_id]}

    def set_reference(self, point_id: str | None) -> dict[str, Any]:
        """Mark a point as the stationary reference (its motion is subtracted), or none."""
        with self._lock:
            self._editable()
            if point_id is not None:
                self._point(point_id)
            self._reference = point_id
            self._changed()
            return {"reference_point": point_id}

    def set_scale(
        self,
        *,
        px_per_mm: float | None = None,
        a: tuple[float, float] | None = None,
        b: tuple[float, float] | None = None,
        length_mm: float | None = None,
    ) -> dict[str, Any]:
        """Set the scale: from two points a known length apart (thesis "Get scale"), or as is.

        Parameters
        ----------
        px_per_mm : float, optional
            The scale itself; with neither it nor the points, the scale is removed.
        a, b : (float, float), optional
            Two points on the image, px.
        length_mm : float, optional
            Their true distance, mm.

        Returns
        -------
        dict
            ``px_per_mm`` (None when removed) and ``unit``.
        """
        with self._lock:
            self._editable()
            if a is not None or b is not None or length_mm is not None:
                if a is None or b is None or length_mm is None:
                    raise InvalidRequestError(
                        "the scale from points needs a, b ([x, y] px) and length_mm"
                    )
                first = (_finite(a[0], "a: x"), _finite(a[1], "a: y"))
                second = (_finite(b[0], "b: x"), _finite(b[1], "b: y"))
                length = _finite(length_mm, "length_mm")
                try:
                    scale = Scale.from_points(first, second, length)
                except InvalidInputError as error:
                    raise InvalidRequestError(str(error)) from None
                value: float | None = scale.px_per_mm
            elif px_per_mm is not None:
                try:
                    value = Scale(_finite(px_per_mm, "px_per_mm")).px_per_mm
                except InvalidInputError as error:
                    raise InvalidRequestError(str(error)) from None
            else:
                value = None
            self._px_per_mm = value
            self._changed()
            return {"px_per_mm": value, "unit": "mm" if value else "px"}

    # -- settings and config -----------------------------------------------------------

    def _checked_settings(self, settings: Settings) -> Settings:
        try:
            MeasurementConfig(
                subset=settings.subset,
                upsample=settings.upsample,
                mode=settings.mode,  # type: ignore[arg-type]
            )
        except ConfigError as error:
            raise InvalidRequestError(str(error)) from None
        if settings.rate is not None:
            rate = settings.rate
            if isinstance(rate, bool) or not isinstance(rate, int | float) or not rate > 0:
                raise InvalidRequestError(
                    f"rate must be a positive number of Hz, or null for every frame, got {rate!r}"
                )
            if not math.isfinite(rate) or rate > MAX_RATE:
                raise InvalidRequestError(f"rate must be at most {MAX_RATE:g} Hz, got {rate!r}")
        if not isinstance(settings.save_frames, bool):
            raise InvalidRequestError(
                f"save_frames must be true or false, got {settings.save_frames!r}"
            )
        project = settings.project
        if (
            not isinstance(project, str)
            or not _PROJECT.fullmatch(project)
            or project.strip() != project
        ):
            raise InvalidRequestError(
                f"project name {_shown(project)} is not valid: 1 to 64 letters, digits, spaces, "
                "'_', '.' or '-', not starting with '.', '-' or a space"
            )
        return settings

    @property
    def settings(self) -> Settings:
        """The current settings."""
        return self._settings

    def update_settings(self, **changes: Any) -> dict[str, Any]:
        """Change some settings (`Settings` field names); the rest are kept.

        Raises
        ------
        InvalidRequestError
            For an unknown name, a bad value, or a subset size that does not fit a point.
        ConflictError
            While measuring.
        """
        with self._lock:
            self._editable()
            fields = set(Settings.__dataclass_fields__)
            unknown = sorted(set(changes) - fields)
            if unknown:
                raise InvalidRequestError(
                    f"unknown settings {unknown}; settings are {sorted(fields)}"
                )
            settings = self._checked_settings(replace(self._settings, **changes))
            if settings.subset != self._settings.subset:
                for point in self._points.values():
                    self._check_position(point.x, point.y, settings.subset, point.name)
            self._settings = settings
            self._changed()
            return settings.as_dict()

    def config(self) -> MeasurementConfig:
        """Return the set-up as the measurement config of DESIGN.md.

        Raises
        ------
        InvalidRequestError
            When the set-up is not a valid config.
        """
        with self._lock:
            names = {p.id: p.name for p in self._points.values()}
            settings = self._settings
            try:
                return MeasurementConfig(
                    subset=settings.subset,
                    upsample=settings.upsample,
                    mode=settings.mode,  # type: ignore[arg-type]
                    px_per_mm=self._px_per_mm,
                    reference_point=None if self._reference is None else names[self._reference],
                    points=tuple(Point(p.name, p.x, p.y) for p in self._points.values()),
                    extensometers=tuple(
                        Extensometer(g.name, names[g.a], names[g.b])
                        for g in self._extensometers.values()
                    ),
                    camera=self._camera_settings,
                )
            except ConfigError as error:
                raise InvalidRequestError(str(error)) from None

    def config_toml(self) -> str:
        """Return the set-up as the text of a TOML config file that ``measure`` reads."""
        return self.config().to_toml()

    def load_config(self, config: MeasurementConfig) -> dict[str, Any]:
        """Replace the gauges, scale and N, κ, mode by those of a config.

        Raises
        ------
        InvalidRequestError
            When a point of the config does not fit the frame.
        ConflictError
            While measuring.
        """
        with self._lock:
            self._editable()
            self._load(config)
            self._changed()
            return self.state()

    def load_toml(self, text: str) -> dict[str, Any]:
        """Load a config from the text of a TOML file (see `load_config`).

        Raises
        ------
        InvalidRequestError
            When the text is not a valid config; the message names the bad entry.
        """
        if all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines()):
            # An empty body would load the defaults: no points, the set-up wiped.
            raise InvalidRequestError(
                "the config is empty: give the TOML text of a config (GET /api/config)"
            )
        try:
            config = loads_config(text)
        except ConfigError as error:
            raise InvalidRequestError(str(error)) from None
        if config.camera is not None and config.camera.cti is not None:
            # A producer is a library loaded as code: never one named by a page.
            raise InvalidRequestError(
                "camera.cti cannot be set from the page: name the GenTL producer on the "
                "command line (rtcorr measure --cti FILE) or install it (docs/cameras.md)"
            )
        return self.load_config(config)

    def _load(self, config: MeasurementConfig) -> None:
        settings = self._checked_settings(
            replace(
                self._settings, subset=config.subset, upsample=config.upsample, mode=config.mode
            )
        )
        for point in config.points:
            self._check_position(point.x, point.y, settings.subset, point.name)
        self._settings = settings
        self._points.clear()
        self._extensometers.clear()
        ids: dict[str, str] = {}
        for point in config.points:
            item = _Point(self._new_id("pt"), point.name, point.x, point.y)
            self._points[item.id] = item
            ids[point.name] = item.id
        for gauge in config.extensometers:
            item_e = _Extensometer(self._new_id("ex"), gauge.name, ids[gauge.a], ids[gauge.b])
            self._extensometers[item_e.id] = item_e
        self._reference = None if config.reference_point is None else ids[config.reference_point]
        self._px_per_mm = config.px_per_mm
        self._camera_settings = config.camera

    def state(self) -> dict[str, Any]:
        """Return the whole set-up: settings, points, extensometers, reference, scale.

        Returns
        -------
        dict
            ``version`` (changes on every edit), ``settings``, ``points``,
            ``extensometers``, ``reference_point`` (a point id or None), ``px_per_mm``,
            ``unit``, ``source`` (see `source_info`) and ``measurement`` (see
            `measurement_status`).
        """
        with self._lock:
            return {
                "version": self.version,
                "settings": self._settings.as_dict(),
                "points": [p.as_dict() for p in self._points.values()],
                "extensometers": [g.as_dict(self._points) for g in self._extensometers.values()],
                "reference_point": self._reference,
                "px_per_mm": self._px_per_mm,
                "unit": "mm" if self._px_per_mm else "px",
                "source": self.source_info(),
                "measurement": self.measurement_status(),
            }

    def points(self) -> list[dict[str, Any]]:
        """Return the points, in the order they were placed."""
        with self._lock:
            return [p.as_dict() for p in self._points.values()]

    def extensometers(self) -> list[dict[str, Any]]:
        """Return the extensometers, in the order they were placed."""
        with self._lock:
            return [g.as_dict(self._points) for g in self._extensometers.values()]

    # -- the measurement ---------------------------------------------------------------

    @property
    def measuring(self) -> bool:
        """True while a measurement runs."""
        measurement = self._measurement
        return measurement is not None and not measurement.done

    @property
    def project_folder(self) -> Path:
        """The current project's folder (made when the first measurement starts)."""
        return self.out / self._settings.project

    def start_measurement(self) -> dict[str, Any]:
        """Start measuring the live frames (a recording: from its first frame).

        Returns
        -------
        dict
            `measurement_status`.

        Raises
        ------
        ConflictError
            When a measurement already runs, or the live stream has ended.
        InvalidRequestError
            Without points, or when a subset cannot be measured (featureless, outside).
        """
        with self._lock:
            if self.measuring:
                raise ConflictError("a measurement is already running: stop it first")
            if self._ended and not self.recording:
                raise ConflictError(
                    f"the source has ended ({self._acquisition_error or 'no more frames'}); "
                    "restart rtcorr gui"
                )
            if not self._points:
                raise InvalidRequestError(
                    "place at least one point or extensometer before starting"
                )
            config = self.config()
            frame = self.wait_for_frame()
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DegenerateSubsetWarning)
                    assert frame.image is not None
                    config.tracker(frame.image)
            except InvalidInputError as error:
                raise InvalidRequestError(str(error)) from None
            settings = self._settings
            stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
            source = self._source
            job = Job(
                config=config,
                folder=self.project_folder / stamp,
                limits=Limits(rate=settings.rate),
                save_frames=settings.save_frames,
                facts=facts_of(source),
                camera=dict(self._camera),
                recording=self._recording_for_process() if self.recording else None,
            )
            frames = FrameRing(
                source.shape,
                source.dtype,
                # A recording read by the measuring process: one slot, for the live view.
                1 if job.recording is not None else ring_slots(source.shape, source.dtype),
                context=context(),
            )
            samples = SampleRing(
                [p.name for p in config.points],
                [g.name for g in config.extensometers],
                "mm" if config.px_per_mm else "px",
                RING,
            )
            process = MeasuringProcess(job, frames, samples)
            measurement = _Measurement(
                folder=job.folder,
                process=process,
                frames=frames,
                samples=samples,
                config=config,
                started=time.monotonic(),
                device_dropped_at_start=source.dropped_frames,
            )
            try:
                process.start(on_end=lambda _: self._ended_measurement(measurement))
            except BaseException:
                frames.close()
                frames.unlink()
                samples.close()
                raise
            with self._ring_lock:
                previous, self._measurement = self._measurement, measurement
                self._measurement_number += 1
                if previous is not None:
                    previous.samples.close()
            self._rate_mark = (measurement.started, 0)
            self._rate = math.nan
            if self.recording:
                self._begin.set()
            self._changed()
            return self.measurement_status()

    def _recording_for_process(self) -> str | bytes | None:
        # The measuring process opens the recording again from its text, or unpickles
        # it; one that cannot go is read here into the ring: an open file object, or
        # one whose class the process cannot import (a script's own, which lives in its
        # __main__; a module found only by the way it was imported here).
        if self._opened_from is not None:
            return self._opened_from
        module = type(self._source).__module__
        top = module.partition(".")[0]
        if module == "__main__" or (
            top not in sys.stdlib_module_names
            and importlib.machinery.PathFinder.find_spec(top, sys.path) is None
        ):
            log.info("%s: its class cannot be imported again; read here", module)
            return None
        try:
            return pickle.dumps(self._source)
        except Exception:  # any object: what pickle raises varies
            log.info("%s cannot be pickled: read here", self._source.description)
            return None

    def _ended_measurement(self, measurement: _Measurement) -> None:
        # On the thread that watched the measuring process.
        summary = measurement.summary
        if summary is not None:
            measurement.folder = summary.folder
        else:
            # The folder it wrote, or the one made for its failure (MeasuringProcess).
            measurement.folder = measurement.process.folder or measurement.folder
            if measurement.error:
                log.error("the measurement failed: %s", measurement.error)
        measurement.done = True
        self._changed()

    def _count_device_drops(self, measurement: _Measurement) -> None:
        measurement.frames.count_device_drops(
            self._source.dropped_frames - measurement.device_dropped_at_start
        )

    def _finish(self, measurement: _Measurement) -> None:
        self._count_device_drops(measurement)
        measurement.frames.finish()

    def stop_measurement(self, *, wait: float | None = None) -> dict[str, Any]:
        """Stop the measurement after the frames already acquired; wait for its folder.

        A measurement stopped at once after it started still gets its first frame, the
        reference, measured: STOP waits for it. Its folder is then complete when the
        answer's ``state`` is ``"idle"`` (``status`` says how it ended); ``"closing"``
        says that the measuring process is still writing after `wait` seconds, and the
        folder is complete once `measurement_status` says ``"idle"``.

        Parameters
        ----------
        wait : float, optional
            Seconds to wait for the results folder to be closed, `STOP_WAIT` by default.

        Returns
        -------
        dict
            `measurement_status`.

        Raises
        ------
        ConflictError
            When no measurement runs.
        """
        measurement = self._measurement
        if measurement is None or measurement.done:
            raise ConflictError("no measurement is running")
        deadline = time.monotonic() + (STOP_WAIT if wait is None else wait)
        process = measurement.process
        while (
            not measurement.stopping
            and measurement.samples.count < 1
            and not process.done.is_set()
            and time.monotonic() < deadline
        ):
            # Not yet its first sample (its process starting): wait for it, lest the
            # measurement end with no frame and no folder.
            process.wait(0.01)
        measurement.stopping = True
        self._changed()
        self._finish(measurement)
        process.wait(max(deadline - time.monotonic(), 0.0))
        return self.measurement_status()

    def measurement_status(self) -> dict[str, Any]:
        """Return how the current (or last) measurement goes.

        Returns
        -------
        dict
            ``state`` (``"idle"``, ``"measuring"``, ``"closing"``: stopped, its folder
            being closed), ``number`` (counts measurements), ``folder``, ``name``,
            ``frames`` (rows written), ``elapsed_s``, ``rate`` (samples/s over the last
            second or so), ``mean_rate``, ``dropped`` (frames the measurement could not
            take), ``unreadable`` (rows of NaN for frames that could not be read, at the
            end), ``lag_s`` (from acquiring a frame to its row written), ``queued``,
            ``status`` (``running``, then ``complete``, ``interrupted``, ``failed``...,
            as its ``meta.json`` says), ``error`` and ``pid`` (the measuring process's).
        """
        measurement = self._measurement
        if measurement is None:
            return {"state": "idle", "number": 0}
        count = measurement.samples.count
        now = time.monotonic()
        end = (
            now
            if not measurement.done
            else measurement.started
            + (measurement.summary.seconds if measurement.summary else now - measurement.started)
        )
        elapsed = max(end - measurement.started, 0.0)
        mark_time, mark_count = self._rate_mark
        if not measurement.done and now - mark_time >= 0.5:
            self._rate = (count - mark_count) / (now - mark_time)
            self._rate_mark = (now, count)
        summary = measurement.summary
        lag = measurement.samples.lag
        return {
            "state": "idle"
            if measurement.done
            else ("closing" if measurement.stopping else "measuring"),
            "number": self._measurement_number,
            "folder": str(measurement.folder),
            "name": measurement.folder.name,
            "frames": count,
            "elapsed_s": round(elapsed, 3),
            "rate": None if math.isnan(self._rate) or measurement.done else round(self._rate, 2),
            "mean_rate": round(count / elapsed, 2) if elapsed > 0 else None,
            "dropped": measurement.frames.dropped
            + self._source.dropped_frames
            - measurement.device_dropped_at_start,
            "lag_s": None if math.isnan(lag) else round(lag, 4),
            "queued": measurement.frames.depth,
            "status": summary.status
            if summary
            else ("running" if not measurement.done else "failed" if measurement.error else None),
            "unreadable": summary.bad_frames if summary else None,
            "unit": "mm" if measurement.config.px_per_mm else "px",
            "error": measurement.error,
            "pid": measurement.process.process.pid,
        }

    def progress(self) -> tuple[int, int]:
        """Return ``(measurement number, samples so far)``: cheap, to poll for new samples."""
        with self._ring_lock:
            measurement = self._measurement
            return self._measurement_number, 0 if measurement is None else measurement.samples.count

    def samples(
        self, since: int = 0, *, most: int = 300, values: int | None = None
    ) -> dict[str, Any]:
        """Return the samples measured after the first `since` ones, thinned to `most`.

        Parameters
        ----------
        since : int, optional
            How many samples of this measurement the caller already has.
        most : int, optional
            At most this many are returned, evenly spread, the newest always among them:
            a plot cannot show more, and the page keeps up whatever the rate.
        values : int, optional
            At most about this many numbers in all: fewer samples when there are many
            gauges (at least one).

        Returns
        -------
        dict
            ``number`` (the measurement), ``count`` (samples so far: pass it as `since`
            next time), ``t`` (s since the first sample), ``frame``, and ``points``
            (name → ``u``, ``v``, ``quality`` lists), ``extensometers`` (name →
            ``dx``, ``dy``, ``extension``, ``strain``), ``positions`` (name → current
            ``[x, y]`` px of the newest sample) and ``unit``. Lost values are None.
        """
        with self._ring_lock:
            number = self._measurement_number
            measurement = self._measurement
            ring = None if measurement is None else measurement.samples
            if ring is not None and values is not None:
                width = 2 + 3 * len(ring.points) + 4 * len(ring.extensometers)
                most = max(1, min(most, values // width))
            count, rows = (0, np.empty((0, 0))) if ring is None else ring.since(since, most)
        batch: dict[str, Any] = {
            "number": number,
            "count": count,
            "t": [],
            "frame": [],
            "points": {},
            "extensometers": {},
            "positions": {},
            "unit": None,
        }
        if ring is None or not len(rows):
            return batch
        columns = ring.columns(rows)
        batch["t"] = _nums(columns["time"] - ring.first_time)
        batch["frame"] = columns["frame"].astype(np.int64).tolist()
        batch["unit"] = ring.unit
        for k, name in enumerate(ring.points):
            batch["points"][name] = {
                key: _nums(columns[key][:, k]) for key in ("u", "v", "quality")
            }
            batch["positions"][name] = [_num(columns["x"][-1, k]), _num(columns["y"][-1, k])]
        for k, name in enumerate(ring.extensometers):
            batch["extensometers"][name] = {
                key: _nums(columns[key][:, k]) for key in ("dx", "dy", "extension", "strain")
            }
        return batch

    # -- set-up aids -------------------------------------------------------------------

    def set_focus_region(self, roi: Sequence[float] | None) -> dict[str, Any]:
        """Measure the focus on a region ``(x0, y0, x1, y1)`` px, or the whole frame (None).

        Raises
        ------
        InvalidRequestError
            For a region that is not inside the frame or smaller than 8 px.
        """
        if roi is None:
            region = None
        else:
            if len(roi) != 4:
                raise InvalidRequestError(f"roi must be [x0, y0, x1, y1] px, got {roi!r}")
            x0, y0, x1, y1 = (round(_finite(v, "roi")) for v in roi)
            rows, cols = self.shape
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, cols), min(y1, rows)
            if x1 - x0 < 8 or y1 - y0 < 8:
                raise InvalidRequestError(
                    f"the focus region {list(roi)} holds less than 8 × 8 px of the "
                    f"{cols} × {rows} px frame"
                )
            region = (x0, y0, x1, y1)
        with self._focus_lock:
            if region != self._focus_roi:
                self._focus.clear()
                self._focus_at = -math.inf
            self._focus_roi = region
        return self.focus()

    def focus(self, *, refresh: bool = False) -> dict[str, Any]:
        """Return the focus meter: the mean intensity gradient (thesis eq. 6.1) and its history.

        A new reading is taken when the last is older than `FOCUS_INTERVAL` (so any
        number of pages cost one reading; `FOCUS_INTERVAL_MEASURING` while measuring,
        when the focus is set and the time belongs to the measurement), or at once with
        `refresh`.

        Returns
        -------
        dict
            ``mig`` (grey levels/px), ``roi`` (None: the whole frame), ``best``,
            ``history`` (``[[s ago, mig], ...]``, oldest first) and ``frame``.
        """
        frame = self._latest
        now = time.monotonic()
        interval = FOCUS_INTERVAL_MEASURING if self.measuring else FOCUS_INTERVAL
        with self._focus_lock:
            if (
                frame is not None
                and frame.image is not None
                and (refresh or now - self._focus_at >= interval)
            ):
                self._focus_at = now
                self._focus.append((now, mean_intensity_gradient(frame.image, self._focus_roi)))
            history = list(self._focus)
            roi = self._focus_roi
        return {
            "mig": history[-1][1] if history else None,
            "roi": None if roi is None else list(roi),
            "best": max(m for _, m in history) if history else None,
            "history": [[round(t - now, 2), m] for t, m in history],
            "frame": None if frame is None else frame.index,
        }

    def quality(self, point_id: str) -> dict[str, Any]:
        """Return the pattern quality of a point's subset in the live frame.

        Returns
        -------
        dict
            ``size`` (N), ``mig`` and ``entropy_bits`` of the subset; ``peak_ratio``
            (the best false match over the true one, in the 3N × 3N neighbourhood) and
            ``crlb_px`` (the noise floor of the displacement for image noise σ = 1 grey
            level) where the neighbourhood fits in the frame; ``warnings``: why the
            subset may be too plain or not unique for its size.

        Raises
        ------
        NotFoundError
            For an unknown id.
        """
        with self._lock:
            point = self._point(point_id)
            n = self._settings.subset
        frame = self.wait_for_frame()
        image = frame.image
        assert image is not None
        rows, cols = image.shape
        left, top = round(point.x) - n // 2, round(point.y) - n // 2
        left, top = min(max(left, 0), cols - n), min(max(top, 0), rows - n)
        roi = (left, top, left + n, top + n)
        subset = image[top : top + n, left : left + n]
        result: dict[str, Any] = {
            "id": point.id,
            "name": point.name,
            "size": n,
            "mig": mean_intensity_gradient(image, roi),
            "entropy_bits": entropy(subset),
            "peak_ratio": None,
            "crlb_px": None,
            "noise_assumed": 1.0,
            "warnings": [],
        }
        warnings_list: list[str] = result["warnings"]
        x0, y0 = left - n, top - n
        if x0 >= 0 and y0 >= 0 and x0 + 3 * n <= cols and y0 + 3 * n <= rows:
            region = image[y0 : y0 + 3 * n, x0 : x0 + 3 * n]
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DegenerateSubsetWarning)
                    figures = subset_quality(region, n, samples=1, noise=1.0).to_dict()
            except InvalidInputError as error:
                warnings_list.append(f"the subset cannot be assessed: {error}")
            else:
                result["peak_ratio"] = figures["peak_ratio"]
                result["crlb_px"] = figures["crlb_px"]
        else:
            warnings_list.append(
                f"uniqueness not assessed: the {3 * n} px neighbourhood does not fit in the frame"
            )
        crlb, peak = result["crlb_px"], result["peak_ratio"]
        if result["mig"] == 0 or (crlb is None and peak is None and result["entropy_bits"] < 1):
            warnings_list.append("the subset is featureless: place it on the speckle pattern")
        if crlb is not None and crlb > PLAIN_CRLB:
            warnings_list.append(
                f"too plain for N = {n}: noise floor {crlb:.3f} px > {PLAIN_CRLB} px; "
                "use a larger subset or a finer, higher-contrast pattern"
            )
        if peak is not None and peak >= 1 - DEFAULT_PEAK_MARGIN:
            warnings_list.append(
                f"not unique at N = {n}: a false match {peak:.2f} as good as the true one; "
                "use a larger subset"
            )
        return _jsonable(result)

    def preview(self, view: View | None = None, *, since: int | None = None) -> bytes | None:
        """Return the live frame as a binary preview message for a canvas.

        Parameters
        ----------
        view : View, optional
            The region shown and the canvas size; the whole frame by default.
        since : int, optional
            The frame index the caller shows already: None is returned when the live
            frame is still that one.

        Returns
        -------
        bytes or None
            `PREVIEW_HEADER` and then 8-bit grey pixels, ``width * height`` bytes; the
            region is down-scaled by an integer step to fit the canvas.
        """
        measurement = self._measurement
        if measurement is not None and not measurement.done and measurement.reads_itself:
            with self._publish_lock:
                if not measurement.frames.closed:
                    self._show_published(measurement.frames)
        frame = self._latest
        if frame is None or frame.image is None or (since is not None and frame.index == since):
            return None
        view = view or View()
        image = frame.image
        rows, cols = image.shape
        x0 = math.floor(min(max(view.x0, 0.0), cols - 1.0))
        y0 = math.floor(min(max(view.y0, 0.0), rows - 1.0))
        x1 = math.ceil(min(max(view.x1, x0 + 1.0), float(cols)))
        y1 = math.ceil(min(max(view.y1, y0 + 1.0), float(rows)))
        width, height = max(int(view.width), 1), max(int(view.height), 1)
        step = max(1, math.ceil(max((x1 - x0) / width, (y1 - y0) / height)))
        crop = _to_8bit(image[y0:y1:step, x0:x1:step], self._source.bit_depth)
        h, w = crop.shape
        header = PREVIEW_HEADER.pack(
            PREVIEW_MAGIC,
            frame.index & 0xFFFFFFFF,
            float(frame.time) if math.isfinite(frame.time) else -1.0,
            w,
            h,
            x0,
            y0,
            step,
            8,
        )
        return header + np.ascontiguousarray(crop).tobytes()

    # -- results -----------------------------------------------------------------------

    def measurements(self) -> list[dict[str, Any]]:
        """List the project's measurements, newest first.

        Returns
        -------
        list of dict
            ``name``, ``started``, ``finished``, ``status``, ``frames``, ``source``,
            ``files`` (those there of results.csv, meta.json, config.toml).
        """
        folder = self.project_folder
        found = []
        if folder.is_dir():
            for path in folder.iterdir():
                meta_path = path / META_FILE
                if not meta_path.is_file():
                    continue
                try:
                    meta = json.loads(meta_path.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    meta = {}
                source = meta.get("source", {})
                found.append(
                    {
                        "name": path.name,
                        "started": meta.get("started"),
                        "finished": meta.get("finished"),
                        "status": meta.get("status"),
                        "frames": meta.get("frames"),
                        "source": source.get("description") if isinstance(source, dict) else None,
                        "files": [
                            name
                            for name in (RESULTS_FILE, META_FILE, "config.toml")
                            if name == "config.toml" or (path / name).is_file()
                        ],
                    }
                )
        found.sort(key=lambda m: (m["started"] or "", m["name"]), reverse=True)
        return found

    def measurement_file(self, name: str, file: str) -> Path | str:
        """Return a file of a measurement: a path, or the TOML text of its config.

        Parameters
        ----------
        name : str
            The measurement's folder name (as `measurements` lists it).
        file : {"results.csv", "meta.json", "config.toml"}
            The file; ``config.toml`` is made from ``meta.json``'s config.

        Raises
        ------
        NotFoundError
            For an unknown measurement or file.
        """
        allowed = (RESULTS_FILE, META_FILE, "config.toml")
        if file not in allowed:
            raise NotFoundError(f"no file {file!r}; a measurement has {list(allowed)}")
        known = {m["name"] for m in self.measurements()}
        if name not in known:
            raise NotFoundError(
                f"no measurement {name!r} in project {self._settings.project!r}; "
                f"there are {sorted(known)}"
            )
        folder = self.project_folder / name
        # A link out of the project (results.csv → /etc/passwd) is not the app's to serve.
        root = self.project_folder.resolve()
        read = META_FILE if file == "config.toml" else file
        path = (folder / read).resolve()
        if not path.is_relative_to(root) or not path.is_file():
            raise NotFoundError(f"measurement {name!r} has no {read} in its project folder")
        if file == "config.toml":
            try:
                meta = json.loads(path.read_text(encoding="utf-8"))
                return _config_from_dict(meta["config"]).to_toml()
            except (OSError, ValueError, KeyError, TypeError, ConfigError) as error:
                raise NotFoundError(
                    f"measurement {name!r} has no readable config in its {META_FILE}: {error}"
                ) from None
        return path


def _config_from_dict(data: dict[str, Any]) -> MeasurementConfig:
    """Rebuild a config from its `MeasurementConfig.as_dict` form (``meta.json``)."""
    camera = None
    if data.get("camera") is not None:
        options = dict(data["camera"])
        if isinstance(options.get("roi"), list):
            options["roi"] = tuple(options["roi"])
        camera = CameraSettings(**options)
    return MeasurementConfig(
        camera=camera,
        subset=data["subset"],
        upsample=data["upsample"],
        mode=data["mode"],
        px_per_mm=data.get("px_per_mm"),
        reference_point=data.get("reference_point"),
        points=tuple(Point(p["name"], p["x"], p["y"]) for p in data["points"]),
        extensometers=tuple(Extensometer(e["name"], e["a"], e["b"]) for e in data["extensometers"]),
    )


def _num(value: Any) -> float | None:
    number = float(value)
    return number if math.isfinite(number) else None


def _nums(values: np.ndarray[Any, Any]) -> list[float | None]:
    """Return a column as JSON numbers, None where it is not finite (a lost point)."""
    return [v if math.isfinite(v) else None for v in values.tolist()]


def _jsonable(value: Any) -> Any:
    from rtcorr.io.sources._base import jsonable

    return jsonable(value)
