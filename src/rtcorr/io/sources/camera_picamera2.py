"""Raspberry Pi cameras through picamera2: ``camera:picamera2[:index]``, `PiCamera`.

For outdoor stations built on a Raspberry Pi (thesis 5.2). ``camera:picamera2`` opens
camera 0, ``camera:picamera2:<n>`` camera n (``Picamera2.global_camera_info()``, listed by
``rtcorr cameras``). picamera2 exists only on a Pi, with its libcamera; it is imported
when a ``camera:picamera2`` source is opened, never before.

*Images.* The luminance (the Y plane of the ISP's YUV420 output): 8-bit grey, the only
``pixel_format`` accepted is ``"Mono8"``. ``roi`` crops the sensor (``ScalerCrop``) and
sets the output to the same size; ``binning`` chooses the sensor mode whose output is the
full sensor divided by the factor (a binned mode reads out faster).

*Settings.* ``exposure_us`` is libcamera's ``ExposureTime``, ``gain_db`` its
``AnalogueGain`` (a factor: 10^(dB/20)), ``frame_rate`` fixes ``FrameDurationLimits``.
Automatic exposure and gain (libcamera's ``AeEnable``, one control for both) and automatic
white balance are off unless asked for; libcamera has no image stabilisation, so asking
for it is an error. Each value is checked against ``camera_controls`` before it is set.

*Times and temperature.* ``SensorTimestamp`` of each request's metadata (ns) when given,
else the host's clock; ``SensorTemperature`` into the frame's metadata when the sensor
reports it.

Tested only against a fake of picamera2's objects
(``tests/io/sources/test_camera_picamera2.py``), never on a Pi: see ``docs/cameras.md``.
The extra is ``pip install 'rtcorr[pi]'``.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from rtcorr.core.errors import InvalidInputError
from rtcorr.io.sources._base import describe_exception, fspath
from rtcorr.io.sources._features import CameraSettingError, requested_settings
from rtcorr.io.sources._grabber import CameraSource, DeviceLost, Grabbed
from rtcorr.io.sources.errors import MissingDependencyError, SourceOpenError

__all__ = ["PiCamera", "list_picamera2_cameras"]

_PREFIX = "camera:picamera2"
EXTRA = "pip install 'rtcorr[pi]'"


def _picamera2() -> Any:
    try:
        module = importlib.import_module("picamera2")
    except ImportError as exc:
        raise MissingDependencyError(
            f"Raspberry Pi cameras (camera:picamera2) need the 'picamera2' package, which "
            f"could not be imported ({exc}); on a Raspberry Pi install it with "
            f"`sudo apt install python3-picamera2` or the pi extra: {EXTRA}"
        ) from exc
    return module.Picamera2


def _index_of(source: str) -> int:
    rest = source[len(_PREFIX) :]
    if not rest or not rest[1:].strip():
        return 0
    text = rest[1:].strip()
    if not text.isdigit():
        raise InvalidInputError(
            f"picamera2: {source!r}: the camera is given by its number (0, 1, ...), got {text!r}"
        )
    return int(text)


def _check(controls: dict[str, Any], name: str, value: float, setting: str, where: str) -> None:
    if name not in controls:
        raise CameraSettingError(f"{where} has no {name} control, so {setting} cannot be applied")
    low, high = controls[name][0], controls[name][1]
    if low is not None and high is not None and not float(low) <= value <= float(high):
        raise CameraSettingError(
            f"{setting} = {value:g} is out of range for {where}: {name} allows {float(low):g} "
            f"to {float(high):g}"
        )


class PiCamera(CameraSource):
    """A Raspberry Pi camera as a live stream of 8-bit grey frames.

    Parameters
    ----------
    source : str
        ``camera:picamera2`` or ``camera:picamera2:<n>``.
    exposure_us, gain_db, frame_rate, roi, binning, pixel_format, auto_exposure, \
