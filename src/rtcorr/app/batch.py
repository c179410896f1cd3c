"""Offline batch measurement of long sequences: chunks of frames over worker processes.

The config's points and extensometers are measured over a recorded sequence (thesis 7:
80,000 frames and more from high-speed cameras) into the results folder that
``rtcorr measure`` writes (``results.csv`` + ``meta.json``, DESIGN.md) and, optionally,
``results.h5`` (one appendable dataset per column).

Small mode compares every frame with the reference frame (position 0), so frames are
independent: the sequence is cut into chunks of ``chunk`` frames at fixed boundaries
(positions ``0, chunk, 2 chunk, ...``), and each chunk is measured by a fresh
:class:`~rtcorr.Tracker` built on the reference frame, in a worker process that opens the
source itself (Photron MRAW memory-mapped, other readers lazy: a worker holds one frame
and one chunk of results, whatever the length of the sequence). Inside a chunk the
tracker warm-starts each frame from the last one, as :class:`~rtcorr.app.session.Session`
does; the chunk's first frame starts cold. Since the boundaries do not depend on the
number of workers or on the scheduler, the results are identical, bit for bit, for any of
them. Against a Session over the same frames they agree to the tracker's convergence
(the first frame of each chunk is searched for afresh instead of predicted).

Workers: a local :class:`concurrent.futures.ProcessPoolExecutor` (forkserver) by
default, or Dask: ``scheduler="local"`` starts a ``LocalCluster`` with one thread per
worker process, any other string is the address of a running scheduler. Dask's protocol
carries pickles, which run code where they are loaded: a scheduler address must be one
you trust, on a network you trust, or a ``tls://`` one reached with ``security`` (Dask's
mutual TLS: `scheduler_security`). The parent keeps
at most two chunks per worker in flight and writes the rows in order, so its memory does
not grow with the sequence either.

Rerunning on the same folder resumes after the rows already in ``results.csv`` (a last
line cut short by a crash is dropped): the chunk that was cut short is measured again
from its start and its finished rows are skipped, so the resumed file equals that of an
uninterrupted run. The settings in ``meta.json`` must match, or the run is refused.
Large mode is incremental (each frame starts from the last) and is refused here; use
``rtcorr measure``.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtcorr._version import __version__
from rtcorr.core.errors import DegenerateSubsetWarning, InvalidInputError, RtcorrError
from rtcorr.io.config import MeasurementConfig, _from_dict, load_config
from rtcorr.io.recorders import (
    META_FILE,
    RESULTS_FILE,
    ResultsRecorder,
    _now,
    format_rows,
    read_results,
)
from rtcorr.io.sources import FrameSequence, open_source
from rtcorr.io.sources._base import SequenceView

__all__ = ["CHUNK", "HDF5_FILE", "BatchSummary", "measure_batch", "run_batch", "scheduler_security"]

log = logging.getLogger("rtcorr.batch")

#: Frames per chunk by default: fixed boundaries, so results do not depend on workers.
#: A chunk is a task: 1024 frames of one subset are some 0.1 s of work, against a few
#: milliseconds of a Dask round trip.
CHUNK = 1024
#: Frames held for one Tracker.update_many call: at most these bytes of frames (256
#: frames of 256 × 256 px) and these subsets, enough to spread NumPy's cost per call.
_BLOCK_BYTES = 16 * 2**20
_BLOCK_SUBSETS = 256
HDF5_FILE = "results.h5"
#: Chunks queued per worker: enough that none waits for the next while the parent
#: writes, or while a scheduler's round trip (milliseconds for Dask) goes by.
_IN_FLIGHT = 4
#: Seconds to wait for a Dask scheduler to answer.
_CONNECT_TIMEOUT = 30
#: Rows gathered before each append to results.h5.
_HDF5_ROWS = 8192


@dataclass(frozen=True)
class _Job:
    """What a worker needs: picklable, the same for every chunk."""

    source: str
    view: tuple[int, int, int] | None  # (start, stop, step) of a sliced sequence
    config: dict[str, Any]
    shape: tuple[int, int]
    reference: int = 0


@dataclass
class _Rows:
    """Measured rows of the positions ``start..start+len-1``."""

    start: int
    frames: NDArray[np.int64]
    times: NDArray[np.float64]
    values: NDArray[np.float64]  # (rows, columns - 2), in the order of Tracker.columns
    messages: list[str]
    text: str  # the rows as results.csv lines, formatted by the worker


@dataclass
class BatchSummary:
    """How a batch measurement went.

    Attributes
    ----------
    folder : Path
        The results folder.
    frames : int
        Rows in ``results.csv`` at the end (those of earlier runs included).
    measured : int
        Rows written by this run.
    resumed_from : int
        Rows already there when it started (0 for a new folder).
    seconds : float
        Wall-clock time of this run.
    first_chunk : tuple of (float, int)
        When the first chunk's rows came (s from the start: the cost of starting the
        workers and opening the source in each) and how many they were.
    status : str
        ``"complete"``, ``"limit"`` (``frames`` reached) or ``"interrupted"``.
    """

    folder: Path
    frames: int = 0
    measured: int = 0
    resumed_from: int = 0
    seconds: float = 0.0
    status: str = "complete"
    messages: list[str] = field(default_factory=list)
    first_chunk: tuple[float, int] = (0.0, 0)

    @property
    def rate(self) -> float:
        """Frames measured by this run per second of wall clock."""
        return self.measured / self.seconds if self.seconds > 0 else float("nan")

    @property
    def steady_rate(self) -> float:
        """Frames per second after the first chunk: the workers' pace, their start left out."""
        at, rows = self.first_chunk
        busy = self.seconds - at
        return (self.measured - rows) / busy if busy > 0 else float("nan")


