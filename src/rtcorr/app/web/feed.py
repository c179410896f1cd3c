"""Frames from the acquisition thread to the measuring process: `FrameRing` and `Feed`.

A camera can be opened once, so the web app has one thread, in the web server's process,
that owns the source: it shows every frame in the live view and, while a measurement
runs, offers it to a `FrameRing`, a bounded buffer of frame slots in shared memory. The
measurement runs in a process of its own (:mod:`rtcorr.app.web.measuring`) and reads the
ring through a `Feed`, the source of its :class:`~rtcorr.app.session.Session`.

A live stream is never waited for: when the measurement falls behind and every slot is
full, the frame is dropped and counted (the count goes to the status line and to
``meta.json``), never lost silently.

A recording (a file) is read by the measuring process itself, through a `Replay`, from
its first frame to its end, as ``rtcorr measure`` reads it: no frame goes through the
ring and none is dropped. The ring's one slot then carries the other way the frame the
live view shows, copied only when the server asks for one (`publish`, `published`). A
recording the process cannot rebuild (an object that cannot be pickled, or whose class
it cannot import) is read by the acquisition thread into the ring instead, waiting for
free slots.

The measuring process reads each frame in place, without a copy: a slot is given back
when the session asks for the next frame, by which time it is done with the last one
(the tracker keeps spectra, not images; the recorder writes an image at once).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from rtcorr.app.session import finite_or_nan
from rtcorr.io.sources import Frame, FrameSource

__all__ = [
    "Feed",
    "FrameRing",
    "Replay",
    "SourceClosedByServerError",
    "SourceFailedError",
    "detach",
    "facts_of",
    "ring_slots",
    "shared_budget",
]

#: Shared memory the frame slots may take, bytes.
RING_BYTES = 128 * 2**20
#: Seconds a reader or a blocked writer waits before it looks again at the ring's state.
POLL = 0.05

# The control words, float64 (exact for counts below 2**53).
_HEAD, _TAIL, _FINISHED, _DROPPED, _DEVICE_DROPPED, _WANTED, _PUBLISHED, _READ = range(8)
_CONTROL = 16
# Each slot's facts: frame index, time, acquired (monotonic s), chip temperature, state.
_INDEX, _TIME, _ACQUIRED, _TEMPERATURE, _STATE = range(5)
_FACTS = 5
_UNREADABLE, _READABLE, _OTHER_SIZE = 0.0, 1.0, 2.0
# Why a slot holds no image, by its state.
_ERRORS = {
    _UNREADABLE: "it could not be read (the server's log says why)",
    _OTHER_SIZE: "its size differs from the source's",
}
_ALIGN = 64
_SERVER_GONE = "the rtcorr gui server ended while measuring; the results so far are kept"


def shared_budget(most: int) -> int:
    """Return the bytes a ring may take: `most`, or half the shared memory left if less.

    A container's ``/dev/shm`` is often 64 MB; writing past its end would kill the
    process (SIGBUS), not raise.
    """
    try:
        status = os.statvfs("/dev/shm")
    except OSError:  # no /dev/shm (macOS): the system's limits apply
        return most
    return max(min(most, status.f_bavail * status.f_frsize // 2), 2**20)


def ring_slots(shape: tuple[int, int], dtype: Any, *, most: int = 64) -> int:
    """Return how many frames of `shape` and `dtype` a ring holds within `RING_BYTES`.

    Less when the shared memory left is short (`shared_budget`).

    Parameters
    ----------
    shape : (int, int)
        ``(rows, cols)`` of a frame.
    dtype : dtype
        Its pixels' type.
    most : int, optional
        Upper bound.

    Returns
    -------
    int
        Between 2 and `most`.
    """
    frame_bytes = max(shape[0] * shape[1] * np.dtype(dtype).itemsize, 1)
    return max(2, min(most, shared_budget(RING_BYTES) // frame_bytes))


class SourceClosedByServerError(ConnectionError):
    """The web server's process ended while its measurement was reading frames."""

    def __init__(self, message: str = _SERVER_GONE) -> None:
        super().__init__(message)


class SourceFailedError(OSError):
    """The web server's source failed while measuring (a camera unplugged, a read error)."""


def detach(memory: shared_memory.SharedMemory) -> None:
    """Close this process's mapping of shared memory (the memory itself stays)."""
    with contextlib.suppress(BufferError):  # an array still views it: it goes with that
        memory.close()


