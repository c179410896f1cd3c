"""Basler cameras through pypylon: ``camera:pylon[:serial]``, `PylonCamera`.

``camera:pylon`` opens the first camera pylon finds (USB3 Vision, GigE Vision, CoaXPress,
or the pylon camera emulator when ``PYLON_CAMEMU`` is set); ``camera:pylon:<serial>`` the
one with that serial number, the number printed on the camera and listed by
``rtcorr cameras``.

Settings (exposure, gain, frame rate, region of interest, binning, pixel format) are
applied when the camera is opened, read back and recorded in the source's metadata
(``settings``); automatic exposure and gain are switched off unless asked for.

*Times.* The camera's own time stamp when it gives one (``GrabResult.GetTimeStamp``:
nanoseconds on USB3 Vision cameras, ticks of ``GevTimestampTickFrequency`` on GigE
ones), else the host's monotonic clock at the moment the frame was taken from the driver;
each frame's ``metadata["clock"]`` says which.

*Pixel formats.* Mono8 comes as uint8; Mono10, Mono12, Mono16 and the packed Mono10p,
Mono12p and Mono12Packed as uint16 holding the sensor's values (0 to 4095 for 12 bits).

Frames are grabbed in a thread of their own (`~rtcorr.io.sources._grabber`): a small
bounded queue, dropped frames counted, a lost camera reconnected by its serial number.
pypylon is the ``pylon`` extra: ``pip install 'rtcorr[pylon]'``.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from rtcorr.core.errors import InvalidInputError
from rtcorr.io.sources._base import describe_exception, fspath
from rtcorr.io.sources._features import (
    CameraSettingError,
    Features,
    apply_settings,
    read_settings,
    requested_settings,
    temperature,
)
from rtcorr.io.sources._grabber import (
    CameraSource,
    DeviceLost,
    Grabbed,
    pixel_dtype,
    unpack_mono,
)
from rtcorr.io.sources.errors import MissingDependencyError, SourceOpenError

__all__ = ["PylonCamera", "list_pylon_cameras"]

_PREFIX = "camera:pylon"
EXTRA = "pip install 'rtcorr[pylon]'"
_PACKED = ("Mono10p", "Mono12p", "Mono12Packed")


def _pylon() -> tuple[Any, Any]:
    try:
        with warnings.catch_warnings():
            # SWIG's modules warn while they load; under -W error that exception escapes
            # the extension's initialisation and crashes the interpreter.
            warnings.filterwarnings(
                "ignore", r"builtin type [Ss]wig\w* has no __module__", DeprecationWarning
            )
            from pypylon import genicam, pylon
    except ImportError as exc:
        raise MissingDependencyError(
            f"Basler cameras (camera:pylon) need the 'pypylon' package, which could not be "
            f"imported ({exc}); install the pylon extra: {EXTRA}"
        ) from exc
    return pylon, genicam


class PylonFeatures(Features):
    """`Features` over a pypylon node map."""

    def __init__(self, node_map: Any, genicam: Any, where: str) -> None:
        super().__init__(where)
        self._map = node_map
        self._genicam = genicam

    def _node(self, name: str) -> Any:
        try:
            return self._map.GetNode(name)
        except Exception:  # pypylon raises for some unknown names, returns None for others
            return None

    def has(self, name: str) -> bool:
        """Whether the feature exists and is readable."""
        node = self._node(name)
        return node is not None and bool(self._genicam.IsReadable(node))

    def writable(self, name: str) -> bool:
        """Whether the feature is writable now."""
        node = self._node(name)
        return node is not None and bool(self._genicam.IsWritable(node))

    def get(self, name: str) -> Any:
        """Return the feature's value (an enumeration's symbol)."""
        node = self._node(name)
        if node is None:
            raise KeyError(name)
        return node.GetValue()

    def set(self, name: str, value: Any) -> None:
        """Write the feature."""
        node = self._node(name)
        if node is None:
            raise KeyError(name)
        node.SetValue(value)

    def limits(self, name: str) -> tuple[float, float] | None:
        """Return ``(min, max)`` of a numeric feature."""
        node = self._node(name)
        if node is None or not hasattr(node, "GetMin") or hasattr(node, "GetSymbolics"):
            return None
        try:
            return float(node.GetMin()), float(node.GetMax())
        except Exception:  # a numeric node without limits
            return None

    def symbols(self, name: str) -> tuple[str, ...] | None:
        """Return the symbols an enumeration accepts now."""
        node = self._node(name)
        if node is None or not hasattr(node, "GetSymbolics"):
            return None
        return tuple(str(s) for s in node.GetSymbolics())


def _serial_of(source: str) -> str | None:
    rest = source[len(_PREFIX) :]
    return rest[1:].strip() or None if rest else None


class PylonCamera(CameraSource):
    """A Basler camera (or the pylon emulator) as a live stream.

    Parameters
    ----------
    source : str
        ``camera:pylon`` (the first camera) or ``camera:pylon:<serial>``.
    exposure_us : float, optional
        Exposure time, µs (``ExposureTime``, or ``ExposureTimeAbs`` on older cameras).
    gain_db : float, optional
        Gain, dB (``Gain``).
    frame_rate : float, optional
        Frame rate, Hz (``AcquisitionFrameRate``, enabled).
    roi : sequence of 4 int, optional
        ``[x, y, width, height]`` on the sensor: a smaller region reads out faster.
    binning : int, optional
        Binning factor, both directions.
    pixel_format : str, optional
        ``"Mono8"``, ``"Mono12"``, ``"Mono16"``...
    auto_exposure, auto_gain, stabilisation : bool
        Automatic adjustments; all off unless True (thesis 5.1.1).
    features : mapping, optional
        Other GenICam features to set, by name, after the above (e.g. the emulator's
        ``{"TestImageSelector": "Off", "ImageFileMode": "On", "ImageFilename": folder}``).
    queue_size, reconnect_timeout, retry_interval, grab_timeout
        Of the grabbing thread; see `~rtcorr.io.sources._grabber.CameraSource`.

    Raises
    ------
    SourceOpenError
        If no camera (or none with that serial number) is found, or it cannot be opened.
    CameraSettingError
        If the camera refuses a setting; the message names it and the allowed range.
    MissingDependencyError
        If pypylon is missing: ``pip install 'rtcorr[pylon]'``.
    """

    format_name = "pylon"
    format_title = "Basler pylon camera"
    schemes = ("camera:pylon",)

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept ``camera:pylon`` with an optional ``:<serial>``."""
        lower = source.lower()
        if lower == _PREFIX or lower.startswith(_PREFIX + ":"):
            return None
        return "not a camera:pylon[:<serial>] URI"

    def __init__(
        self,
        source: str | os.PathLike[str] = "camera:pylon",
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
        features: Mapping[str, Any] | None = None,
        queue_size: int = 4,
        reconnect_timeout: float = 30.0,
        retry_interval: float = 1.0,
        grab_timeout: float = 1.0,
    ) -> None:
        text = fspath(source)
        reason = self.probe(text)
        if reason is not None:
            raise InvalidInputError(f"pylon: {text!r}: {reason}")
        self._pylon_module, self._genicam = _pylon()
        self._source = text
        self._serial = _serial_of(text)
        self._identity = f"pylon camera {self._serial or '(first found)'}"
        self._requested = requested_settings(
            exposure_us=exposure_us,
            gain_db=gain_db,
            frame_rate=frame_rate,
            roi=roi,
            binning=binning,
            pixel_format=pixel_format,
            auto_exposure=auto_exposure,
            auto_gain=auto_gain,
            stabilisation=stabilisation,
            features=features or {},
        )
        self._device_lock = threading.RLock()
        self._camera: Any = None
        self._features: PylonFeatures | None = None
        self._init_grabbing(
            queue_size=queue_size,
            reconnect_timeout=reconnect_timeout,
            retry_interval=retry_interval,
            grab_timeout=grab_timeout,
        )
        self._connect()
        assert self._features is not None
        settings = self._settings
        fmt = str(settings["pixel_format"] or "Mono8")
        self._pixel_format = fmt
        self._shape = (int(settings["roi"][3]), int(settings["roi"][2]))
        self._dtype, self._bit_depth = pixel_dtype(fmt)
        self._colour_order = "bgr" if fmt.startswith("BGR") else "rgb"
        self._frame_rate = settings["frame_rate"]
        self._extra = {
            "driver": "pypylon",
            "model": self._model,
            "serial": self._serial,
            "requested": self._requested,
            "settings": settings,
        }

    # -- device ----------------------------------------------------------------------

    def _connect(self) -> None:
        pylon = self._pylon_module
        with self._device_lock:
            factory = pylon.TlFactory.GetInstance()
            devices = list(factory.EnumerateDevices())
            if not devices:
                raise SourceOpenError(
                    f"pylon: no camera found for {self._source!r}; is it connected and "
                    "powered, and not opened by another program (pylon Viewer)? "
                    "(`rtcorr cameras` lists what each driver sees; PYLON_CAMEMU=1 starts "
                    "the pylon emulator)"
                )
            if self._serial is None:
                info = devices[0]
            else:
                matching = [d for d in devices if d.GetSerialNumber() == self._serial]
                if not matching:
                    seen = ", ".join(d.GetSerialNumber() for d in devices)
                    raise SourceOpenError(
                        f"pylon: no camera with serial number {self._serial!r}; pylon sees {seen}"
                    )
                info = matching[0]
            try:
                camera = pylon.InstantCamera(factory.CreateDevice(info))
                camera.Open()
            except Exception as exc:
                raise SourceOpenError(
                    f"pylon: camera {info.GetFriendlyName()} could not be opened "
                    f"({describe_exception(exc)}); is another program using it?"
                ) from None
            self._serial = str(info.GetSerialNumber())
            self._model = str(info.GetModelName())
            self._identity = f"pylon camera {self._model} ({self._serial})"
            features = PylonFeatures(camera.GetNodeMap(), self._genicam, self._identity)
            try:
                self._settings = apply_settings(features, self._requested)
            except CameraSettingError:
                camera.Close()
                camera.DestroyDevice()
                raise
            self._tick = self._tick_seconds(features)
            self._camera = camera
            self._features = features

    @staticmethod
    def _tick_seconds(features: Features) -> float:
        frequency = features.value(("GevTimestampTickFrequency",))
        return 1.0 / float(frequency) if frequency else 1e-9

    def _start(self) -> None:
        with self._device_lock:
            self._camera.StartGrabbing(self._pylon_module.GrabStrategy_OneByOne)

    def _grab_one(self) -> Grabbed | None:
        pylon = self._pylon_module
        camera = self._camera
        if camera is None or camera.IsCameraDeviceRemoved():
            raise DeviceLost("pylon reports the device removed")
        try:
            result = camera.RetrieveResult(
                int(self._grab_timeout * 1000), pylon.TimeoutHandling_Return
            )
        except Exception as exc:
            if camera.IsCameraDeviceRemoved() or not camera.IsGrabbing():
                raise DeviceLost(describe_exception(exc)) from exc
            raise
        if not result.IsValid():
            return None
        try:
            stamp = int(result.GetTimeStamp())
            meta: dict[str, Any] = {"camera_frame": int(result.GetImageNumber())}
            if not result.GrabSucceeded():
                return Grabbed(
                    None,
                    None,
                    meta,
                    f"the camera reported a failed grab: {result.GetErrorDescription()} "
                    f"(error {int(result.GetErrorCode()):#x})",
                )
            if self._pixel_format in _PACKED:
                raw = np.frombuffer(result.GetBuffer(), dtype=np.uint8)
                image = unpack_mono(
                    raw, int(result.GetWidth()), int(result.GetHeight()), self._pixel_format
                )
            else:
                image = result.GetArray()  # a copy: the buffer goes back to the driver
        finally:
            result.Release()
        return Grabbed(image, stamp * self._tick if stamp else None, meta)

    def _stop(self) -> None:
        with self._device_lock:
            if self._camera is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    self._camera.StopGrabbing()

    def _disconnect(self) -> None:
        with self._device_lock:
            camera, self._camera, self._features = self._camera, None, None
            if camera is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    camera.Close()
                    camera.DestroyDevice()

    # -- live state ------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """Return what the camera reports now; see `FrameSource.status`."""
        state: dict[str, Any] = {
            "driver": "pylon",
            "model": self._model,
            "serial": self._serial,
            **self._grab_state(),
        }
        with self._device_lock:
            features = self._features
            if features is not None and not self._closed:
                try:
                    read = read_settings(features)
                    state["temperature_c"] = temperature(features)
                except Exception:  # the device went away between the check and the read
                    read = self._settings
            else:
                read = self._settings
        for key in ("exposure_us", "gain_db", "frame_rate", "pixel_format"):
            state[key] = read.get(key)
        return state


