"""Every camera each installed driver can see: `list_cameras`.

What ``rtcorr cameras`` prints. Each driver (pylon, GenICam, Raspberry Pi, OpenCV) is asked
in turn; a driver that is not installed is reported with the extra that installs it, and
one that fails is reported with its error, so one broken driver never hides the others.
"""

from __future__ import annotations

import glob
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rtcorr.io.sources._base import describe_exception
from rtcorr.io.sources.camera_genicam import list_genicam_cameras
from rtcorr.io.sources.camera_picamera2 import list_picamera2_cameras
from rtcorr.io.sources.camera_pylon import list_pylon_cameras
from rtcorr.io.sources.errors import MissingDependencyError

__all__ = ["DriverCameras", "list_cameras"]


@dataclass
class DriverCameras:
    """What one driver sees.

    Attributes
    ----------
    driver : str
        ``"pylon"``, ``"genicam"``, ``"picamera2"`` or ``"opencv"``.
    cameras : list of dict
        One per camera: ``uri``, ``model``, ``serial``, ``sensor`` (``[width, height]``),
        ``pixel_format``, ``temperature_c`` (None where the camera does not say) ...
    missing : str or None
        Why the driver is not available (the message names the extra to install).
    error : str or None
        Why asking the driver failed.
    """

    driver: str
    cameras: list[dict[str, Any]] = field(default_factory=list)
    missing: str | None = None
    error: str | None = None


def list_opencv_cameras(*, indices: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """Describe the cameras OpenCV opens: by their ``/dev/video*`` number on Linux.

    Parameters
    ----------
    indices : sequence of int, optional
        The capture indices to try; default the ``/dev/videoN`` devices on Linux, 0 to 3
        elsewhere (OpenCV cannot enumerate cameras).

    Returns
    -------
    list of dict
        One per index that opened and delivered a frame.

    Raises
    ------
    MissingDependencyError
        If OpenCV is missing.
    """
    try:
        import cv2
    except ImportError as exc:
        raise MissingDependencyError(
            f"webcams (camera:opencv) need 'opencv-python-headless' ({exc}): "
            "pip install 'rtcorr[io]'"
        ) from exc
    if indices is None:
        if sys.platform.startswith("linux"):
            found = glob.glob("/dev/video[0-9]*")
            indices = sorted(int(path[len("/dev/video") :]) for path in found)
        else:
            indices = range(4)
    cameras = []
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        for index in indices:
            capture = cv2.VideoCapture(index)
            try:
                if not capture.isOpened():
                    continue
                ok, image = capture.read()
                if not ok or image is None:
                    continue
                cameras.append(
                    {
                        "driver": "opencv",
                        "uri": f"camera:opencv:{index}",
                        "model": capture.getBackendName(),
                        "serial": None,
                        "sensor": [int(image.shape[1]), int(image.shape[0])],
                        "pixel_format": "BGR8" if image.ndim == 3 else "Mono8",
                        "temperature_c": None,
                        "error": None,
                    }
                )
            finally:
                capture.release()
    finally:
        cv2.utils.logging.setLogLevel(level)
    return cameras


def list_cameras(
    *,
    drivers: Sequence[str] = ("pylon", "genicam", "picamera2", "opencv"),
    cti: str | os.PathLike[str] | Sequence[str] | None = None,
) -> list[DriverCameras]:
    """Ask every camera driver which cameras it sees.

    Parameters
    ----------
    drivers : sequence of str, optional
        The drivers to ask, in order; default all of them.
    cti : path or sequence of paths, optional
        GenTL producers for the GenICam driver (default: from the environment).

    Returns
    -------
    list of DriverCameras
        One per driver, with its cameras, or why it is missing or failed.

    Examples
    --------
    >>> [entry.driver for entry in list_cameras(drivers=())]
    []
    """
    askers: dict[str, Callable[[], list[dict[str, Any]]]] = {
        "pylon": list_pylon_cameras,
        "genicam": lambda: list_genicam_cameras(cti),
        "picamera2": list_picamera2_cameras,
        "opencv": list_opencv_cameras,
    }
    results = []
    for driver in drivers:
        if driver not in askers:
            raise ValueError(f"unknown camera driver {driver!r}; drivers are {list(askers)}")
        entry = DriverCameras(driver)
        try:
            entry.cameras = askers[driver]()
        except MissingDependencyError as exc:
            entry.missing = str(exc)
        except Exception as exc:  # one broken driver must not hide the others
            entry.error = describe_exception(exc)
        results.append(entry)
    return results