# -- workers ----------------------------------------------------------------------------

_OPENED: dict[tuple[Any, ...], tuple[FrameSequence, NDArray[Any]]] = {}


def _key(job: _Job) -> tuple[Any, ...]:
    return (job.source, job.view, job.reference)


def _ignore_sigint() -> None:
    # Ctrl-C is the parent's to handle; it shuts the workers down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _open(job: _Job) -> tuple[FrameSequence, NDArray[Any]]:
    key = _key(job)
    if key not in _OPENED:
        opened = open_source(job.source)
        if not isinstance(opened, FrameSequence):
            raise InvalidInputError(f"{job.source} is not a recorded sequence")
        sequence = opened[slice(*job.view)] if job.view is not None else opened
        reference = sequence.get_frame(job.reference).image
        if reference is None:
            raise InvalidInputError(f"{job.source}: the reference frame cannot be read")
        _OPENED.clear()  # one source per worker at a time
        _OPENED[key] = (sequence, reference)
    return _OPENED[key]


def _measure_chunk(job: _Job, start: int, stop: int, keep_from: int) -> _Rows:
    """Measure positions ``start..stop-1`` with a fresh tracker; return those from `keep_from`."""
    sequence, reference = _open(job)
    config = _from_dict(job.config)
    tracker = config.tracker(reference)
    width = len(tracker.columns) - 2
    count = stop - start
    frames = np.zeros(count, dtype=np.int64)
    times = np.full(count, np.nan)
    values = np.full((count, width), np.nan)
    messages: list[str] = []
    # Frames are measured in blocks (Tracker.update_many), as many as fit in the memory
    # budget; a frame that cannot be read leaves its row NaN.
    subsets = len(tracker.points)
    block = max(1, min(count, _BLOCK_BYTES // max(1, reference.nbytes), _BLOCK_SUBSETS // subsets))
    rows: list[int] = []
    images: list[NDArray[Any]] = []

    def measure() -> None:
        if rows:
            measured = tracker.update_many(
                images, indices=frames[rows].tolist(), times=times[rows].tolist()
            )
            values[rows] = measured.values()
            rows.clear()
            images.clear()

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DegenerateSubsetWarning)
        for k, position in enumerate(range(start, stop)):
            frame = sequence.get_frame(position)
            frames[k], times[k] = frame.index, frame.time
            image, problem = frame.image, frame.error
            if image is not None and image.shape != job.shape:
                problem, image = f"its size {image.shape[::-1]} differs from the reference's", None
            if image is None:
                messages.append(f"frame {frame.index}: {problem or 'unreadable'}; its row is NaN")
                continue
            rows.append(k)
            images.append(image)
            if len(rows) >= block:
                measure()
        measure()
    messages += [str(warning.message) for warning in caught]
    keep = keep_from - start
    frames, times, values = frames[keep:], times[keep:], values[keep:]
    return _Rows(keep_from, frames, times, values, messages, format_rows(frames, times, values))


def _chunks(first: int, total: int, chunk: int) -> Iterator[tuple[int, int, int]]:
    """(start, stop, keep_from) of the fixed chunks covering positions ``first..total-1``."""
    start = (first // chunk) * chunk
    while start < total:
        stop = min(start + chunk, total)
        yield start, stop, max(first, start)
        start = stop


# -- schedulers -------------------------------------------------------------------------


def _in_order(
    submit: Callable[..., Any],
    result: Callable[[Any], _Rows],
    cancel: Callable[[Any], None],
    chunks: list[tuple[int, int, int]],
    job: _Job,
    in_flight: int,
) -> Iterator[_Rows]:
    pending: deque[Any] = deque()
    try:
        for chunk in chunks:
            pending.append(submit(_measure_chunk, job, *chunk))
            if len(pending) >= in_flight:
                yield result(pending.popleft())
        while pending:
            yield result(pending.popleft())
    finally:
        for future in pending:
            cancel(future)


def _results(
    job: _Job,
    local: FrameSequence,
    chunks: list[tuple[int, int, int]],
    workers: int,
    scheduler: str | None,
    security: Any = None,
) -> Iterator[_Rows]:
    """Rows of the chunks, in order."""
    if scheduler is None and (workers <= 1 or len(chunks) <= 1 or not job.source):
        _OPENED.clear()
        reference = local.get_frame(job.reference).image
        assert reference is not None
        _OPENED[_key(job)] = (local, reference)
        try:
            for chunk in chunks:
                yield _measure_chunk(job, *chunk)
        finally:
            _OPENED.clear()
        return
    if scheduler is None:
        context = multiprocessing.get_context("forkserver")
        # Imported once in the fork server, these pages are shared by all workers
        # instead of loaded by each (pyMRAW brings numba: 100 MB a process).
        context.set_forkserver_preload(["rtcorr.app.batch", "pyMRAW"])
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_ignore_sigint
        ) as pool:
            try:
                yield from _in_order(
                    pool.submit,
                    lambda future: future.result(),
                    lambda future: future.cancel(),
                    chunks,
                    job,
                    _IN_FLIGHT * workers,
                )
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
        return
    yield from _dask_results(job, chunks, workers, scheduler, security)


def _local_cluster(workers: int) -> Any:
    """Start a Dask ``LocalCluster`` of `workers` one-thread processes, set for this engine."""
    import dask
    from dask.distributed import LocalCluster

    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_, which turns off glibc's adaptive
    # mmap threshold: each of the tracker's megabyte temporaries is then mapped and
    # faulted in afresh (measured: 6,200 frames/s a worker, 9,200 without). One BLAS
    # thread a worker stays, as it should with a worker per core.
    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    settings = {
        "distributed.nanny.pre-spawn-environ": environ,
        # The workers' statistical profiler samples the task's stack 100 times a
        # second, for a dashboard that is not started.
        "distributed.worker.profile.enabled": False,
        # Chunks go to the workers as soon as they are submitted (`_IN_FLIGHT` a
        # thread): queued on the scheduler instead, each waited for a round trip
        # after the last, and the workers were busy 80 % of the time, not 90-95 %.
        "distributed.scheduler.worker-saturation": math.inf,
    }
    with dask.config.set(settings):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
        )


