"""A station's configuration: ``station.toml``, read and checked before anything runs.

::

    [station]
    name = "massif-1"
    outbox = "/var/lib/rtcorr/outbox"   # relative: to the folder of station.toml
    [server]
    url = "https://monitor.example.org"
    token = "..."                        # or token_file = "..." (relative as outbox)
    timeout_s = 30                       # optional: one request's timeout
    attempts = 5                         # optional: failures in a row, without progress,
                                         # before a session gives up on the link
    backoff_s = 1.0                      # optional: first wait between attempts (doubled)
    chunk_kb = 1024                      # optional: bytes of one PATCH
    session_s = 900                      # optional: a session's uploads end by then
    [camera]
    source = "camera:picamera2"          # any rtcorr source (rtcorr.io.sources)
    shots = 2
    [health]
    battery_voltage = "file:/sys/..."    # or "command:...", or absent: "not available"
    battery_scale = 1.0                  # optional: volts per unit read (1e-6 for µV)

Every mistake is a `StationConfigError` (an `~rtcorr.core.errors.InvalidInputError`) that
names the file, the key and what to write instead; an unknown key is a mistake too (a
typo must not silently fall back to a default).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtcorr.core.errors import InvalidInputError

__all__ = ["StationConfig", "StationConfigError", "load_config"]

_TABLES: dict[str, tuple[str, ...]] = {
    "station": ("name", "outbox"),
    "server": (
        "url",
        "token",
        "token_file",
        "timeout_s",
        "attempts",
        "backoff_s",
        "chunk_kb",
        "session_s",
    ),
    "camera": ("source", "shots"),
    "health": ("battery_voltage", "battery_scale"),
}


class StationConfigError(InvalidInputError):
    """``station.toml`` is missing, unreadable or wrong; the message says how to fix it."""


@dataclass(frozen=True)
class StationConfig:
    """A station's checked configuration.

    Parameters
    ----------
    path : Path
        The ``station.toml`` read.
    name : str
        The station's name (in file names and logs; the server knows it by its token).
    outbox : Path
        The folder of what waits to be uploaded.
    url : str
        The server's base URL, without a trailing slash.
    token : str
        The station's token.
    source : str or None
        The frame source of ``[camera]``; None when the table is absent (push only).
    shots : int
        Frames captured by a session.
    battery_voltage : str or None
        ``file:PATH`` or ``command:COMMAND``; None when not available.
    battery_scale : float
        Volts per unit read from `battery_voltage`.
    timeout_s, backoff_s, session_s : float
        One request's timeout, the first wait between attempts, a session's upload time.
    attempts : int
        Failures in a row without progress before a session stops trying.
    chunk_bytes : int
        Bytes of one PATCH.
    """

    path: Path
    name: str
    outbox: Path
    url: str
    token: str
    source: str | None = None
    shots: int = 1
    battery_voltage: str | None = None
    battery_scale: float = 1.0
    timeout_s: float = 30.0
    attempts: int = 5
    backoff_s: float = 1.0
    chunk_bytes: int = 1 << 20
    session_s: float = 900.0


def _fail(path: Path, message: str) -> StationConfigError:
    return StationConfigError(f"{path}: {message}")


def _get(
    path: Path,
    table: dict[str, Any],
    name: str,
    key: str,
    kind: type | tuple[type, ...],
    default: Any = None,
    *,
    required: bool = False,
) -> Any:
    if key not in table:
        if required:
            raise _fail(path, f"[{name}] {key} is missing")
        return default
    value = table[key]
    # bool is an int in Python: a `shots = true` is a mistake, not 1.
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise _fail(path, f"[{name}] {key} = {value!r} is not a {_names(kind)}")
    if not isinstance(value, kind):
        raise _fail(path, f"[{name}] {key} = {value!r} is not a {_names(kind)}")
    return value


def _names(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(
        {"str": "string", "int": "integer", "float": "number"}.get(k.__name__, k.__name__)
        for k in kinds
    )


def _positive(path: Path, name: str, key: str, value: float) -> float:
    if not value > 0:
        raise _fail(path, f"[{name}] {key} = {value!r} must be positive")
    return value


def load_config(path: str | Path) -> StationConfig:
    """Read and check ``station.toml``.

    Parameters
    ----------
    path : str or Path
        The configuration file.

    Returns
    -------
    StationConfig
        The checked configuration, paths made absolute.

    Raises
    ------
    StationConfigError
        The file is missing, not TOML, or a key is missing, unknown or of a wrong value.
    """
    path = Path(path)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise _fail(path, "no such file: write a station.toml (docs/station.md)") from None
    except (OSError, UnicodeDecodeError) as error:
        raise _fail(path, f"cannot be read ({error})") from None
    except tomllib.TOMLDecodeError as error:
        raise _fail(path, f"is not TOML ({error})") from None
    for name, table in document.items():
        if name not in _TABLES:
            raise _fail(
                path,
                f"unknown table [{name}]: the tables are {', '.join(f'[{t}]' for t in _TABLES)}",
            )
        if not isinstance(table, dict):
            raise _fail(path, f"{name} must be a table [{name}]")
        for key in table:
            if key not in _TABLES[name]:
                raise _fail(
                    path, f"unknown key [{name}] {key}: the keys are {', '.join(_TABLES[name])}"
                )
    for name in ("station", "server"):
        if name not in document:
            raise _fail(path, f"the table [{name}] is missing")
    base = path.resolve().parent
    station, server = document["station"], document["server"]
    camera, health = document.get("camera", {}), document.get("health", {})

    name = _get(path, station, "station", "name", str, required=True).strip()
    if not name or any(c in name for c in "/\\\0") or len(name) > 64:
        raise _fail(path, f"[station] name = {name!r}: 1 to 64 characters, no slash")
    outbox = base / Path(_get(path, station, "station", "outbox", str, required=True))

    url = _get(path, server, "server", "url", str, required=True).strip().rstrip("/")
    if not url.startswith(("http://", "https://")) or len(url) < 10:
        raise _fail(path, f"[server] url = {url!r} is not an http:// or https:// URL")
    if ("token" in server) == ("token_file" in server):
        raise _fail(path, "[server] needs token or token_file, one of them")
    if "token" in server:
        token = _get(path, server, "server", "token", str).strip()
    else:
        token_file = base / Path(_get(path, server, "server", "token_file", str))
        try:
            token = token_file.read_text(encoding="utf-8").strip()
        except OSError as error:
            raise _fail(path, f"[server] token_file cannot be read ({error})") from None
    if not token or any(c.isspace() for c in token):
        raise _fail(
            path,
            "[server] the token is empty or has spaces: paste the token "
            "`rtcorr server add-station` printed",
        )

    number = (int, float)
    timeout_s = _positive(
        path, "server", "timeout_s", _get(path, server, "server", "timeout_s", number, 30.0)
    )
    backoff_s = _get(path, server, "server", "backoff_s", number, 1.0)
    if backoff_s < 0:
        raise _fail(path, f"[server] backoff_s = {backoff_s!r} must be 0 or more")
    session_s = _positive(
        path, "server", "session_s", _get(path, server, "server", "session_s", number, 900.0)
    )
    attempts = int(
        _positive(path, "server", "attempts", _get(path, server, "server", "attempts", int, 5))
    )
    chunk_kb = _positive(
        path, "server", "chunk_kb", _get(path, server, "server", "chunk_kb", int, 1024)
    )

    source = _get(path, camera, "camera", "source", str)
    if source is not None and not source.strip():
        raise _fail(path, "[camera] source is empty: name an rtcorr source")
    shots = int(_positive(path, "camera", "shots", _get(path, camera, "camera", "shots", int, 1)))

    battery = _get(path, health, "health", "battery_voltage", str)
    if battery is not None and not (
        battery.startswith(("file:", "command:")) and battery.split(":", 1)[1].strip()
    ):
        raise _fail(
            path,
            f'[health] battery_voltage = {battery!r}: write "file:PATH" or '
            '"command:COMMAND", or leave it out',
        )
    scale = _positive(
        path, "health", "battery_scale", _get(path, health, "health", "battery_scale", number, 1.0)
    )
    return StationConfig(
        path=path,
        name=name,
        outbox=outbox,
        url=url,
        token=token,
        source=source,
        shots=shots,
        battery_voltage=battery,
        battery_scale=float(scale),
        timeout_s=float(timeout_s),
        attempts=attempts,
        backoff_s=float(backoff_s),
        chunk_bytes=int(chunk_kb) * 1024,
        session_s=float(session_s),
    )
