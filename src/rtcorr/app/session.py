"""One measurement: frames from a source, through the tracker, into the recorder.

The same session serves the command line, the web app and the batch engine: it reads a
frame, measures it, writes its row at once and tells its listeners, until the source ends,
a limit is reached or it is asked to stop. A frame that cannot be read, or whose size
differs from the reference, becomes a row of NaN and a logged warning, counted in
``meta.json``'s ``unreadable_frames``; the measurement goes on. Whatever stops it (the end,
a limit, Ctrl-C, SIGTERM, a source that fails: ``"failed"`` with its ``error``), the
recorder is closed and ``meta.json`` says how it ended.

From a camera that reports its chip temperature (thesis 6.1), ``results.csv`` gets a
``temperature_c`` column after ``time_s``: the frame's own reading where the driver gives
one per frame, else the camera's `~rtcorr.io.sources.FrameSource.status` sampled at most
once a second (never a slow driver call per frame); ``meta.json`` gets its minimum, mean
and maximum, the frames the camera delivered that the measurement could not keep up with
(``dropped_frames``) and the camera's state at the end.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtcorr._version import __version__
from rtcorr.core.errors import DegenerateSubsetWarning, InvalidInputError
from rtcorr.core.tracking import Sample, Tracker
from rtcorr.io.config import MeasurementConfig
from rtcorr.io.recorders import ResultsRecorder
from rtcorr.io.sources import Frame, FrameSource, realtime

__all__ = ["Limits", "Session", "SessionSummary", "finite_or_nan"]

log = logging.getLogger("rtcorr.session")

Listener = Callable[[Sample], None]


@dataclass(frozen=True)
class Limits:
    """When a measurement stops, besides the end of its source.

    Attributes
    ----------
    frames : int, optional
        Frames to measure at most.
    duration : float, optional
        Seconds of recording to measure at most: of the frames' own time stamps where
        they have them, of the wall clock otherwise.
    rate : float, optional
        Sampling rate in Hz: frames closer than ``1 / rate`` to the last one measured are
        skipped (thesis 6.2.1: the rate is a setting, up to what the machine allows).
    """

    frames: int | None = None
    duration: float | None = None
    rate: float | None = None

    def __post_init__(self) -> None:
        if self.frames is not None and self.frames < 1:
            raise InvalidInputError(f"frames must be at least 1, got {self.frames}")
        if self.duration is not None and not self.duration > 0:
            raise InvalidInputError(f"duration must be positive (s), got {self.duration}")
        if self.rate is not None and not self.rate > 0:
            raise InvalidInputError(f"rate must be positive (Hz), got {self.rate}")


@dataclass
class SessionSummary:
    """How a measurement went.

    Attributes
    ----------
    folder : Path
        The results folder actually written.
    frames : int
        Rows written.
    bad_frames : int
        Rows of NaN for frames that could not be read.
    seconds : float
        Wall-clock time of the measurement.
    status : str
        ``"complete"``, ``"limit"`` (a limit was reached) or ``"interrupted"``.
    last : Sample or None
        The last sample measured.
    lost : dict
        Frames in which each point was lost.
    dropped_frames : int
        Frames a camera delivered that the measurement could not keep up with.
    """

    folder: Path
    frames: int = 0
    bad_frames: int = 0
    seconds: float = 0.0
    status: str = "complete"
    last: Sample | None = None
    lost: dict[str, int] = field(default_factory=dict)
    dropped_frames: int = 0

    @property
    def rate(self) -> float:
        """Frames measured per second of wall clock."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