def scheduler_security(spec: Any) -> Any:
    """Return the `distributed.security.Security` a batch connects to its scheduler with.

    Parameters
    ----------
    spec : None, Security or str
        None: none (plain ``tcp://``). A ``Security`` as is. ``"dask-config"``: the TLS
        settings of Dask's configuration (``distributed.comm.tls.*`` in
        ``~/.config/dask/*.yaml`` or ``DASK_DISTRIBUTED__COMM__TLS__...`` variables).
        Else ``"ca=FILE,cert=FILE,key=FILE"`` (PEM; ``key`` may be left out when the
        certificate file holds it): the CA that signed the cluster's certificates and
        this client's own, encryption required.

    Returns
    -------
    Security or None

    Raises
    ------
    InvalidInputError
        For a spec of another form, or a file that does not exist.
    """
    if spec is None:
        return None
    try:
        from distributed.security import Security
    except ImportError:  # pragma: no cover - dask is a dependency of the batch extra
        raise InvalidInputError(
            "a Dask scheduler needs dask.distributed: `pip install 'dask[distributed]'`"
        ) from None
    if isinstance(spec, Security):
        return spec
    usage = (
        "scheduler security must be 'dask-config' (Dask's configured TLS) or "
        "'ca=FILE,cert=FILE,key=FILE' (PEM files)"
    )
    if not isinstance(spec, str) or not spec.strip():
        raise InvalidInputError(f"{usage}, got {spec!r}")
    if spec.strip() == "dask-config":
        security = Security()
        if security.tls_ca_file is None or security.tls_client_cert is None:
            raise InvalidInputError(
                "scheduler security 'dask-config': Dask's configuration has no TLS "
                "distributed.comm.tls.ca-file and client cert (see docs/dynamics.md)"
            )
        return security
    files: dict[str, str] = {}
    for part in spec.split(","):
        name, equals, value = part.partition("=")
        name, value = name.strip(), value.strip()
        if not equals or name not in ("ca", "cert", "key") or not value or name in files:
            raise InvalidInputError(f"{usage}, got {spec[:200]!r}")
        if not Path(value).is_file():
            raise InvalidInputError(f"scheduler security: the {name} file {value!r} does not exist")
        files[name] = value
    if "ca" not in files or "cert" not in files:
        raise InvalidInputError(f"{usage}: ca and cert are needed, got {spec[:200]!r}")
    return Security(
        tls_ca_file=files["ca"],
        tls_client_cert=files["cert"],
        tls_client_key=files.get("key"),
        require_encryption=True,
    )


