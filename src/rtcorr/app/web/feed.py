"""The bridge between the one acquisition thread and a measurement: `Feed`.

A camera can be opened once, so the web app has one thread that owns the source: it
shows every frame in the live view and, while a measurement runs, offers it to a `Feed`,
which the :class:`~rtcorr.app.session.Session` reads as its source. A live stream is
never waited for: when the measurement falls behind and the bounded queue is full, the
frame is dropped and counted (the count goes to the status line), never lost silently. A
recording needs no such thread: a `Replay` reads it on the measuring thread, from its
first frame, and nothing is dropped.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from rtcorr.io.sources import Frame, FrameSource

__all__ = ["Feed", "Replay", "queue_length"]

#: Memory a queue of frames may hold, bytes.
QUEUE_BYTES = 256 * 2**20


def queue_length(source: FrameSource, *, most: int = 256) -> int:
    """Return how many frames of `source` a queue holds within `QUEUE_BYTES`, 2 to `most`.

    Parameters
    ----------
    source : FrameSource
        The source whose frames are queued.
    most : int, optional
        Upper bound.

    Returns
    -------
    int
        The queue length.
    """
    rows, cols = source.shape
    frame_bytes = max(rows * cols * source.dtype.itemsize, 1)
    return max(2, min(most, QUEUE_BYTES // frame_bytes))


class Feed(FrameSource):
    """A source that yields what the acquisition thread offers: a bounded queue.

    Parameters
    ----------
    source : FrameSource
        The real source, which this one describes (shape, rate, metadata) but never
        reads or closes.
    maxsize : int
        Frames the queue holds.
    status : callable, optional
        Returns the device's live status for `status` (the session samples the chip
        temperature from it). The acquisition thread polls the camera and caches it, so
        that the driver is called from one thread only; without it, the real source's
        `status` is called (a file's: empty).

    Notes
    -----
    Iteration ends when `finish` has been called and the queue is empty, or when the feed
    is closed (the session closes its source when it ends).
    """

    format_name = "feed"

    def __init__(
        self,
        source: FrameSource,
        maxsize: int,
        *,
        status: Callable[[], dict[str, Any]] | None = None,
    ) -> None:
        self._real = source
        self._status = status
        self._source = source.source
        self._shape = source.shape
        self._dtype = source.dtype
        self._frame_rate = source.frame_rate
        self._bit_depth = source.bit_depth
        self._extra = {}
        self._queue: queue.Queue[tuple[Frame, float]] = queue.Queue(maxsize)
        self._finished = threading.Event()
        self._device_dropped_at_start = source.dropped_frames
        self.dropped = 0
        self.offered = 0
        #: Monotonic time at which the frame last yielded was acquired.
        self.acquired_at = float("nan")

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Decline every path: a feed is made by the web app, never opened."""
        return "a feed is made by the web app's acquisition thread, not opened"

    @property
    def description(self) -> str:
        """The real source's description."""
        return self._real.description

    @property
    def metadata(self) -> dict[str, Any]:
        """The real source's metadata."""
        return self._real.metadata

    def status(self) -> dict[str, Any]:
        """Return the device's live status, as the acquisition thread last read it."""
        return dict(self._status()) if self._status is not None else self._real.status()

    @property
    def dropped_frames(self) -> int:
        """Frames dropped here (queue full) and by the device since the feed was made."""
        return self.dropped + self._real.dropped_frames - self._device_dropped_at_start

    @property
    def depth(self) -> int:
        """Frames waiting in the queue."""
        return self._queue.qsize()

    @property
    def finished(self) -> bool:
        """True once no more frames will be offered."""
        return self._finished.is_set() or self.closed

    def offer(self, frame: Frame, *, block: bool = False) -> bool:
        """Queue a frame; without `block`, drop and count it when the queue is full.

        Parameters
        ----------
        frame : Frame
            The frame just acquired.
        block : bool, optional
            Wait for room (a recording); give up only when the feed finishes.

        Returns
        -------
        bool
            True when the frame was queued.
        """
        if self.finished:
            return False
        item = (frame, time.monotonic())
        if not block:
            try:
                self._queue.put_nowait(item)
            except queue.Full:
                self.dropped += 1
                return False
            self.offered += 1
            return True
        while not self.finished:
            try:
                self._queue.put(item, timeout=0.05)
            except queue.Full:
                continue
            self.offered += 1
            return True
        return False

    def finish(self) -> None:
        """Say that no more frames come: iteration ends once the queue is empty."""
        self._finished.set()

    def __iter__(self) -> Iterator[Frame]:
        """Yield the queued frames until `finish` (queue drained) or `close`."""
        while not self.closed:
            try:
                frame, acquired = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._finished.is_set():
                    return
                continue
            self.acquired_at = acquired
            yield frame

    def _close(self) -> None:
        self._finished.set()


class Replay(Feed):
    """A feed that reads a recording itself, on the measuring thread, from its first frame.

    A file can be read by whoever measures it, and a measurement of a recording should
    go as fast as `rtcorr measure` goes: so no frame is handed from thread to thread.
    Each frame read is shown in the live view (`on_frame`, O(1)) before it is measured.

    Parameters
    ----------
    source : FrameSource
        The recording; it is not closed.
    on_frame : callable
        Called with every frame read.
    """

    format_name = "replay"

    def __init__(self, source: FrameSource, on_frame: Callable[[Frame], None]) -> None:
        super().__init__(source, maxsize=1)
        self._on_frame = on_frame

    def __iter__(self) -> Iterator[Frame]:
        """Yield the recording's frames until its end, `finish` or `close`."""
        for frame in self._real:
            if self.finished:
                return
            self.acquired_at = time.monotonic()
            self.offered += 1
            self._on_frame(frame)
            yield frame