class Session:
    """A measurement from a source into a results folder.

    Parameters
    ----------
    source : FrameSource
        Where the frames come from; its first readable frame is the reference.
    config : MeasurementConfig
        Points, extensometers and settings.
    out : path
        The results folder; an existing one is never overwritten (a numbered one is made).
    limits : Limits, optional
        Frames, duration and sampling rate.
    save_frames : bool, optional
        Also save every measured frame, losslessly, in ``frames/``.
    paced : bool, optional
        Replay a recording at its recorded frame rate, as a live camera.
    listeners : sequence of callable, optional
        Called with each sample, after its row is written.
    opened : callable, optional
        Called with the results folder as soon as it is made (before the first row), so
        that whoever watches the measurement knows where it writes, should it die.
    """

    def __init__(
        self,
        source: FrameSource,
        config: MeasurementConfig,
        out: str | Path,
        *,
        limits: Limits | None = None,
        save_frames: bool = False,
        paced: bool = False,
        listeners: Sequence[Listener] = (),
        opened: Callable[[Path], None] | None = None,
    ) -> None:
        self.source = source
        self.config = config
        self.out = Path(out)
        self.limits = limits or Limits()
        self.save_frames = save_frames
        self.paced = paced
        self.listeners = list(listeners)
        self.opened = opened
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask the measurement to stop after the current frame (thread- and signal-safe)."""
        self._stop.set()

    def _frames(self) -> Iterator[Frame]:
        if self.paced:
            return iter(realtime(self.source))
        return iter(self.source)

    def _meta(self, columns: Sequence[str]) -> dict[str, Any]:
        return {
            "config": self.config.as_dict(),
            "units": {
                "length": "mm" if self.config.px_per_mm else "px",
                "time": "s",
                "strain": "1",
                "quality": "1",
            },
            "source": {
                "description": self.source.description,
                "metadata": self.source.metadata,
                "frame_rate": self.source.frame_rate,
                "shape": list(self.source.shape),
            },
            "rtcorr_version": __version__,
            "limits": {
                "frames": self.limits.frames,
                "duration": self.limits.duration,
                "rate": self.limits.rate,
            },
            "columns": list(columns),
        }

    def run(self) -> SessionSummary:
        """Measure until the source ends, a limit is reached or :meth:`stop` is called.

        Returns
        -------
        SessionSummary
            Where the results are and how it went.

        Raises
        ------
        InvalidInputError
            Before anything is written, when the source has no readable frame or the
            points do not fit its frames.
        """
        frames = self._frames()
        reference = self._first_readable(frames)
        tracker = self.config.tracker(reference.image)  # raises for bad points, before writing
        thermometer = _Thermometer.of(self.source, reference)
        columns = list(tracker.columns)
        if thermometer is not None:
            columns.insert(columns.index("time_s") + 1, "temperature_c")
        limits = self.limits
        started = time.monotonic()
        first_time = reference.time
        last_kept = -math.inf
        summary: SessionSummary | None = None
        with ResultsRecorder(
            self.out, columns, self._meta(columns), save_frames=self.save_frames
        ) as recorder:
            summary = SessionSummary(folder=recorder.folder)
            status = "complete"
            failure: str | None = None
            try:
                if self.opened is not None:
                    self.opened(recorder.folder)
                for frame in _chain(reference, frames):
                    if self._stop.is_set():
                        status = "interrupted"
                        break
                    elapsed = time.monotonic() - started
                    clock = frame.time - first_time if math.isfinite(frame.time) else elapsed
                    if limits.duration is not None and clock > limits.duration:
                        status = "limit"
                        break
                    if limits.rate is not None:
                        if clock < last_kept + 1.0 / limits.rate - 1e-9:
                            continue
                        last_kept = clock
                    self._measure(frame, tracker, recorder, summary, thermometer)
                    if limits.frames is not None and summary.frames >= limits.frames:
                        status = "limit"
                        break
            except KeyboardInterrupt:
                status = "interrupted"
            except Exception as error:  # a camera that never came back, a failing disk
                status, failure = "failed", f"{type(error).__name__}: {error}"
                raise
            finally:
                summary.seconds = time.monotonic() - started
                summary.status = status
                summary.dropped_frames = self.source.dropped_frames
                recorder.close(status=status, error=failure, meta=self._end(thermometer, summary))
                self.source.close()
        return summary

    def _end(self, thermometer: _Thermometer | None, summary: SessionSummary) -> dict[str, Any]:
        """Return what only the end knows: dropped and unreadable frames, camera, temperature.

        ``unreadable_frames`` counts the rows of NaN for frames that could not be read (or
        were not of the reference's size): a measurement can be complete and hold them.
        """
        end: dict[str, Any] = {
            "dropped_frames": self.source.dropped_frames,
            "unreadable_frames": summary.bad_frames,
        }
        try:
            state = self.source.status()
        except Exception as error:  # a camera gone for good still gets its results closed
            state = {"error": f"{type(error).__name__}: {error}"}
        if state:
            end["camera"] = state
        if thermometer is not None:
            end["temperature_c"] = thermometer.summary()
        return end

    def _first_readable(self, frames: Iterator[Frame]) -> Frame:
        for frame in frames:
            if frame.image is not None:
                return frame
            log.warning("frame %d cannot be read (%s); skipped", frame.index, frame.error)
        raise InvalidInputError(
            f"{self.source.description} holds no readable frame to take as the reference"
        )

    def _measure(
        self,
        frame: Frame,
        tracker: Tracker,
        recorder: ResultsRecorder,
        summary: SessionSummary,
        thermometer: _Thermometer | None = None,
    ) -> None:
        image = frame.image
        problem = frame.error
        if image is not None and image.shape != tracker.shape:
            problem = f"its size {image.shape[::-1]} differs from the reference's"
            image = None
        if image is None:
            row = _nan_row(tracker.columns, frame)
            if thermometer is not None:
                row["temperature_c"] = thermometer.read(frame)
            recorder.put(row)
            summary.frames += 1
            summary.bad_frames += 1
            log.warning("frame %d: %s; its row is NaN", frame.index, problem or "unreadable")
            return
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DegenerateSubsetWarning)
            sample = tracker.update(image, index=frame.index, time=frame.time)
        for warning in caught:
            log.warning("%s", warning.message)
        row = sample.as_row()
        if thermometer is not None:
            row["temperature_c"] = thermometer.read(frame)
        recorder.put(row, image if self.save_frames else None)
        summary.frames += 1
        summary.last = sample
        for name, u in zip(sample.points, sample.u, strict=True):
            if math.isnan(u):
                summary.lost[name] = summary.lost.get(name, 0) + 1
        for listener in self.listeners:
            listener(sample)


class _Thermometer:
    """A source's chip temperature, per frame: the frame's reading, or sampled once a second."""

    INTERVAL = 1.0

    def __init__(self, source: FrameSource) -> None:
        self.source = source
        self.value = math.nan
        self.sampled = -math.inf
        self.count = 0
        self.total = 0.0
        self.low = math.inf
        self.high = -math.inf

    @classmethod
    def of(cls, source: FrameSource, first: Frame) -> _Thermometer | None:
        """Return a thermometer if the source reports a temperature with its first frame."""
        thermometer = cls(source)
        if not math.isfinite(thermometer.read(first)):
            return None
        # The first frame is read again in the loop; count it there.
        thermometer.count, thermometer.total = 0, 0.0
        thermometer.low, thermometer.high = math.inf, -math.inf
        return thermometer

    def read(self, frame: Frame) -> float:
        value = finite_or_nan(frame.metadata.get("temperature_c"))
        if math.isnan(value):
            now = time.monotonic()
            if now - self.sampled >= self.INTERVAL:
                self.sampled = now
                try:
                    self.value = finite_or_nan(self.source.status().get("temperature_c"))
                except Exception:  # a reconnecting camera: no reading this time
                    self.value = math.nan
            value = self.value
        if math.isfinite(value):
            self.count += 1
            self.total += value
            self.low, self.high = min(self.low, value), max(self.high, value)
        return value

    def summary(self) -> dict[str, Any]:
        mean = self.total / self.count if self.count else None
        return {
            "min": self.low if self.count else None,
            "mean": mean,
            "max": self.high if self.count else None,
            "readings": self.count,
        }


def finite_or_nan(value: Any) -> float:
    """Return `value` as a finite float, or NaN (a reading missing, not a number, infinite)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return math.nan
    return number if math.isfinite(number) else math.nan


def _chain(first: Frame, rest: Iterator[Frame]) -> Iterator[Frame]:
    yield first
    yield from rest


def _nan_row(columns: Sequence[str], frame: Frame) -> dict[str, float]:
    row = dict.fromkeys(columns, float("nan"))
    row["frame"] = frame.index
    row["time_s"] = frame.time
    return row