def _dask_results(
    job: _Job,
    chunks: list[tuple[int, int, int]],
    workers: int,
    scheduler: str,
    security: Any = None,
) -> Iterator[_Rows]:
    try:
        from dask.distributed import Client
    except ImportError:  # pragma: no cover - dask is a dependency of the batch extra
        raise InvalidInputError(
            "a Dask scheduler needs dask.distributed: `pip install 'dask[distributed]'`"
        ) from None
    cluster = None
    if scheduler == "local":
        cluster = _local_cluster(workers)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=_CONNECT_TIMEOUT, security=security)
        except (OSError, TimeoutError, ValueError, TypeError) as error:
            hint = (
                ": a tls:// scheduler needs --scheduler-security (docs/dynamics.md)"
                if scheduler.startswith("tls://") and security is None
                else ""
            )
            raise InvalidInputError(
                f"cannot reach the Dask scheduler at {scheduler!r}: {error}{hint}"
            ) from None
    try:
        threads = sum(client.nthreads().values()) or workers
        yield from _in_order(
            lambda function, *args: client.submit(function, *args, pure=False),
            lambda future: future.result(),
            lambda future: future.cancel(),
            chunks,
            job,
            _IN_FLIGHT * threads,
        )
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# -- writers ----------------------------------------------------------------------------


class _Hdf5:
    """``results.h5``: one resizable dataset per column, rows appended in order.

    Rows are appended in blocks of `_HDF5_ROWS`: a resize and a write per column cost
    about a millisecond, a fifth of a worker's chunk. What a crash keeps from the last
    block is in ``results.csv``, from which a resumed run rebuilds the copy.
    """

    def __init__(self, path: Path, columns: list[str], attrs: dict[str, Any]) -> None:
        import h5py

        self.columns = columns
        self.file: Any = None
        try:
            handle = h5py.File(path, "a")
        except OSError:  # cut by a crash: rebuilt from results.csv
            path.unlink()
            handle = h5py.File(path, "a")
        if sorted(handle.keys()) != sorted(columns):
            for name in list(handle.keys()):
                del handle[name]
            for name in columns:
                dtype = np.int64 if name == "frame" else np.float64
                handle.create_dataset(
                    name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(4096,)
                )
        for key, value in attrs.items():
            handle.attrs[key] = value
        self.file = handle
        self._pending: list[_Rows] = []
        self._count = 0

    @property
    def rows(self) -> int:
        return int(self.file["frame"].shape[0])

    def truncate(self, rows: int) -> None:
        for name in self.columns:
            self.file[name].resize((rows,))

    def append(self, columns: dict[str, NDArray[Any]]) -> None:
        count = len(columns["frame"])
        if count == 0:
            return
        start = self.rows
        for name in self.columns:
            dataset = self.file[name]
            dataset.resize((start + count,))
            dataset[start:] = columns[name]
        self.file.flush()

    def append_rows(self, rows: _Rows) -> None:
        self._pending.append(rows)
        self._count += len(rows.frames)
        if self._count >= _HDF5_ROWS:
            self.flush()

    def flush(self) -> None:
        if not self._pending:
            return
        values = np.concatenate([rows.values for rows in self._pending])
        columns: dict[str, NDArray[Any]] = {
            "frame": np.concatenate([rows.frames for rows in self._pending]),
            "time_s": np.concatenate([rows.times for rows in self._pending]),
        }
        for k, name in enumerate(self.columns[2:]):
            columns[name] = values[:, k]
        self._pending.clear()
        self._count = 0
        self.append(columns)

    def close(self) -> None:
        if self.file is not None:
            try:
                self.flush()
            finally:
                self.file.close()
                self.file = None


