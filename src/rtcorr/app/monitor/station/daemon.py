"""``rtcorr station daemon``: the sessions of ``[schedule]`` in a loop, for a grid-powered station.

A station on batteries wakes, runs one session (``rtcorr station run``) and powers off; a
station on the grid can keep one process instead, under systemd (``Type=notify``, see
`rtcorr.app.monitor.station.systemd`), that runs `~rtcorr.app.monitor.station.session.run`
at each time of ``[schedule]``, until SIGTERM or SIGINT.

The schedule
------------
``every = "1h"``
    The first session at start, then one each hour *on the monotonic clock*: a wall clock
    set backwards or forwards (NTP, a Pi's clock without a battery) changes nothing. A
    session that lasts longer than the interval makes the slots it covered one session,
    right after it, not a storm of them.
``times = ["06:00", "18:00"]``
    Local wall-clock times (the system's zone, daylight saving time included), as
    systemd's ``OnCalendar=`` reads them; the first session at the first of them after
    start (a missed time is not run at start: the timer variant does that, with
    ``Persistent=true``). The wait itself is on the monotonic clock, in slices of at most
    `SLICE_S`, so that a clock set forwards is seen within a slice. The times that passed
    since the last session are one session, whatever their number (a clock set forwards
    by a day runs one session, not two). A clock set backwards does not bring back a time
    already run: the schedule goes on from the new time, and the first session after the
    jump does not start sooner than half the smallest gap between two times after the
    previous one, on the monotonic clock (`Times.guard_s`): the time just run comes
    again and is skipped, not run twice; at most that one time is lost, never more.

sd_notify
---------
Written by hand (the protocol is one datagram on a unix socket): with ``NOTIFY_SOCKET``
set, ``READY=1`` once the configuration is checked, ``STATUS=...`` at each change,
``WATCHDOG=1`` every ``WATCHDOG_USEC / 2`` from a thread, while the loop waits and while a
session runs for less than `session_limit_s` (a hung session stops the pings: systemd
kills and restarts the daemon), ``STOPPING=1`` at the end. Without ``NOTIFY_SOCKET`` the
daemon runs the same, silent to systemd.

A session that raises is printed with its traceback and the loop goes on; a SIGTERM during
a session lets it finish (the outbox survives a kill anyway: systemd's
``TimeoutStopSec=``).
"""

from __future__ import annotations

import contextlib
import datetime
import itertools
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from rtcorr.app.monitor.station import session
from rtcorr.app.monitor.station.config import StationConfig, StationConfigError, load_config

__all__ = [
    "SLICE_S",
    "Every",
    "Notifier",
    "Times",
    "daemon",
    "next_time",
    "session_limit_s",
]

#: The longest single wait: a wall clock set forwards is seen within it.
SLICE_S = 60.0


def next_time(
    times: Sequence[datetime.time],
    after: datetime.datetime,
    tz: datetime.tzinfo | None = None,
) -> datetime.datetime:
    """Return the first of `times` strictly after `after`.

    Parameters
    ----------
    times : sequence of datetime.time
        Times of day, wall-clock time in `tz`.
    after : datetime.datetime
        An aware instant.
    tz : tzinfo, optional
        The zone of `times`; None: the system's local zone (``TZ``, ``/etc/localtime``),
        daylight saving time included.

    Returns
    -------
    datetime.datetime
        An aware instant, in `tz` (or with the local offset of that day). A time that does
        not exist that day (in the hour skipped in spring) is read with the offset before
        the change: 02:30 is 03:30.
    """
    if not times:
        raise ValueError("no times")
    local = after.astimezone(tz)
    # Three days cover any zone's transitions; the first day after `after` always has one.
    for day in range(3):
        date = local.date() + datetime.timedelta(days=day)
        for at in sorted(times):
            naive = datetime.datetime.combine(date, at)
            # A naive datetime's astimezone() reads it as system local time (mktime).
            candidate = naive.replace(tzinfo=tz) if tz is not None else naive.astimezone()
            if candidate > after:
                return candidate
    raise AssertionError("unreachable: a day has every time of day")  # pragma: no cover