def list_pylon_cameras() -> list[dict[str, Any]]:
    """Describe every camera pylon sees: model, serial, sensor size, pixel format, temperature.

    Returns
    -------
    list of dict
        One per camera, with ``driver``, ``uri``, ``model``, ``serial``, ``vendor``,
        ``interface``, ``sensor`` (``[width, height]``), ``pixel_format``,
        ``temperature_c`` and ``error`` (why the camera could not be opened, else None).

    Raises
    ------
    MissingDependencyError
        If pypylon is missing.
    """
    pylon, genicam = _pylon()
    factory = pylon.TlFactory.GetInstance()
    found = []
    for info in factory.EnumerateDevices():
        serial = str(info.GetSerialNumber())
        entry: dict[str, Any] = {
            "driver": "pylon",
            "uri": f"{_PREFIX}:{serial}",
            "model": str(info.GetModelName()),
            "serial": serial,
            "vendor": str(info.GetVendorName()),
            "interface": str(info.GetDeviceClass()),
            "sensor": None,
            "pixel_format": None,
            "temperature_c": None,
            "error": None,
        }
        try:
            camera = pylon.InstantCamera(factory.CreateDevice(info))
            camera.Open()
            try:
                features = PylonFeatures(camera.GetNodeMap(), genicam, serial)
                read = read_settings(features)
                entry.update(
                    sensor=read["sensor"],
                    pixel_format=read["pixel_format"],
                    temperature_c=temperature(features),
                )
            finally:
                camera.Close()
                camera.DestroyDevice()
        except Exception as exc:  # in use by another program: still listed
            entry["error"] = f"could not be opened: {describe_exception(exc)}"
        found.append(entry)
    return found
