"""Full-field 2-D DIC of a recorded sequence: ``DIR/field.h5`` (and ``DIR/field.csv``).

A grid of subsets is laid over the first frame (:func:`rtcorr.core.field.grid_points`),
every frame is measured with one :class:`~rtcorr.Tracker` holding all the grid's subsets
(one batch per frame), strains come from least-squares planes over a strain window
(:mod:`rtcorr.core.field`), and each frame's row is written and flushed at once
(:class:`rtcorr.io.fields.FieldWriter`).

Small mode compares every frame with the reference, so frames are independent: they are
measured in chunks of `CHUNK` frames, each by a fresh tracker, spread over worker
processes; the parent writes the rows in order and holds at most two chunks per worker,
so memory does not grow with the sequence. The chunks are the same whatever the number
of workers, and so are the results, to the bit. Large mode carries the subsets with the
material from frame to frame and runs in one process; its results are reported on the
reference grid.

Rerunning on the same folder resumes after the rows already complete. In small mode the
chunk that was cut short is measured again from its start (its finished rows are
skipped, not rewritten), in large mode the frames before are replayed, so a resumed run
gives the results of an uninterrupted one.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import logging
import multiprocessing
import signal
import sys
import time
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtcorr.core.errors import DegenerateSubsetWarning, InvalidInputError, RtcorrError
from rtcorr.core.field import (
    STRAIN_DEFINITIONS,
    Grid,
    StrainKind,
    grid_points,
    plane_fit_gradients,
    strains,
)
from rtcorr.core.tracking import Tracker
from rtcorr.io.fields import FieldWriter, read_field, write_long_csv
from rtcorr.io.sources import FrameSequence, open_source

__all__ = ["CHUNK", "FIELD_FILE", "run_field"]

log = logging.getLogger("rtcorr.field")

FIELD_FILE = "field.h5"
CSV_FILE = "field.csv"
#: Frames per chunk of the small mode: fixed, so that results do not depend on workers.
CHUNK = 32


@dataclass(frozen=True)
class _Job:
    """What a worker needs to measure frames: picklable, the same for every chunk."""

    source: str
    shape: tuple[int, int]
    grid: Grid
    subset: int
    upsample: int
    mode: str
    window: int
    strain: str


@dataclass
class _Rows:
    """Measured rows of consecutive source positions."""

    positions: list[int]
    frames: list[int]
    times: list[float]
    fields: NDArray[np.float32]  # (rows, 6, K): u, v, quality, exx, eyy, exy in px
    messages: list[str]


_OPENED: dict[str, tuple[FrameSequence, NDArray[Any]]] = {}


def _ignore_sigint() -> None:
    # Ctrl-C is the parent's to handle; workers are shut down by it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _open(job: _Job) -> tuple[FrameSequence, NDArray[Any]]:
    if job.source not in _OPENED:
        sequence = _as_sequence(open_source(job.source))
        reference = sequence.get_frame(0).image
        if reference is None:
            raise InvalidInputError(f"{job.source}: the reference frame cannot be read")
        _OPENED[job.source] = (sequence, reference)
    return _OPENED[job.source]


def _tracker(job: _Job, reference: NDArray[Any]) -> Tracker:
    return Tracker(
        reference,
        job.grid.points(),
        subset=job.subset,
        upsample=job.upsample,
        mode="small" if job.mode == "small" else "large",
    )


def _strain_rows(job: _Job, u: NDArray[Any], v: NDArray[Any]) -> list[NDArray[Any]]:
    grid = job.grid
    gradients = plane_fit_gradients(
        grid.scatter(u), grid.scatter(v), grid.x, grid.y, window=job.window
    )
    kind: StrainKind = "engineering" if job.strain == "engineering" else "green-lagrange"
    return [grid.gather(e) for e in strains(*gradients, kind=kind)]


def _measure_one(
    job: _Job, tracker: Tracker, sequence: FrameSequence, position: int, rows: _Rows
) -> None:
    frame = sequence.get_frame(position)
    count = job.grid.count
    image = frame.image
    problem = frame.error
    if image is not None and image.shape != job.shape:
        problem, image = f"its size {image.shape[::-1]} differs from the reference's", None
    values = np.full((6, count), np.nan, dtype=np.float32)
    if image is None:
        rows.messages.append(f"frame {frame.index}: {problem or 'unreadable'}; its row is NaN")
    else:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DegenerateSubsetWarning)
            sample = tracker.update(image, index=frame.index, time=frame.time)
        if caught:
            # One line per frame, not the tracker's list of names (thousands on a grid).
            lost = int(np.count_nonzero(np.isnan(sample.u)))
            rows.messages.append(
                f"frame {frame.index}: {lost} of {count} points lost (low correlation or "
                "subset out of the frame), NaN in this row"
            )
        values[0], values[1], values[2] = sample.u, sample.v, sample.quality
        values[3:] = _strain_rows(job, sample.u, sample.v)
    rows.positions.append(position)
    rows.frames.append(int(frame.index))
    rows.times.append(float(frame.time))
    rows.fields = np.concatenate([rows.fields, values[None]])


def _empty(job: _Job) -> _Rows:
    return _Rows([], [], [], np.zeros((0, 6, job.grid.count), dtype=np.float32), [])


def _measure_chunk(job: _Job, start: int, stop: int, keep_from: int) -> _Rows:
    """Measure positions ``start..stop-1`` with a fresh tracker; return those from `keep_from`."""
    sequence, reference = _open(job)
    tracker = _tracker(job, reference)
    rows = _empty(job)
    for position in range(start, stop):
        _measure_one(job, tracker, sequence, position, rows)
    keep = [k for k, p in enumerate(rows.positions) if p >= keep_from]
    return _Rows(
        [rows.positions[k] for k in keep],
        [rows.frames[k] for k in keep],
        [rows.times[k] for k in keep],
        rows.fields[keep],
        rows.messages,
    )


def _as_sequence(source: Any) -> FrameSequence:
    if not isinstance(source, FrameSequence):
        raise InvalidInputError(
            f"{getattr(source, 'description', source)} is a stream; full-field analysis "
            "needs a recorded sequence (files, or synthetic:?frames=N)"
        )
    return source


def _load_mask(mask: Any) -> tuple[NDArray[np.bool_] | None, str]:
    """Return the mask as a bool array and a text naming it (path or the array's hash)."""
    if mask is None:
        return None, ""
    if isinstance(mask, str | Path):
        path = Path(mask)
        if not path.exists():
            raise InvalidInputError(f"mask file {str(path)!r} does not exist")
        if path.suffix.lower() == ".npy":
            array = np.load(path)
        elif path.suffix.lower() in (".tif", ".tiff"):
            import tifffile

            array = tifffile.imread(path)
        else:
            from PIL import Image

            with Image.open(path) as image:
                array = np.asarray(image.convert("L"))
        text = str(path)
    else:
        array = np.asarray(mask)
        text = "array"
    if array.ndim != 2:
        raise InvalidInputError(f"the mask must be a 2-D image, got shape {array.shape}")
    boolean = np.asarray(array != 0)
    digest = hashlib.sha1(np.packbits(boolean).tobytes()).hexdigest()[:16]
    return boolean, f"{text} (sha1 {digest})"


class _Progress:
    """Frames done and frames/s on standard error, once a second (redrawn on a tty)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.count = 0
        self.start = time.monotonic()
        self.shown = 0.0
        self.tty = enabled and sys.stderr.isatty()

    def __call__(self, done: int, *, final: bool = False) -> None:
        self.count += 1
        now = time.monotonic()
        if not self.enabled or (now - self.shown < 1.0 and not final):
            return
        self.shown = now
        rate = self.count / max(now - self.start, 1e-9)
        line = f"field: frame {done}/{self.total}  {rate:7.1f} frames/s"
        sys.stderr.write(("\r\x1b[2K" + line) if self.tty else line + "\n")
        if final and self.tty:
            sys.stderr.write("\n")
        sys.stderr.flush()

    @property
    def rate(self) -> float:
        """Frames measured per second of wall clock so far."""
        return self.count / max(time.monotonic() - self.start, 1e-9)


def _small_chunks(first: int, total: int) -> Iterator[tuple[int, int, int]]:
    """(start, stop, keep_from) of the chunks of positions 1..total-1 from `first` on."""
    start = 1 + ((first - 1) // CHUNK) * CHUNK
    while start < total:
        stop = min(start + CHUNK, total)
        yield start, stop, max(first, start)
        start = stop


def _results(
    job: _Job, source: FrameSequence, total: int, first: int, workers: int
) -> Iterator[_Rows]:
    """Rows of positions ``first..total-1``, in order."""
    if job.mode == "large":
        sequence, reference = source, source.get_frame(0).image
        assert reference is not None
        tracker = _tracker(job, reference)
        for position in range(1, total):
            rows = _empty(job)
            _measure_one(job, tracker, sequence, position, rows)
            if position >= first:  # earlier ones replay the history of a resumed run
                yield rows
        return
    chunks = list(_small_chunks(first, total))
    if workers <= 1 or len(chunks) <= 1:
        _OPENED[job.source] = (source, source.get_frame(0).image)  # type: ignore[assignment]
        try:
            for chunk in chunks:
                yield _measure_chunk(job, *chunk)
        finally:
            _OPENED.pop(job.source, None)
        return
    context = multiprocessing.get_context("forkserver")
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_ignore_sigint
    ) as pool:
        pending: deque[concurrent.futures.Future[_Rows]] = deque()
        queue = iter(chunks)
        try:
            for chunk in queue:
                pending.append(pool.submit(_measure_chunk, job, *chunk))
                # At most two chunks per worker in flight: memory bounded by the chunks.
                if len(pending) >= 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()
            pool.shutdown(wait=True, cancel_futures=True)


def run_field(
    source: Any,
    *,
    subset: int,
    step: int,
    out: str | Path,
    roi: Sequence[float] | None = None,
    mask: Any = None,
    mode: str = "small",
    strain_window: int = 5,
    strain: str = "green-lagrange",
    upsample: int = 100,
    px_per_mm: float | None = None,
    frames: int | None = None,
    csv: bool = False,
    workers: int = 2,
    progress: bool = True,
) -> int:
    """Measure the displacement and strain fields of a sequence; return the exit code.

    Parameters
    ----------
    source : str, path or FrameSequence
        A recorded sequence (``open_source``); its first frame is the reference. Worker
        processes reopen it by name, so an already opened sequence runs in one process.
    subset : int
        N, the subset side in px.
    step : int
        Grid spacing in px.
    out : path
        The results folder: ``field.h5`` (and ``field.csv``). An existing ``field.h5``
        with the same settings is resumed.
    roi : (x0, y0, x1, y1), optional
        Region of the subset centres, px.
    mask : path or array_like, optional
        True/non-zero on the material (an image or ``.npy`` of the frame's size); a point
        is measured when its centre pixel is on it.
    mode : {"small", "large"}
        Small (fixed reference, parallel) or large (incremental, sequential) displacements.
    strain_window : int
        W, the side of the strain window in grid points (at least 2).
    strain : {"green-lagrange", "engineering"}
        The strain definition (:func:`rtcorr.core.field.strains`).
    upsample : int
        κ of the registration.
    px_per_mm : float, optional
        Scale: when given, ``u`` and ``v`` are written in mm (``x``, ``y`` stay in px).
    frames : int, optional
        Measure at most this many frames, the reference included.
    csv : bool
        Also write ``field.csv``, the long table (:func:`rtcorr.io.fields.write_long_csv`).
    workers : int
        Processes for the small mode (results do not depend on it).
    progress : bool
        Show frames and frames/s on standard error.

    Returns
    -------
    int
        0 when done, 2 for bad input (nothing measured), 130 when interrupted by Ctrl-C
        (the rows written so far are kept; rerun to resume).
    """
    try:
        return _run(
            source,
            subset=subset,
            step=step,
            out=Path(out),
            roi=roi,
            mask=mask,
            mode=mode,
            window=strain_window,
            strain=strain,
            upsample=upsample,
            px_per_mm=px_per_mm,
            frames=frames,
            csv=csv,
            workers=workers,
            progress=progress,
        )
    except (RtcorrError, OSError) as error:
        sys.stderr.write(f"rtcorr field: {error}\n")
        return 2


def _check(mode: str, window: Any, strain: str, workers: Any, frames: Any, px_per_mm: Any) -> None:
    if mode not in ("small", "large"):
        raise InvalidInputError(f"mode must be 'small' or 'large', got {mode!r}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 2:
        raise InvalidInputError(
            f"strain_window must be an integer of at least 2 grid points, got {window!r}"
        )
    if strain not in STRAIN_DEFINITIONS:
        raise InvalidInputError(
            f"strain must be one of {sorted(STRAIN_DEFINITIONS)}, got {strain!r}"
        )
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"workers must be an integer of at least 1, got {workers!r}")
    if frames is not None and (not isinstance(frames, int) or frames < 1):
        raise InvalidInputError(f"frames must be at least 1, got {frames!r}")
    if px_per_mm is not None and not float(px_per_mm) > 0:
        raise InvalidInputError(f"px_per_mm must be positive, got {px_per_mm!r}")


def _run(
    source: Any,
    *,
    subset: int,
    step: int,
    out: Path,
    roi: Sequence[float] | None,
    mask: Any,
    mode: str,
    window: int,
    strain: str,
    upsample: int,
    px_per_mm: float | None,
    frames: int | None,
    csv: bool,
    workers: int,
    progress: bool,
) -> int:
    _check(mode, window, strain, workers, frames, px_per_mm)
    name = source if isinstance(source, str) else None
    if isinstance(source, Path):
        name = str(source)
    opened = _as_sequence(open_source(name) if name is not None else source)
    try:
        reference = opened.get_frame(0)
        if reference.image is None:
            raise InvalidInputError(
                f"{opened.description}: the reference frame (the first) cannot be read "
                f"({reference.error})"
            )
        shape = (int(reference.image.shape[0]), int(reference.image.shape[1]))
        mask_array, mask_text = _load_mask(mask)
        if mask_array is not None and mask_array.shape != shape:
            raise InvalidInputError(
                f"the mask is {mask_array.shape[1]} × {mask_array.shape[0]} px, the frames "
                f"{shape[1]} × {shape[0]} px; give a mask of the frames' size"
            )
        box = None if roi is None else tuple(float(r) for r in roi)
        grid = grid_points(shape, subset=subset, step=step, roi=box, mask=mask_array)  # type: ignore[arg-type]
        job = _Job(
            source=name or "",
            shape=shape,
            grid=grid,
            subset=subset,
            upsample=upsample,
            mode=mode,
            window=window,
            strain=strain,
        )
        # Checks the subsets (featureless ones are refused) before anything is written.
        _tracker(job, reference.image)
        total = len(opened) if frames is None else min(frames, len(opened))
        attrs = {
            "subset": subset,
            "step": step,
            "roi": list(box) if box is not None else None,
            "mask": mask_text,
            "mode": mode,
            "strain_window": window,
            "strain": strain,
            "strain_definition": STRAIN_DEFINITIONS[strain],
            "upsample": upsample,
            "units": "mm" if px_per_mm else "px",
            "px_per_mm": float(px_per_mm) if px_per_mm else None,
            "strain_unit": "1",
            "xy_units": "px",
            "source": opened.description,
            "frame_shape": list(shape),
        }
        out.mkdir(parents=True, exist_ok=True)
        path = out / FIELD_FILE
        with FieldWriter(path, grid, attrs=attrs, frames_hint=total) as writer:
            status = _measure(job, opened, writer, total, px_per_mm, workers, progress)
        if status == 0:
            results = read_field(path)
            if csv:
                write_long_csv(results, out / CSV_FILE)
            sys.stdout.write(_summary(results, path) + "\n")
        return status
    finally:
        opened.close()


def _summary(results: Any, path: Path) -> str:
    """Sum up the last frame's fields: mean ± spatial standard deviation."""
    lines = [f"{len(results)} frames in {path}; last frame, mean ± spatial std:"]
    for name in ("u", "v", "exx", "eyy", "exy"):
        values = np.asarray(getattr(results, name)[-1], dtype=np.float64)
        finite = values[np.isfinite(values)]
        if finite.size:
            lines.append(f"  {name:>3} {finite.mean():+.6g} ± {finite.std():.3g}")
        else:
            lines.append(f"  {name:>3} (no valid points)")
    return "\n".join(lines)


def _measure(
    job: _Job,
    opened: FrameSequence,
    writer: FieldWriter,
    total: int,
    px_per_mm: float | None,
    workers: int,
    progress: bool,
) -> int:
    grid = job.grid
    scale = 1.0 / float(px_per_mm) if px_per_mm else 1.0
    if writer.completed_frames == 0:
        reference = opened.get_frame(0)
        zero = np.zeros(grid.count)
        writer.write(reference.index, reference.time, zero, zero, zero + 1, zero, zero, zero)
    first = writer.completed_frames
    if first >= total:
        return 0
    if not job.source:
        workers = 1
    shown = _Progress(total, progress)
    try:
        for rows in _results(job, opened, total, first, workers):
            for message in rows.messages:
                log.warning("%s", message)
            for k, position in enumerate(rows.positions):
                u, v, quality, exx, eyy, exy = rows.fields[k]
                writer.write(
                    rows.frames[k], rows.times[k], u * scale, v * scale, quality, exx, eyy, exy
                )
                shown(position + 1)
    except KeyboardInterrupt:
        shown(writer.completed_frames, final=True)
        sys.stderr.write(
            f"rtcorr field: interrupted; {writer.completed_frames} rows kept, rerun to resume\n"
        )
        return 130
    shown(writer.completed_frames, final=True)
    return 0