@dataclass
class Every:
    """``[schedule] every``: due every `every_s` on the monotonic clock, the first at start.

    Parameters
    ----------
    every_s : float
        The interval.
    """

    every_s: float
    _due: float | None = field(default=None, repr=False)

    def due(self, mono: float, wall: datetime.datetime) -> bool:
        """Whether a session starts now (and consume its slot when so)."""
        del wall  # The wall clock plays no part: that is the point.
        if self._due is None:
            self._due = mono
        if mono < self._due:
            return False
        # The slots a long session covered are one session: the next is the first ahead.
        missed = int((mono - self._due) // self.every_s)
        self._due += (missed + 1) * self.every_s
        return True

    def wait_s(self, mono: float, wall: datetime.datetime) -> float:
        """Seconds until the next session, on the monotonic clock."""
        del wall
        return 0.0 if self._due is None else max(0.0, self._due - mono)

    def next_at(self, mono: float, wall: datetime.datetime) -> datetime.datetime:
        """When the next session is, as a wall-clock instant (for the status line)."""
        return wall + datetime.timedelta(seconds=self.wait_s(mono, wall))


@dataclass
class Times:
    """``[schedule] times``: local wall-clock times, guarded by the monotonic clock.

    Parameters
    ----------
    times : sequence of datetime.time
        The times of day.
    start : datetime.datetime
        The daemon's start (aware): the first session is at the first time after it.
    tz : tzinfo, optional
        The zone of `times` (None: the system's, as `next_time`).
    """

    times: Sequence[datetime.time]
    start: datetime.datetime
    tz: datetime.tzinfo | None = None
    skipped: int = 0
    _last_wall: datetime.datetime = field(init=False, repr=False)
    _last_mono: float | None = field(default=None, init=False, repr=False)
    _went_back: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        self._last_wall = self.start

    @property
    def guard_s(self) -> float:
        """Half the smallest gap between two times (of consecutive days too), in seconds."""
        seconds = sorted(t.hour * 3600 + t.minute * 60 + t.second for t in self.times)
        gaps = [b - a for a, b in itertools.pairwise(seconds)]
        gaps.append(seconds[0] + 86400 - seconds[-1])
        return min(gaps) / 2

    def due(self, mono: float, wall: datetime.datetime) -> bool:
        """Whether a session starts now (and consume the times that passed when so)."""
        if wall < self._last_wall:
            # The clock went backwards: go on from the new time; the guard below stops the
            # time just run from running again.
            self._last_wall = wall
            self._went_back = True
        if wall < next_time(self.times, self._last_wall, self.tz):
            return False
        # Every time up to now is consumed by this one decision: one session, not a storm.
        self._last_wall = wall
        went_back, self._went_back = self._went_back, False
        # Only after a clock set backwards: a clock set forwards makes a session late, and
        # the next time is no repeat of it.
        if went_back and self._last_mono is not None and mono - self._last_mono < self.guard_s:
            self.skipped += 1
            return False
        self._last_mono = mono
        return True

    def wait_s(self, mono: float, wall: datetime.datetime) -> float:
        """Seconds until the next time, by the wall clock now (the caller waits in slices)."""
        del mono
        later = next_time(self.times, self._last_wall, self.tz)
        return max(0.0, (later - wall).total_seconds())

    def next_at(self, mono: float, wall: datetime.datetime) -> datetime.datetime:
        """When the next session is, as a wall-clock instant (for the status line)."""
        return wall + datetime.timedelta(seconds=self.wait_s(mono, wall))


def session_limit_s(config: StationConfig) -> float:
    """How long a session may run before the watchdog takes it as hung.

    Its uploads end by ``[server] session_s``; a request can take ``timeout_s`` past it,
    and the capture and the health log come before: 5 minutes for them.
    """
    return config.session_s + 2 * config.timeout_s + 300.0


class Notifier:
    """sd_notify by hand: datagrams to ``NOTIFY_SOCKET``, nothing when it is not set.

    Parameters
    ----------
    environ : mapping, optional
        Where ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` are read (default:
        ``os.environ``).
    """

    def __init__(self, environ: Any = None) -> None:
        environ = os.environ if environ is None else environ
        address = environ.get("NOTIFY_SOCKET") or None
        # An abstract socket is written "@name"; its address starts with a NUL.
        if address is not None and address.startswith("@"):
            address = "\0" + address[1:]
        self.address: str | None = address
        self.watchdog_s: float | None = None
        usec = environ.get("WATCHDOG_USEC")
        pid = environ.get("WATCHDOG_PID")
        # WATCHDOG_PID names the process meant to ping; another one (a child) must not.
        if usec and (not pid or pid == str(os.getpid())):
            with contextlib.suppress(ValueError):
                self.watchdog_s = int(usec) / 1e6 if int(usec) > 0 else None
        self._socket: socket.socket | None = None
        self._lock = threading.Lock()
        self._warned = False

    def send(self, *lines: str) -> None:
        """Send ``KEY=VALUE`` lines as one datagram; a failure is printed once, not raised."""
        if self.address is None:
            return
        data = "\n".join(line.replace("\n", " ") for line in lines).encode()
        with self._lock:
            try:
                if self._socket is None:
                    self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._socket.sendto(data, self.address)
            except OSError as error:
                if not self._warned:
                    self._warned = True
                    print(f"daemon: NOTIFY_SOCKET {self.address!r}: {error}", file=sys.stderr)

    def close(self) -> None:
        """Close the socket."""
        with self._lock:
            if self._socket is not None:
                self._socket.close()
                self._socket = None


class _Watchdog:
    """Pings ``WATCHDOG=1`` every half period while the loop says it is alive."""

    def __init__(self, notifier: Notifier) -> None:
        self.notifier = notifier
        self.period_s = (notifier.watchdog_s or 0.0) / 2
        # Real monotonic time: the watchdog is systemd's clock, not the (injected) schedule's.
        self._alive_until = time.monotonic() + 3 * max(self.period_s, SLICE_S)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)

    def alive_for(self, seconds: float) -> None:
        self._alive_until = time.monotonic() + seconds

    def _run(self) -> None:
        while not self._stop.is_set():
            if time.monotonic() < self._alive_until:
                self.notifier.send("WATCHDOG=1")
            self._stop.wait(self.period_s)

    def __enter__(self) -> _Watchdog:
        if self.period_s > 0 and self.notifier.address is not None:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)


