"""``rtcorr cameras``: every camera each installed driver can see, as a table or JSON."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from rtcorr.io.sources.cameras import DriverCameras, list_cameras

__all__ = ["camera_lines", "run_cameras"]


def _size(value: Any) -> str:
    if not value or value[0] is None:
        return "?"
    return f"{value[0]} x {value[1]}"


def _temperature(value: Any) -> str:
    return "n/a" if value is None else f"{value:.1f} °C"


def camera_lines(found: Sequence[DriverCameras]) -> list[str]:
    """Return the lines ``rtcorr cameras`` prints.

    Parameters
    ----------
    found : sequence of DriverCameras
        What `~rtcorr.io.sources.cameras.list_cameras` returned.

    Returns
    -------
    list of str
        Per driver a heading, then one line per camera (URI, model, serial, sensor size,
        pixel format, temperature), or why the driver is missing or failed.

    Examples
    --------
    >>> camera_lines([DriverCameras("pylon", missing="install it")])
    ['pylon: not installed: install it']
    """
    lines = []
    for entry in found:
        if entry.missing:
            lines.append(f"{entry.driver}: not installed: {entry.missing}")
            continue
        if entry.error:
            lines.append(f"{entry.driver}: failed: {entry.error}")
            continue
        if not entry.cameras:
            lines.append(f"{entry.driver}: no camera found")
            continue
        lines.append(f"{entry.driver}: {len(entry.cameras)} camera(s)")
        for camera in entry.cameras:
            text = (
                f"  {camera['uri']}  {camera.get('vendor') or ''} {camera['model']}".rstrip()
                + f", serial {camera.get('serial') or '?'}"
                + f", sensor {_size(camera.get('sensor'))} px"
                + f", {camera.get('pixel_format') or '?'}"
                + f", temperature {_temperature(camera.get('temperature_c'))}"
            )
            if camera.get("error"):
                text += f" ({camera['error']})"
            lines.append(text)
    return lines


def run_cameras(
    *, drivers: Sequence[str] = (), cti: str | None = None, as_json: bool = False
) -> list[str]:
    """List the cameras; return the lines to print.

    Parameters
    ----------
    drivers : sequence of str, optional
        Drivers to ask (``pylon``, ``genicam``, ``picamera2``, ``opencv``); all by default.
    cti : str, optional
        GenTL producer for the GenICam driver.
    as_json : bool, optional
        One JSON document instead of the table.

    Returns
    -------
    list of str
        The output.
    """
    found = list_cameras(cti=cti, **({"drivers": tuple(drivers)} if drivers else {}))
    if as_json:
        document = [
            {"driver": e.driver, "cameras": e.cameras, "missing": e.missing, "error": e.error}
            for e in found
        ]
        return [json.dumps(document, indent=2, default=str)]
    return camera_lines(found)
