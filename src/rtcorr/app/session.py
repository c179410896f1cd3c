"""One measurement: frames from a source, through the tracker, into the recorder.

The same session serves the command line, the web app and the batch engine: it reads a
frame, measures it, writes its row at once and tells its listeners, until the source ends,
a limit is reached or it is asked to stop. A frame that cannot be read, or whose size
differs from the reference, becomes a row of NaN and a logged warning; the measurement
goes on. Whatever stops it (the end, a limit, Ctrl-C, SIGTERM), the recorder is closed and
``meta.json`` says how it ended.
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

__all__ = ["Limits", "Session", "SessionSummary"]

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
    """

    folder: Path
    frames: int = 0
    bad_frames: int = 0
    seconds: float = 0.0
    status: str = "complete"
    last: Sample | None = None
    lost: dict[str, int] = field(default_factory=dict)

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
    ) -> None:
        self.source = source
        self.config = config
        self.out = Path(out)
        self.limits = limits or Limits()
        self.save_frames = save_frames
        self.paced = paced
        self.listeners = list(listeners)
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask the measurement to stop after the current frame (thread- and signal-safe)."""
        self._stop.set()

    def _frames(self) -> Iterator[Frame]:
        if self.paced:
            return iter(realtime(self.source))
        return iter(self.source)

    def _meta(self, tracker: Tracker) -> dict[str, Any]:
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
            "columns": tracker.columns,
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
        limits = self.limits
        started = time.monotonic()
        first_time = reference.time
        last_kept = -math.inf
        summary: SessionSummary | None = None
        with ResultsRecorder(
            self.out, tracker.columns, self._meta(tracker), save_frames=self.save_frames
        ) as recorder:
            summary = SessionSummary(folder=recorder.folder)
            status = "complete"
            try:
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
                    self._measure(frame, tracker, recorder, summary)
                    if limits.frames is not None and summary.frames >= limits.frames:
                        status = "limit"
                        break
            except KeyboardInterrupt:
                status = "interrupted"
            finally:
                summary.seconds = time.monotonic() - started
                summary.status = status
                recorder.close(status=status)
                self.source.close()
        return summary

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
    ) -> None:
        image = frame.image
        problem = frame.error
        if image is not None and image.shape != tracker.shape:
            problem = f"its size {image.shape[::-1]} differs from the reference's"
            image = None
        if image is None:
            recorder.put(_nan_row(tracker.columns, frame))
            summary.frames += 1
            summary.bad_frames += 1
            log.warning("frame %d: %s; its row is NaN", frame.index, problem or "unreadable")
            return
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DegenerateSubsetWarning)
            sample = tracker.update(image, index=frame.index, time=frame.time)
        for warning in caught:
            log.warning("%s", warning.message)
        recorder.put(sample.as_row(), image if self.save_frames else None)
        summary.frames += 1
        summary.last = sample
        for name, u in zip(sample.points, sample.u, strict=True):
            if math.isnan(u):
                summary.lost[name] = summary.lost.get(name, 0) + 1
        for listener in self.listeners:
            listener(sample)


def _chain(first: Frame, rest: Iterator[Frame]) -> Iterator[Frame]:
    yield first
    yield from rest


def _nan_row(columns: Sequence[str], frame: Frame) -> dict[str, float]:
    row = dict.fromkeys(columns, float("nan"))
    row["frame"] = frame.index
    row["time_s"] = frame.time
    return row