auto_gain, stabilisation
        Camera settings (see the module's notes for their libcamera meaning).
    queue_size, reconnect_timeout, retry_interval, grab_timeout
        Of the grabbing thread; see `~rtcorr.io.sources._grabber.CameraSource`.

    Raises
    ------
    SourceOpenError
        If there is no camera with that number, or it cannot be opened.
    CameraSettingError
        If a setting is out of the camera's range or not available.
    MissingDependencyError
        Off a Raspberry Pi, or without picamera2.
    """

    format_name = "picamera2"
    format_title = "Raspberry Pi camera"
    schemes = ("camera:picamera2",)

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept ``camera:picamera2`` with an optional ``:<index>``."""
        lower = source.lower()
        if lower == _PREFIX or lower.startswith(_PREFIX + ":"):
            return None
        return "not a camera:picamera2[:<index>] URI"

    def __init__(
        self,
        source: str | os.PathLike[str] = "camera:picamera2",
        *,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        frame_rate: float | None = None,
        roi: Sequence[int] | None = None,
        binning: int | None = None,
        pixel_format: str | None = None,
        auto_exposure: bool = False,
        auto_gain: bool = False,
        stabilisation: bool = False,
        queue_size: int = 4,
        reconnect_timeout: float = 30.0,
        retry_interval: float = 1.0,
        grab_timeout: float = 1.0,
    ) -> None:
        text = fspath(source)
        reason = self.probe(text)
        if reason is not None:
            raise InvalidInputError(f"picamera2: {text!r}: {reason}")
        self._number = _index_of(text)
        if pixel_format not in (None, "Mono8"):
            raise CameraSettingError(
                f"pixel_format = {pixel_format!r}: a Raspberry Pi camera delivers the 8-bit "
                "luminance of its ISP here; allowed: Mono8"
            )
        if stabilisation:
            raise CameraSettingError(
                "stabilisation = true was asked, but libcamera has no image stabilisation"
            )
        self._class = _picamera2()
        self._source = text
        self._identity = f"Raspberry Pi camera {self._number}"
        self._requested = requested_settings(
            exposure_us=exposure_us,
            gain_db=gain_db,
            frame_rate=frame_rate,
            roi=roi,
            binning=binning,
            pixel_format="Mono8",
            auto_exposure=auto_exposure,
            auto_gain=auto_gain,
            stabilisation=False,
        )
        self._device_lock = threading.RLock()
        self._camera: Any = None
        self._last_temperature: float | None = None
        self._init_grabbing(
            queue_size=queue_size,
            reconnect_timeout=reconnect_timeout,
            retry_interval=retry_interval,
            grab_timeout=grab_timeout,
        )
        self._connect()
        width, height = self._size
        self._shape = (int(height), int(width))
        self._dtype = np.dtype(np.uint8)
        self._bit_depth = 8
        self._frame_rate = self._settings["frame_rate"]
        self._extra = {
            "driver": "picamera2",
            "model": self._model,
            "serial": str(self._number),
            "requested": self._requested,
            "settings": self._settings,
        }

    # -- device ----------------------------------------------------------------------

    def _connect(self) -> None:
        with self._device_lock:
            cameras = self._class.global_camera_info()
            if self._number >= len(cameras):
                raise SourceOpenError(
                    f"picamera2: no camera {self._number}; libcamera sees {len(cameras)} "
                    "camera(s) (is the ribbon cable seated, and the camera enabled?)"
                )
            try:
                camera = self._class(camera_num=self._number)
            except Exception as exc:
                raise SourceOpenError(
                    f"picamera2: camera {self._number} could not be opened "
                    f"({describe_exception(exc)}); is another program using it?"
                ) from None
            try:
                self._configure(camera, cameras[self._number])
            except BaseException:
                camera.close()
                raise
            self._camera = camera

    def _configure(self, camera: Any, info: dict[str, Any]) -> None:
        self._model = str(info.get("Model", "unknown"))
        where = f"Raspberry Pi camera {self._number} ({self._model})"
        self._identity = where
        requested = self._requested
        limits = dict(camera.camera_controls)
        sensor_w, sensor_h = (int(v) for v in camera.sensor_resolution)
        sensor: dict[str, Any] = {}
        binning = requested["binning"]
        if binning is not None:
            binning = int(binning)
            if binning < 1 or sensor_w % binning or sensor_h % binning:
                raise CameraSettingError(
                    f"binning = {binning} does not divide the sensor of {where} "
                    f"({sensor_w} x {sensor_h} px)"
                )
            sensor["output_size"] = (sensor_w // binning, sensor_h // binning)
        roi = requested["roi"]
        controls: dict[str, Any] = {
            "AeEnable": bool(requested["auto_exposure"] or requested["auto_gain"]),
            "AwbEnable": False,
        }
        if roi is not None:
            x, y, w, h = roi
            if x < 0 or y < 0 or w < 1 or h < 1 or x + w > sensor_w or y + h > sensor_h:
                raise CameraSettingError(
                    f"roi = {roi} is not within the sensor of {where} ({sensor_w} x {sensor_h} "
                    "px): x + width and y + height must not exceed it"
                )
            controls["ScalerCrop"] = (x, y, w, h)
            size = (w, h)
        elif "output_size" in sensor:
            size = sensor["output_size"]
        else:
            size = (sensor_w, sensor_h)
        if requested["exposure_us"] is not None:
            value = float(requested["exposure_us"])
            _check(limits, "ExposureTime", value, "exposure_us", where)
            controls["ExposureTime"] = round(value)
        if requested["gain_db"] is not None:
            factor = 10 ** (float(requested["gain_db"]) / 20)
            _check(limits, "AnalogueGain", factor, "gain_db (as a factor)", where)
            controls["AnalogueGain"] = factor
        if requested["frame_rate"] is not None:
            rate = float(requested["frame_rate"])
            duration = round(1e6 / rate)
            _check(limits, "FrameDurationLimits", duration, "frame_rate (as µs per frame)", where)
            controls["FrameDurationLimits"] = (duration, duration)
        options: dict[str, Any] = {"main": {"size": size, "format": "YUV420"}, "controls": controls}
        if sensor:
            options["sensor"] = sensor
        configuration = camera.create_video_configuration(**options)
        camera.configure(configuration)
        main = configuration["main"]
        self._size = tuple(int(v) for v in main["size"])
        applied = (
            camera.camera_config.get("controls", controls)
            if hasattr(camera, "camera_config")
            else controls
        )
        duration = applied.get("FrameDurationLimits")
        self._settings = {
            "exposure_us": applied.get("ExposureTime"),
            "gain_db": (
                20 * math.log10(applied["AnalogueGain"]) if applied.get("AnalogueGain") else None
            ),
            "frame_rate": 1e6 / duration[0] if duration else None,
            "roi": list(applied.get("ScalerCrop", (0, 0, *self._size))),
            "binning": [binning or 1, binning or 1],
            "pixel_format": "Mono8",
            "auto_exposure": bool(applied.get("AeEnable")),
            "auto_gain": bool(applied.get("AeEnable")),
            "stabilisation": None,
            "sensor": [sensor_w, sensor_h],
        }

    def _start(self) -> None:
        with self._device_lock:
            self._camera.start()

    def _grab_one(self) -> Grabbed | None:
        camera = self._camera
        if camera is None:
            raise DeviceLost("the camera is not open")
        try:
            request = camera.capture_request(wait=self._grab_timeout)
        except TimeoutError:
            return None
        except Exception as exc:
            raise DeviceLost(describe_exception(exc)) from exc
        try:
            planes = request.make_array("main")
            metadata = dict(request.get_metadata())
        finally:
            request.release()
        height = self._size[1]
        image = np.ascontiguousarray(planes[:height, : self._size[0]])
        meta: dict[str, Any] = {}
        for key, name in (
            ("ExposureTime", "exposure_us"),
            ("AnalogueGain", "analogue_gain"),
            ("SensorTemperature", "temperature_c"),
        ):
            if key in metadata:
                meta[name] = metadata[key]
        if "temperature_c" in meta:
            self._last_temperature = float(meta["temperature_c"])
        stamp = metadata.get("SensorTimestamp")
        return Grabbed(image, stamp * 1e-9 if stamp else None, meta)

    def _stop(self) -> None:
        with self._device_lock:
            if self._camera is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    self._camera.stop()

    def _disconnect(self) -> None:
        with self._device_lock:
            camera, self._camera = self._camera, None
            if camera is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    camera.close()

    def status(self) -> dict[str, Any]:
        """Return what the camera reports now; see `FrameSource.status`."""
        state: dict[str, Any] = {
            "driver": "picamera2",
            "model": self._model,
            "serial": str(self._number),
            **self._grab_state(),
            "temperature_c": self._last_temperature,
        }
        for key in ("exposure_us", "gain_db", "frame_rate", "pixel_format"):
            state[key] = self._settings.get(key)
        return state


def list_picamera2_cameras() -> list[dict[str, Any]]:
    """Describe every camera libcamera sees on this Raspberry Pi.

    Returns
    -------
    list of dict
        As `~rtcorr.io.sources.camera_pylon.list_pylon_cameras`.

    Raises
    ------
    MissingDependencyError
        Off a Raspberry Pi, or without picamera2.
    """
    picamera2 = _picamera2()
    found = []
    for number, info in enumerate(picamera2.global_camera_info()):
        entry: dict[str, Any] = {
            "driver": "picamera2",
            "uri": f"{_PREFIX}:{number}",
            "model": str(info.get("Model", "unknown")),
            "serial": str(info.get("Id", number)),
            "vendor": "Raspberry Pi",
            "interface": "CSI",
            "sensor": None,
            "pixel_format": "Mono8",
            "temperature_c": None,
            "error": None,
        }
        try:
            camera = picamera2(camera_num=number)
            try:
                entry["sensor"] = [int(v) for v in camera.sensor_resolution]
            finally:
                camera.close()
        except Exception as exc:  # in use by another program: still listed
            entry["error"] = f"could not be opened: {describe_exception(exc)}"
        found.append(entry)
    return found
