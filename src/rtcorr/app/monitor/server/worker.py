"""The analysis worker: a thread that takes jobs from the queue until it is stopped.

Each job is claimed (`~rtcorr.app.monitor.server.queue.claim`), analysed
(`~rtcorr.app.monitor.server.analysis.Analyser`) and finished with its result in one
transaction; an error is recorded on the job, which is tried again up to
`~rtcorr.app.monitor.server.queue.MAX_ATTEMPTS` times. After each result, the alert
service is told which site changed. Several workers, in one process or several (on
PostgreSQL), share the queue without taking the same job.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from rtcorr.app.monitor.server.analysis import Analyser, AnalysisError
from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.queue import Job, claim_many, fail, finish, worker_name

__all__ = ["Worker"]

log = logging.getLogger("rtcorr.server")
#: Seconds an idle worker waits before it looks at the queue again (unless woken).
IDLE_S = 0.5
#: Jobs a worker takes at once: one write transaction for several claims.
BATCH = 4


class Worker:
    """Analyse queued images in a thread.

    Parameters
    ----------
    context : ServerContext
        The server's database and store.
    analyser : Analyser, optional
        Shared by the workers of a process (its trackers are kept between images).
    on_result : callable, optional
        Called with the site's id after each result is stored (the alert service).
    """

    def __init__(
        self,
        context: ServerContext,
        analyser: Analyser | None = None,
        on_result: Callable[[int], None] | None = None,
    ) -> None:
        self.context = context
        self.analyser = analyser or Analyser(context)
        self.on_result = on_result
        self.name = worker_name()
        self.analysed = 0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Worker:
        """Start the thread; return the worker."""
        self._thread = threading.Thread(target=self._run, name=f"analysis {self.name}", daemon=True)
        self._thread.start()
        return self

    def wake(self) -> None:
        """Look at the queue now (a new image was queued)."""
        self._wake.set()

    def stop(self) -> None:
        """Finish the job in hand and stop."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=60)

    def run_once(self) -> bool:
        """Analyse the next jobs if there are any (up to `BATCH`); return whether there were."""
        taken = claim_many(self.context.db, self.name, BATCH)
        for job in taken:
            if self._stop.is_set():
                # Left running: taken back at the next start, or by another after its lease.
                break
            self._analyse(job)
        return bool(taken)

    def _analyse(self, job: Job) -> None:
        try:
            row = self.analyser.analyse(job)
        except AnalysisError as error:
            log.warning("image %d: %s", job.image_id, error)
            fail(self.context.db, job, str(error))
            return
        except Exception as error:  # a bug must not stop the queue: recorded on the job
            log.exception("image %d: analysis failed", job.image_id)
            fail(self.context.db, job, f"{type(error).__name__}: {error}")
            return
        if finish(self.context.db, job, row):
            self.analysed += 1
            if self.on_result is not None:
                self.on_result(job.site_id)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                busy = self.run_once()
            except Exception:  # the database away a moment: try again after a pause
                log.exception("analysis worker: the queue could not be read")
                busy = False
            if not busy:
                self._wake.wait(IDLE_S)
                self._wake.clear()