class FrameRing:
    """A bounded buffer of frames in shared memory: one writer, one reader process.

    Parameters
    ----------
    shape : (int, int)
        ``(rows, cols)`` of the frames.
    dtype : dtype
        Their pixels' type.
    slots : int
        Frames the ring holds.
    context : multiprocessing context, optional
        The one the reader process is started from (its semaphores come from it).

    Notes
    -----
    The web server's acquisition thread writes (`offer`, `finish`); the measuring
    process reads (`frames`). For a recording that the process reads itself, slot 0
    carries the other way the frame the live view asks for (`publish`, `published`).
    The ring goes to that process as an argument of its `multiprocessing.Process`: its
    semaphores can be shared only that way. Each side closes its mapping (`close`); the
    server's side made the memory and frees it (`unlink`) once the process has ended.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        dtype: Any,
        slots: int,
        *,
        context: Any = None,
    ) -> None:
        context = context or multiprocessing.get_context()
        self.shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(dtype)
        self.slots = int(slots)
        if self.slots < 1:
            raise ValueError(f"a ring needs at least one slot, got {slots}")
        self._memory = shared_memory.SharedMemory(create=True, size=self._layout()[2])
        self._owner = True
        self._free = context.Semaphore(self.slots)
        self._filled = context.Semaphore(0)
        self._map()
        self._control[:] = 0.0
        #: Frames dropped because every slot was full (writer's count).
        self.dropped = 0
        #: Frames written.
        self.offered = 0
        self._taken_published = 0

    def _layout(self) -> tuple[int, int, int]:
        facts = _CONTROL * 8
        images = -(-(facts + self.slots * _FACTS * 8) // _ALIGN) * _ALIGN
        end = images + self.slots * self.shape[0] * self.shape[1] * self.dtype.itemsize
        return facts, images, end

    def _map(self) -> None:
        facts, images, _ = self._layout()
        buffer = self._memory.buf
        self._control = np.ndarray((_CONTROL,), np.float64, buffer, 0)
        self._facts = np.ndarray((self.slots, _FACTS), np.float64, buffer, facts)
        self._images = np.ndarray((self.slots, *self.shape), self.dtype, buffer, images)

    def __getstate__(self) -> dict[str, Any]:
        return {
            "name": self._memory.name,
            "shape": self.shape,
            "dtype": self.dtype.str,
            "slots": self.slots,
            "free": self._free,
            "filled": self._filled,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.shape = tuple(state["shape"])  # type: ignore[assignment]
        self.dtype = np.dtype(state["dtype"])
        self.slots = state["slots"]
        self._free = state["free"]
        self._filled = state["filled"]
        self._memory = shared_memory.SharedMemory(name=state["name"])
        self._owner = False
        self._map()
        self.dropped = 0
        self.offered = 0
        self._taken_published = 0

    # -- the writer ----------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once this side has let go of the shared memory."""
        return self._control is None

    @property
    def finished(self) -> bool:
        """True once no more frames will be written (or this side is closed)."""
        control = self._control
        return control is None or bool(control[_FINISHED])

    @property
    def depth(self) -> int:
        """Frames written and not yet taken by the reader (0 once closed)."""
        control = self._control
        return 0 if control is None else max(int(control[_HEAD] - control[_TAIL]), 0)

    def offer(self, frame: Frame, *, block: bool = False) -> bool:
        """Write a frame; without `block`, drop and count it when every slot is full.

        Parameters
        ----------
        frame : Frame
            The frame just acquired.
        block : bool, optional
            Wait for a free slot (a recording); give up only when the ring finishes.

        Returns
        -------
        bool
            True when the frame was written.
        """
        if self.finished:
            return False
        if not block:
            if not self._free.acquire(False):
                self.dropped += 1
                self._control[_DROPPED] = self.dropped
                return False
        else:
            while not self._free.acquire(timeout=POLL):
                if self.finished:
                    return False
        slot = self.offered % self.slots
        image = frame.image
        if image is None:
            state = _UNREADABLE
        elif image.shape != self.shape:
            state = _OTHER_SIZE
        else:
            state = _READABLE
            np.copyto(self._images[slot], image, casting="unsafe")
        temperature = frame.metadata.get("temperature_c") if frame.metadata else None
        facts = self._facts[slot]
        facts[_INDEX] = frame.index
        facts[_TIME] = frame.time
        facts[_ACQUIRED] = time.monotonic()
        facts[_TEMPERATURE] = finite_or_nan(temperature)
        facts[_STATE] = state
        self.offered += 1
        self._control[_HEAD] = self.offered
        self._filled.release()
        return True

    def count_device_drops(self, dropped: int) -> None:
        """Tell the reader how many frames the device itself dropped so far."""
        control = self._control
        if control is not None:
            control[_DEVICE_DROPPED] = dropped

    def finish(self) -> None:
        """Say that no more frames come: the reader ends once it has taken the rest."""
        control = self._control
        if control is not None:
            control[_FINISHED] = 1.0

    def close(self) -> None:
        """Let go of this side's mapping of the shared memory (idempotent).

        Only the writer's thread may close while frames are offered: `offer` is not
        guarded against a concurrent close.
        """
        if self._control is None:
            return
        self._control = self._facts = self._images = None  # type: ignore[assignment]
        detach(self._memory)

    def unlink(self) -> None:
        """Free the shared memory once both sides have closed it (its maker, idempotent).

        Only after the reader has attached, that is once its process has ended (or
        failed to start): before, it would find no such memory.
        """
        if self._owner:
            self._owner = False
            self._memory.unlink()

    # -- the live view of a recording that the measuring process reads --------------------

    def publish(self, frame: Frame) -> None:
        """Count a frame read and, when the server asked for one, copy it to slot 0."""
        control = self._control
        control[_READ] += 1
        image = frame.image
        if control[_WANTED] and image is not None and image.shape == self.shape:
            np.copyto(self._images[0], image, casting="unsafe")
            facts = self._facts[0]
            facts[_INDEX] = frame.index
            facts[_TIME] = frame.time
            control[_WANTED] = 0.0
            control[_PUBLISHED] += 1

    @property
    def read(self) -> int:
        """Frames the measuring process has read itself (0 once closed)."""
        control = self._control
        return 0 if control is None else int(control[_READ])

    def published(self) -> Frame | None:
        """Return a copy of the frame last published, if a new one came; ask for the next.

        The copy is taken only between the process's answer and the next request, so
        that it never reads a slot being written (on a CPU that may reorder stores, ARM,
        a frame may rarely come part old, part new: the live view's glitch only).
        """
        control = self._control
        if control is None or control[_WANTED]:
            return None
        frame = None
        if control[_PUBLISHED] > self._taken_published:
            self._taken_published = int(control[_PUBLISHED])
            facts = self._facts[0]
            frame = Frame(int(facts[_INDEX]), float(facts[_TIME]), self._images[0].copy())
        control[_WANTED] = 1.0
        return frame

    # -- the reader ----------------------------------------------------------------------

    @property
    def dropped_frames(self) -> int:
        """Frames dropped by the ring and by the device, as the writer last said."""
        return int(self._control[_DROPPED] + self._control[_DEVICE_DROPPED])

    def frames(self, alive: Any = None) -> Iterator[tuple[Frame, float]]:
        """Yield ``(frame, acquired)`` until the writer finishes and the ring is empty.

        Each frame's image is a view of its slot, valid until the next frame is asked for.

        Parameters
        ----------
        alive : callable, optional
            Called while no frame comes; returns False when the writer is gone for good.

        Raises
        ------
        SourceClosedByServerError
            When `alive` says the writer is gone.
        """
        held = False
        tail = int(self._control[_TAIL])
        try:
            while True:
                if held:
                    self._free.release()
                    held = False
                if not self._filled.acquire(timeout=POLL):
                    if self.finished and self._control[_HEAD] <= tail:
                        return
                    if alive is not None and not alive():
                        raise SourceClosedByServerError
                    continue
                slot = tail % self.slots
                facts = self._facts[slot]
                state = facts[_STATE]
                temperature = facts[_TEMPERATURE]
                metadata = {} if math.isnan(temperature) else {"temperature_c": temperature}
                frame = Frame(
                    index=int(facts[_INDEX]),
                    time=float(facts[_TIME]),
                    image=self._images[slot] if state == _READABLE else None,
                    metadata=metadata,
                    error=_ERRORS.get(state),
                )
                acquired = float(facts[_ACQUIRED])
                tail += 1
                self._control[_TAIL] = tail
                held = True
                yield frame, acquired
        finally:
            if held:
                self._free.release()