# -- progress ---------------------------------------------------------------------------


class _Progress:
    """Frames, frames/s and ETA on standard error: a redrawn line on a TTY, log lines else."""

    def __init__(self, total: int, first: int, enabled: bool) -> None:
        self.total, self.first, self.enabled = total, first, enabled
        self.start = time.monotonic()
        self.shown = self.start
        self.tty = enabled and sys.stderr.isatty()
        self.every = 1.0 if self.tty else 10.0

    def __call__(self, done: int, *, final: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (now - self.shown < self.every and not final):
            return
        self.shown = now
        rate = (done - self.first) / max(now - self.start, 1e-9)
        left = (self.total - done) / rate if rate > 0 else math.inf
        eta = "--:--" if not math.isfinite(left) else time.strftime("%H:%M:%S", time.gmtime(left))
        line = f"batch: frame {done}/{self.total}  {rate:8.1f} frames/s  ETA {eta}"
        if self.tty:
            sys.stderr.write("\r\x1b[2K" + line + ("\n" if final else ""))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


# -- the engine -------------------------------------------------------------------------


def _config(config: Any) -> MeasurementConfig:
    if isinstance(config, MeasurementConfig):
        return config
    if isinstance(config, str | os.PathLike):
        return load_config(config)
    if isinstance(config, dict):
        return _from_dict(config)
    raise InvalidInputError(
        f"config must be a MeasurementConfig or the path of a TOML file, got {config!r}"
    )


def _check(workers: Any, chunk: Any, frames: Any, scheduler: Any) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"workers must be an integer of at least 1, got {workers!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise InvalidInputError(f"chunk must be an integer of at least 1 frame, got {chunk!r}")
    if frames is not None and (
        isinstance(frames, bool) or not isinstance(frames, int) or frames < 1
    ):
        raise InvalidInputError(f"frames must be an integer of at least 1, got {frames!r}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler):
        raise InvalidInputError(
            f"scheduler must be None (local processes), 'local' (a Dask LocalCluster) or a "
            f"Dask scheduler address such as 'tcp://host:8786', got {scheduler!r}"
        )


def _open_sequence(source: Any) -> tuple[FrameSequence, str, tuple[int, int, int] | None, bool]:
    """Return the sequence, the string workers reopen it by, its slice, whether owned."""
    if isinstance(source, str | os.PathLike):
        name = os.fspath(source)
        opened = open_source(name)
        if not isinstance(opened, FrameSequence):
            opened.close()
            raise InvalidInputError(
                f"{opened.description} is a stream; batch measurement needs a recorded "
                "sequence (files, a video, a Photron or Phantom recording)"
            )
        return opened, name, None, True
    if isinstance(source, SequenceView):
        r = source.indices
        return source, source.root.source, (r.start, r.stop, r.step), False
    if isinstance(source, FrameSequence):
        return source, source.source, None, False
    raise InvalidInputError(
        f"source must be a path, URI or FrameSequence, got {type(source).__name__}"
    )


def _meta(
    config: MeasurementConfig, sequence: FrameSequence, columns: list[str], chunk: int
) -> dict[str, Any]:
    return {
        "config": config.as_dict(),
        "units": {
            "length": "mm" if config.px_per_mm else "px",
            "time": "s",
            "strain": "1",
            "quality": "1",
        },
        "source": {
            "description": sequence.description,
            "metadata": sequence.metadata,
            "frame_rate": sequence.frame_rate,
            "shape": list(sequence.shape),
            "frames": len(sequence),
        },
        "rtcorr_version": __version__,
        "batch": {"chunk": chunk, "reference_frame": 0},
        "columns": columns,
    }


def _resume(
    folder: Path, meta: dict[str, Any], sequence: FrameSequence
) -> tuple[int, dict[str, Any], Any]:
    """Check an existing folder against this run; return its rows, meta and results."""
    try:
        results = read_results(folder)
    except (OSError, ValueError) as error:
        raise InvalidInputError(f"cannot resume {folder}: {error}") from None
    old = results.meta
    if list(results.columns) != meta["columns"] or old.get("columns") != meta["columns"]:
        raise InvalidInputError(
            f"cannot resume {folder}: its columns {list(results.columns)} differ from this "
            f"config's {meta['columns']}; give another --out"
        )
    same = json.loads(json.dumps(meta["config"]))
    for key, want, have in (
        ("config", same, old.get("config")),
        ("batch", meta["batch"], old.get("batch")),
        ("frame shape", meta["source"]["shape"], (old.get("source") or {}).get("shape")),
    ):
        if want != have:
            raise InvalidInputError(
                f"cannot resume {folder}: its {key} in {META_FILE} ({have!r}) differs from "
                f"this run's ({want!r}); give another --out to start afresh"
            )
    rows = len(results)
    if rows > len(sequence):
        raise InvalidInputError(
            f"cannot resume {folder}: it holds {rows} rows, the source only {len(sequence)} frames"
        )
    if rows and int(results.frame[-1]) != sequence.get_frame(rows - 1).index:
        raise InvalidInputError(
            f"cannot resume {folder}: its last row is frame {int(results.frame[-1])}, "
            f"not the source's frame at position {rows - 1}; is it the same source?"
        )
    document = dict(old)
    document["status"] = "running"
    document.pop("finished", None)
    document.pop("error", None)
    document.setdefault("resumed", []).append({"at": _now(), "from_row": rows})
    return rows, document, results


def measure_batch(
    source: Any,
    *,
    config: Any,
    out: str | os.PathLike[str],
    workers: int = 2,
    scheduler: str | None = None,
    chunk: int = CHUNK,
    frames: int | None = None,
    hdf5: bool = True,
    progress: bool = False,
    security: Any = None,
) -> BatchSummary:
    """Measure a recorded sequence in chunks over worker processes (library API).

    Parameters
    ----------
    source : str, path or FrameSequence
        A recorded sequence; position 0 is the reference frame. Workers reopen it by
        its path or URI (a slice ``seq[a:b]`` by its root's, with the slice).
    config : MeasurementConfig or path
        The measurement: small mode only.
    out : path
        The results folder. A new one is created; an existing one is resumed.
    workers : int
        Worker processes (or Dask workers of a ``"local"`` cluster).
    scheduler : None, "local" or str
        None: a local process pool; ``"local"``: a Dask LocalCluster; else a Dask
        scheduler address. Dask's protocol carries pickles, which run code: a trusted
        scheduler only.
    chunk : int
        Frames per chunk (fixed boundaries: results do not depend on the workers).
    frames : int, optional
        Measure up to this many frames (the reference included).
    hdf5 : bool
        Also write ``results.h5``.
    progress : bool
        Show progress on standard error.
    security : None, Security or str
        How to reach a ``tls://`` scheduler (`scheduler_security`): Dask's TLS.

    Returns
    -------
    BatchSummary

    Raises
    ------
    InvalidInputError
        For bad input, large mode, or a folder that cannot be resumed; nothing is
        written then.
    """
    _check(workers, chunk, frames, scheduler)
    if security is not None and scheduler in (None, "local"):
        raise InvalidInputError(
            "scheduler security is for a scheduler address (tls://host:port), not for local workers"
        )
    secured = scheduler_security(security)
    settings = _config(config)
    if settings.mode != "small":
        raise InvalidInputError(
            "batch measurement needs mode = 'small': large mode is incremental (each frame "
            "starts from the last), so its frames cannot be split over workers; use "
            "`rtcorr measure` for it"
        )
    if not settings.points:
        raise InvalidInputError("the config has no points to measure")
    sequence, name, view, owned = _open_sequence(source)
    try:
        return _measure(
            sequence, name, view, settings, Path(out), workers, scheduler, chunk, frames,
            hdf5, progress, secured,
        )  # fmt: skip
    finally:
        if owned:
            sequence.close()


def _measure(
    sequence: FrameSequence,
    name: str,
    view: tuple[int, int, int] | None,
    settings: MeasurementConfig,
    out: Path,
    workers: int,
    scheduler: str | None,
    chunk: int,
    frames: int | None,
    hdf5: bool,
    progress: bool,
    security: Any = None,
) -> BatchSummary:
    if len(sequence) == 0:
        raise InvalidInputError(f"{sequence.description} holds no frames")
    reference = sequence.get_frame(0)
    if reference.image is None:
        raise InvalidInputError(
            f"{sequence.description}: the reference frame (the first) cannot be read "
            f"({reference.error})"
        )
    shape = (int(reference.image.shape[0]), int(reference.image.shape[1]))
    columns = settings.tracker(reference.image).columns  # checks the points first
    meta = _meta(settings, sequence, columns, chunk)
    total = len(sequence) if frames is None else min(frames, len(sequence))
    job = _Job(source=name, view=view, config=settings.as_dict(), shape=shape)

    existing = out / RESULTS_FILE
    if existing.exists():
        first, document, results = _resume(out, meta, sequence)
        # The recorder drops a last line cut short by the crash before appending.
        writer = ResultsRecorder(out, columns, document, append=True)
        first = writer.rows
    else:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise InvalidInputError(
                f"{out} exists and is not a results folder (no {RESULTS_FILE}); give a new "
                "or an empty folder, or one to resume"
            )
        if out.exists():
            out.rmdir()  # empty: the recorder creates it again, under this very name
        first, results = 0, None
        writer = ResultsRecorder(out, columns, meta)
    summary = BatchSummary(folder=writer.folder, resumed_from=first)
    started = time.monotonic()
    table = None
    status = "complete" if total == len(sequence) else "limit"
    try:
        if hdf5:
            attrs = {
                "columns": json.dumps(columns),
                "unit": meta["units"]["length"],
                "config": json.dumps(meta["config"]),
                "source": sequence.description,
                "rtcorr_version": __version__,
            }
            table = _Hdf5(writer.folder / HDF5_FILE, columns, attrs)
            if table.rows > first:
                table.truncate(first)
            elif table.rows < first and results is not None:
                table.append({c: results[c][table.rows : first] for c in columns})
        shown = _Progress(total, first, progress)
        chunks = list(_chunks(first, total, chunk))
        for rows in _results(job, sequence, chunks, workers, scheduler, security):
            for message in rows.messages:
                log.warning("%s", message)
            summary.messages += rows.messages
            writer.put_many(rows.frames, rows.times, rows.values, text=rows.text)
            if table is not None:
                table.append_rows(rows)
            if not summary.measured:
                summary.first_chunk = (time.monotonic() - started, len(rows.frames))
            summary.measured += len(rows.frames)
            shown(writer.rows)
        shown(writer.rows, final=True)
    except KeyboardInterrupt:
        status = "interrupted"
    except BaseException as error:
        writer.close("failed", error=f"{type(error).__name__}: {error}")
        if table is not None:
            table.close()
        raise
    finally:
        summary.seconds = time.monotonic() - started
    writer.close(status)
    if table is not None:
        table.close()
    summary.frames = writer.rows
    summary.status = status
    return summary


def run_batch(
    source: Any,
    *,
    config: Any,
    out: str | os.PathLike[str],
    workers: int = 2,
    scheduler: str | None = None,
    chunk: int = CHUNK,
    frames: int | None = None,
    hdf5: bool = True,
    progress: bool = True,
    security: Any = None,
) -> int:
    """Run a batch measurement; return the exit code.

    See :func:`measure_batch` for the parameters.

    Returns
    -------
    int
        0 when done (or a limit reached), 2 for bad input (nothing measured), 1 when a
        worker failed, 130 when interrupted (the rows so far are kept; rerun to resume).
    """
    try:
        summary = measure_batch(
            source,
            config=config,
            out=out,
            workers=workers,
            scheduler=scheduler,
            chunk=chunk,
            frames=frames,
            hdf5=hdf5,
            progress=progress,
            security=security,
        )
    except (RtcorrError, OSError) as error:
        sys.stderr.write(f"rtcorr batch: {error}\n")
        return 2
    except Exception as error:
        sys.stderr.write(f"rtcorr batch: failed: {type(error).__name__}: {error}\n")
        return 1
    if summary.status == "interrupted":
        sys.stderr.write(
            f"rtcorr batch: interrupted; {summary.frames} rows kept in {summary.folder}, "
            "rerun to resume\n"
        )
        return 130
    sys.stdout.write(
        f"{summary.measured} frames measured ({summary.frames} in all) in {summary.seconds:.2f} s "
        f"({summary.rate:.0f} frames/s) into {summary.folder}\n"
    )
    return 0