@contextlib.contextmanager
def _signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM and SIGINT set `stop` (only the main thread may install handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(number: int, frame: object) -> None:
        # Not stop.set() here: the handler runs in the main thread, which may hold the
        # event's lock inside stop.wait(); a thread takes the lock when it is free.
        threading.Thread(target=stop.set, name="sd-stop").start()

    previous = {
        number: signal.signal(number, handler) for number in (signal.SIGTERM, signal.SIGINT)
    }
    try:
        yield
    finally:
        for number, before in previous.items():
            signal.signal(number, before)


def _local_now() -> datetime.datetime:
    return datetime.datetime.now().astimezone()


def daemon(
    config_path: Path | str,
    stdout: TextIO = sys.stdout,
    *,
    stop: threading.Event | None = None,
    sleep: Callable[[float], object] | None = None,
    clock: Callable[[], float] = time.monotonic,
    wall: Callable[[], datetime.datetime] = _local_now,
    run: Callable[[Path | str, TextIO], int] | None = None,
    environ: Any = None,
) -> int:
    """``rtcorr station daemon``: run the sessions of ``[schedule]`` until stopped.

    Parameters
    ----------
    config_path : Path or str
        ``station.toml``, with ``[schedule]`` and ``[camera] source``.
    stdout : text stream
        Where the daemon's lines and the sessions' lines are printed (the journal).
    stop : threading.Event, optional
        Set to stop (tests); SIGTERM and SIGINT set it too when called in the main thread.
    sleep : callable, optional
        Waits a number of seconds; default: wait on `stop` (a stop ends the wait at once).
    clock : callable
        The monotonic clock of the schedule (seconds).
    wall : callable
        The wall clock (aware datetimes) of ``times``.
    run : callable, optional
        A session (default `rtcorr.app.monitor.station.session.run`).
    environ : mapping, optional
        The environment of sd_notify (default ``os.environ``).

    Returns
    -------
    int
        0 at a clean stop; 2 for a bad configuration (no ``[schedule]``, no source), the
        reason printed.
    """
    try:
        config = load_config(config_path)
    except StationConfigError as error:
        print(f"error: {error}", file=stdout)
        return session.EXIT_CONFIG
    if not config.scheduled:
        print(
            f"error: {config.path}: [schedule] is missing: the daemon needs "
            'every = "1h" or times = ["06:00", "18:00"]',
            file=stdout,
        )
        return session.EXIT_CONFIG
    if config.source is None:
        print(
            f"error: {config.path}: [camera] source is missing: the daemon's sessions "
            "capture from it",
            file=stdout,
        )
        return session.EXIT_CONFIG
    stop = threading.Event() if stop is None else stop
    wait = sleep if sleep is not None else stop.wait
    run = session.run if run is None else run
    schedule: Every | Times = (
        Every(config.every_s) if config.every_s is not None else Times(config.times, wall())
    )
    notifier = Notifier(environ)
    limit_s = session_limit_s(config)
    described = (
        f"every {config.every_s:g} s (monotonic clock)"
        if config.every_s is not None
        else "at " + ", ".join(t.strftime("%H:%M") for t in config.times) + " local time"
    )
    sessions = 0
    print(f"daemon: {config.name}: sessions {described}", file=stdout, flush=True)
    with _signals(stop):
        # READY=1 first: systemd takes a WATCHDOG=1 before it for a start.
        notifier.send("READY=1", f"STATUS=started: sessions {described}")
        watchdog = _Watchdog(notifier).__enter__()
        try:
            while not stop.is_set():
                mono, now = clock(), wall()
                if not schedule.due(mono, now):
                    pause = min(schedule.wait_s(mono, now), SLICE_S)
                    if watchdog.period_s > 0:
                        pause = min(pause, watchdog.period_s)
                    watchdog.alive_for(pause + max(2 * watchdog.period_s, SLICE_S))
                    # A zero wait after a skipped time would spin: wait a little at least.
                    wait(max(pause, 0.05))
                    continue
                sessions += 1
                watchdog.alive_for(limit_s)
                notifier.send(f"STATUS=session {sessions} running since {now:%Y-%m-%d %H:%M}")
                print(f"daemon: session {sessions} at {now.isoformat()}", file=stdout, flush=True)
                try:
                    code: int | str = run(config.path, stdout)
                except Exception:  # the next session may work: print it, go on
                    code = "raised"
                    print(
                        f"daemon: session {sessions} raised:\n{traceback.format_exc()}",
                        file=stdout,
                        flush=True,
                    )
                mono, now = clock(), wall()
                later = schedule.next_at(mono, now)
                print(
                    f"daemon: session {sessions} exit {code}; next at {later.isoformat()}",
                    file=stdout,
                    flush=True,
                )
                notifier.send(
                    f"STATUS=session {sessions} exit {code}; next at {later:%Y-%m-%d %H:%M}"
                )
        finally:
            watchdog.__exit__()
            notifier.send("STOPPING=1", f"STATUS=stopped after {sessions} sessions")
            notifier.close()
    if isinstance(schedule, Times) and schedule.skipped:
        print(
            f"daemon: {schedule.skipped} times skipped: the clock went backwards to a "
            "time already run",
            file=stdout,
        )
    print(f"daemon: stopped after {sessions} sessions", file=stdout, flush=True)
    return session.EXIT_OK