class Feed(FrameSource):
    """The measuring process's source: the frames of a `FrameRing`.

    Parameters
    ----------
    ring : FrameRing
        Where the frames come from.
    facts : dict
        The real source's ``source``, ``shape``, ``dtype``, ``frame_rate``,
        ``bit_depth``, ``description`` and ``metadata``, which this one reports.
    status : Connection, optional
        Where the web server sends the camera's status each time it polls it (the session
        samples the chip temperature from it), and ``("failed", why)`` when its source
        failed; its end also says that the server is gone.
    camera : dict, optional
        The camera's status when the measurement started.

    Notes
    -----
    When the server's source failed, the feed yields the frames the ring still holds and
    then raises `SourceFailedError` with the server's message: the measurement ends
    ``"failed"`` with that error, not ``"complete"``.
    """

    format_name = "feed"
    #: Seconds between two reads of what the server sent (the camera's status).
    DRAIN_INTERVAL = 1.0

    def __init__(
        self,
        ring: FrameRing,
        facts: dict[str, Any],
        status: Connection | None = None,
        camera: dict[str, Any] | None = None,
    ) -> None:
        self._ring = ring
        self._facts = facts
        self._status_connection = status
        self._camera = dict(camera or {})
        self._server_gone = False
        self._failure: str | None = None
        self._source = facts["source"]
        self._shape = tuple(facts["shape"])  # type: ignore[assignment]
        self._dtype = np.dtype(facts["dtype"])
        self._frame_rate = facts["frame_rate"]
        self._bit_depth = facts["bit_depth"]
        self._extra = {}
        #: Monotonic time at which the frame last yielded was acquired.
        self.acquired_at = math.nan

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Decline every path: a feed is made by the web app, never opened."""
        return "a feed is made by the web app's measuring process, not opened"

    @property
    def description(self) -> str:
        """The real source's description."""
        return str(self._facts["description"])

    @property
    def metadata(self) -> dict[str, Any]:
        """The real source's metadata."""
        return dict(self._facts["metadata"])

    def _alive(self) -> bool:
        self._receive()
        return not self._server_gone

    def _receive(self) -> None:
        connection = self._status_connection
        if connection is None or self._server_gone:
            return
        try:
            while connection.poll():
                message = connection.recv()
                if isinstance(message, tuple) and message[:1] == ("failed",):
                    self._failure = str(message[1])
                else:
                    self._camera = message
        except (EOFError, OSError):
            self._server_gone = True

    def status(self) -> dict[str, Any]:
        """Return the camera's status as the web server last polled it."""
        self._receive()
        return dict(self._camera)

    @property
    def dropped_frames(self) -> int:
        """Frames dropped by the ring (the measurement behind) and by the device."""
        return self._ring.dropped_frames

    def __iter__(self) -> Iterator[Frame]:
        """Yield the ring's frames until the web server finishes it.

        Raises
        ------
        SourceFailedError
            After the last frame, when the server's source failed.
        """
        drained = time.monotonic()
        for frame, acquired in self._ring.frames(self._alive):
            if self.closed:
                return
            self.acquired_at = acquired
            now = time.monotonic()
            if now - drained >= self.DRAIN_INTERVAL:
                # The server sends the camera's status once a second whether or not the
                # session asks for it: a pipe never read would fill and block the server.
                drained = now
                self._receive()
            yield frame
        # The server tells a failure before it finishes the ring: it is in the pipe now.
        self._receive()
        if self._failure is not None:
            raise SourceFailedError(self._failure)


