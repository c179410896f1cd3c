"""A station's health: the facts its session log carries, each read or said unknown.

`capture_facts` is what every file's sidecar holds (when and on which boot it was
taken, whether the clock was synchronised); `health_log` the session's JSON log, with the
keys the server reads (`rtcorr.app.monitor.server.ingest`): ``battery_v``,
``cpu_temperature_c``, ``free_disk_mb`` (numbers or null), ``clock_synced`` (true,
false or null), and ``uptime_s``, ``errors`` (strings), ``not_available`` (the names of
what this station cannot read). Nothing is made up: what cannot be read is null and
named in ``not_available``.
"""

from __future__ import annotations

import datetime
import glob
import re
import shlex
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

__all__ = [
    "battery_voltage",
    "boot_id",
    "capture_facts",
    "clock_synced",
    "cpu_temperature",
    "health_log",
    "uptime_s",
]

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def boot_id() -> str | None:
    """Return the kernel's boot id (a new one at every boot), or None where there is none."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def clock_synced() -> bool | None:
    """Whether the system clock is synchronised (NTP), or None when it cannot be told.

    From ``timedatectl show -p NTPSynchronized --value`` (systemd); None without it.
    """
    command = shutil.which("timedatectl")
    if command is None:
        return None
    try:
        done = subprocess.run(
            [command, "show", "-p", "NTPSynchronized", "--value"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    answer = done.stdout.strip().lower()
    if done.returncode != 0 or answer not in ("yes", "no"):
        return None
    return answer == "yes"


def capture_facts(synced: bool | None = None) -> dict[str, Any]:
    """Return the sidecar's facts of a capture now: times, boot, clock state.

    Parameters
    ----------
    synced : bool or None, optional
        The clock's state if already asked this session; asked otherwise.
    """
    if synced is None:
        synced = clock_synced()
    return {
        "captured_at": datetime.datetime.now(datetime.UTC).isoformat(),
        "boot_id": boot_id(),
        "monotonic_s": time.monotonic(),
        "clock_synced": synced,
        "clock": {True: "synchronised", False: "not synchronised", None: "unknown"}[synced],
    }


def _first_number(text: str) -> float | None:
    found = _NUMBER.search(text)
    return float(found.group()) if found else None


def battery_voltage(spec: str | None, scale: float = 1.0) -> tuple[float | None, str | None]:
    """Read the battery's voltage from ``file:PATH`` or ``command:COMMAND``.

    Returns
    -------
    volts : float or None
        The voltage (the first number read, times `scale`), None when not available.
    error : str or None
        Why it could not be read when `spec` names a way that failed.
    """
    if spec is None:
        return None, None
    how, _, what = spec.partition(":")
    try:
        if how == "file":
            text = Path(what).read_text()
        else:
            done = subprocess.run(
                shlex.split(what), capture_output=True, text=True, timeout=10, check=False
            )
            if done.returncode != 0:
                return None, f"battery: {what!r} exited {done.returncode}"
            text = done.stdout
    except (OSError, subprocess.SubprocessError, ValueError) as error:
        return None, f"battery: {spec!r}: {error}"
    value = _first_number(text)
    if value is None:
        return None, f"battery: {spec!r} gave no number"
    return value * scale, None


def cpu_temperature() -> float | None:
    """Return the warmest thermal zone in °C (``thermal_zone*/temp``), or None."""
    values = []
    for path in glob.glob("/sys/class/thermal/thermal_zone*/temp"):
        try:
            values.append(int(Path(path).read_text().strip()) / 1000.0)
        except (OSError, ValueError):
            continue
    return max(values) if values else None


def uptime_s() -> float | None:
    """Seconds since boot (``/proc/uptime``), or None."""
    try:
        return float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def health_log(
    station: str,
    outbox: Path,
    battery: str | None,
    battery_scale: float = 1.0,
    errors: list[str] | None = None,
    synced: bool | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Return the session's health log (see the module's docstring).

    Parameters
    ----------
    station : str
        The station's name.
    outbox : Path
        The outbox (its free disk is reported).
    battery : str or None
        ``file:PATH``, ``command:COMMAND`` or None.
    battery_scale : float
        Volts per unit read.
    errors : list of str, optional
        The last errors (this session's and those not yet reported).
    synced : bool or None
        The clock's state.
    **extra
        More keys kept as given (``waiting``...).
    """
    errors = list(errors or [])
    not_available = []
    volts, problem = battery_voltage(battery, battery_scale)
    if problem:
        errors.append(problem)
    if volts is None:
        not_available.append("battery_v")
    temperature = cpu_temperature()
    if temperature is None:
        not_available.append("cpu_temperature_c")
    try:
        free = shutil.disk_usage(outbox).free / 1e6
    except OSError as error:
        free = None
        errors.append(f"free disk: {error}")
        not_available.append("free_disk_mb")
    if synced is None:
        not_available.append("clock_synced")
    up = uptime_s()
    if up is None:
        not_available.append("uptime_s")
    return {
        "station": station,
        "captured_at": datetime.datetime.now(datetime.UTC).isoformat(),
        "boot_id": boot_id(),
        "battery_v": volts,
        "cpu_temperature_c": temperature,
        "free_disk_mb": round(free, 1) if free is not None else None,
        "clock_synced": synced,
        "uptime_s": up,
        "errors": errors[-20:],
        "not_available": not_available,
        **extra,
    }
