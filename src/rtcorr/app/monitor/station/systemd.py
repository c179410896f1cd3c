"""``rtcorr station install-systemd``: the systemd units of a station's ``[schedule]``.

Three units, for two ways of running the same sessions; enable one of them, not both:

``rtcorr-station.timer`` + ``rtcorr-station.service``
    The timer starts the oneshot service, ``rtcorr station run --config ABS``, at each
    time of ``[schedule]``: ``times`` are ``OnCalendar=*-*-* HH:MM:00`` lines (local time,
    as the daemon reads them) with ``Persistent=true``, so a time missed while the station
    was off runs at boot; ``every`` is ``OnUnitActiveSec=`` with ``OnBootSec=`` (a
    monotonic timer has nothing to catch up: ``Persistent=`` only acts on
    ``OnCalendar=``). The way for a station that boots, works and is switched off, and
    for a grid-powered one that wants nothing resident.
``rtcorr-station-daemon.service``
    ``rtcorr station daemon --config ABS`` (`rtcorr.app.monitor.station.daemon`),
    ``Type=notify`` with ``WatchdogSec=`` and ``Restart=on-failure``: for a grid-powered
    station.

Exit code 3 (something waits in the outbox) is ``SuccessExitStatus=``: the next session
sends it, the unit is not failed for a server that was down.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import TextIO

from rtcorr.app.monitor.station.config import StationConfig, StationConfigError, load_config

__all__ = [
    "DAEMON",
    "SERVICE",
    "TIMER",
    "WATCHDOG_S",
    "default_executable",
    "install",
    "install_systemd",
    "units",
]

SERVICE = "rtcorr-station.service"
TIMER = "rtcorr-station.timer"
DAEMON = "rtcorr-station-daemon.service"
#: The daemon's ``WatchdogSec=``: it pings every half of it, waiting or in a session.
WATCHDOG_S = 120


def _quote(word: str) -> str:
    # systemd splits ExecStart= on spaces and reads C-like quotes; a path with a space (or
    # a quote, a backslash) must be quoted, and % is a specifier.
    word = word.replace("%", "%%")
    if any(c.isspace() or c in "\"'\\" for c in word):
        return '"' + word.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return word


def _seconds(seconds: float) -> str:
    return f"{int(seconds)}s" if seconds == int(seconds) else f"{seconds:g}s"


def default_executable() -> str:
    """Return the ``rtcorr`` being run: ``sys.argv[0]``, beside this Python, or on PATH.

    Returns
    -------
    str
        An absolute path.

    Raises
    ------
    StationConfigError
        No ``rtcorr`` found: give ``--executable``.
    """
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    # Not resolve(): a venv's rtcorr must stay the venv's path, symlinks and all.
    if argv0 is not None and argv0.name.startswith("rtcorr") and argv0.exists():
        return os.path.abspath(argv0)
    # The one beside this Python (a venv's bin/), which need not be on PATH.
    beside = Path(sys.executable).with_name("rtcorr")
    if beside.exists():
        return str(beside)
    found = shutil.which("rtcorr")
    if found is None:
        raise StationConfigError("no rtcorr executable found on PATH")
    return os.path.abspath(found)


def units(config: StationConfig, *, user: str | None, executable: str) -> dict[str, str]:
    """Return the text of the three units of `config`.

    Parameters
    ----------
    config : StationConfig
        A configuration with ``[schedule]``.
    user : str or None
        ``User=`` of the services (None: root, systemd's default).
    executable : str
        The absolute path of ``rtcorr``.

    Returns
    -------
    dict
        File name to text, for `SERVICE`, `TIMER` and `DAEMON`.

    Raises
    ------
    StationConfigError
        No ``[schedule]``, or a `user` that systemd would not take.
    """
    if not config.scheduled:
        raise StationConfigError(
            f"{config.path}: [schedule] is missing: the timer needs "
            'every = "1h" or times = ["06:00", "18:00"]'
        )
    if user is not None and (not user or any(c.isspace() or c in "/:%" for c in user)):
        raise StationConfigError(f"--user {user!r} is not a user name")
    toml = _quote(str(config.path.resolve()))
    command = _quote(executable)
    account = f"User={user}\n" if user else ""
    unit = (
        # The uploads need the network up; the timestamps a synchronised clock (the session
        # records whether it was).
        "Wants=network-online.target\nAfter=network-online.target time-sync.target\n"
    )
    service = (
        "[Unit]\n"
        "Description=rtcorr station: one session (capture, health log, upload)\n"
        f"{unit}\n"
        "[Service]\n"
        "Type=oneshot\n"
        f"ExecStart={command} station run --config {toml}\n"
        "SuccessExitStatus=3\n"
        f"{account}"
        # A session ends its uploads by [server] session_s; this bounds a hung one.
        f"TimeoutStartSec={_seconds(config.session_s + 2 * config.timeout_s + 300)}\n"
    )
    if config.every_s is not None:
        calendar = (
            # Persistent= only acts on OnCalendar=: a monotonic timer has nothing to
            # catch up; OnBootSec= makes the first session after a boot.
            f"OnBootSec=1min\nOnUnitActiveSec={_seconds(config.every_s)}\n"
        )
    else:
        calendar = "".join(f"OnCalendar=*-*-* {t:%H:%M}:00\n" for t in config.times)
    timer = (
        "[Unit]\n"
        "Description=rtcorr station: the sessions of [schedule]\n"
        "\n"
        "[Timer]\n"
        f"{calendar}"
        # A time missed while the station was off runs at the next boot.
        "Persistent=true\n"
        "AccuracySec=1s\n"
        f"Unit={SERVICE}\n"
        "\n"
        "[Install]\n"
        "WantedBy=timers.target\n"
    )
    daemon = (
        "[Unit]\n"
        "Description=rtcorr station daemon: the sessions of [schedule], in a loop\n"
        f"{unit}\n"
        "[Service]\n"
        "Type=notify\n"
        "NotifyAccess=main\n"
        f"ExecStart={command} station daemon --config {toml}\n"
        f"{account}"
        f"WatchdogSec={WATCHDOG_S}\n"
        "Restart=on-failure\n"
        "RestartSec=30\n"
        # At a stop, a session in progress may finish its request; the outbox survives
        # the kill that follows anyway.
        "TimeoutStopSec=90\n"
        "\n"
        "[Install]\n"
        "WantedBy=multi-user.target\n"
    )
    return {SERVICE: service, TIMER: timer, DAEMON: daemon}


def install_systemd(
    config_path: Path | str, folder: Path, *, user: str | None, executable: str
) -> list[Path]:
    """Write the three units of ``station.toml``'s ``[schedule]`` into `folder`.

    Parameters
    ----------
    config_path : Path or str
        ``station.toml``; its absolute path goes into the units.
    folder : Path
        Where the units go (``/etc/systemd/system``); created if missing.
    user : str or None
        ``User=`` of the services.
    executable : str
        The ``rtcorr`` the units run (made absolute).

    Returns
    -------
    list of Path
        The files written: `SERVICE`, `TIMER`, `DAEMON`.

    Raises
    ------
    StationConfigError
        A bad configuration, no ``[schedule]``.
    OSError
        The folder cannot be written.
    """
    config = load_config(config_path)
    texts = units(config, user=user, executable=os.path.abspath(executable))
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in texts.items():
        path = folder / name
        # Whole or not at all: systemd must never read half a unit.
        partial = path.with_name(f".{name}.tmp")
        partial.write_text(text, encoding="utf-8")
        partial.chmod(0o644)
        partial.replace(path)
        written.append(path)
    return written


def install(
    config_path: Path | str,
    folder: Path,
    stdout: TextIO = sys.stdout,
    *,
    user: str | None = None,
    executable: str | None = None,
) -> int:
    """``rtcorr station install-systemd``: write the units, print what to run next.

    Parameters
    ----------
    config_path : Path or str
        ``station.toml``.
    folder : Path
        Where the units go.
    stdout : text stream
        Where the lines are printed.
    user : str, optional
        ``User=`` of the services.
    executable : str, optional
        The ``rtcorr`` the units run (default `default_executable`).

    Returns
    -------
    int
        0 when written; 2 for a bad configuration or a folder that cannot be written,
        the reason printed.
    """
    try:
        paths = install_systemd(
            config_path,
            folder,
            user=user,
            executable=executable if executable is not None else default_executable(),
        )
    except StationConfigError as error:
        print(f"error: {error}", file=stdout)
        return 2
    except OSError as error:
        print(
            f"error: cannot write the units into {folder} ({error}): run it as root, or "
            "give --folder",
            file=stdout,
        )
        return 2
    for path in paths:
        print(f"wrote {path}", file=stdout)
    print(
        "then, for sessions on a timer (a missed time runs at boot):\n"
        f"  systemctl daemon-reload; systemctl enable --now {TIMER}\n"
        "or, for a grid-powered station, the daemon (not both):\n"
        f"  systemctl daemon-reload; systemctl enable --now {DAEMON}\n"
        f"and follow it with: journalctl -u {SERVICE} -u {DAEMON} -f",
        file=stdout,
    )
    return 0