class Replay(Feed):
    """The measuring process's source for a recording: the recording, read here.

    Parameters
    ----------
    source : FrameSource
        The recording, opened in this process; the feed closes it.
    ring : FrameRing
        Where the frames the live view asks for are published, and where the server says
        to stop (`FrameRing.finish`).
    status : Connection, optional
        As for `Feed`: its end says that the server is gone.
    """

    format_name = "replay"

    def __init__(
        self, source: FrameSource, ring: FrameRing, status: Connection | None = None
    ) -> None:
        super().__init__(ring, facts_of(source), status)
        self._real = source

    def status(self) -> dict[str, Any]:
        """Return the recording's status (a file's: empty)."""
        self._receive()
        return self._real.status()

    @property
    def dropped_frames(self) -> int:
        """Zero: a recording waits for its measurement."""
        return 0

    def __iter__(self) -> Iterator[Frame]:
        """Yield the recording's frames until its end, or until the server finishes.

        The first readable frame (the reference) is yielded even when the server has
        finished already (STOP at once after START): every measurement has its folder.
        """
        ring = self._ring
        checked = time.monotonic()
        referenced = False
        for frame in self._real:
            if self.closed or (ring.finished and referenced):
                return
            referenced = referenced or frame.image is not None
            now = time.monotonic()
            self.acquired_at = now
            if now - checked >= self.DRAIN_INTERVAL:  # an orphan stops within a second
                checked = now
                if not self._alive():
                    raise SourceClosedByServerError
            ring.publish(frame)
            yield frame

    def _close(self) -> None:
        self._real.close()


def facts_of(source: FrameSource) -> dict[str, Any]:
    """Return what a `Feed` reports of `source`: its text, shape, rate, description..."""
    return {
        "source": source.source,
        "shape": source.shape,
        "dtype": source.dtype.str,
        "frame_rate": source.frame_rate,
        "bit_depth": source.bit_depth,
        "description": source.description,
        "metadata": source.metadata,
    }
