"""Camera settings over a GenICam node map, shared by the pylon and GenICam drivers.

Both pypylon and harvesters expose the camera's GenICam node map (the SFNC feature names:
``ExposureTime``, ``Gain``, ``AcquisitionFrameRate``, ``Width``...), through different
Python objects. `Features` is the little they have in common, and `apply_settings` sets
rtcorr's camera settings through it, in the order cameras need (binning before the region
of interest, the offsets cleared before the size grows), checks each value against the
range the camera states before writing it, and reads every value back.

Every automatic adjustment is switched off unless asked for (thesis 5.1.1: automatic
exposure, gain or stabilisation change the images under the subsets and ruin the
correlation). Older Basler GigE cameras name some features differently
(``ExposureTimeAbs``, ``GainAbs``, ``AcquisitionFrameRateAbs``); the first name the camera
has is used.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

from rtcorr.core.errors import InvalidInputError

__all__ = [
    "CameraSettingError",
    "Features",
    "apply_settings",
    "read_settings",
    "requested_settings",
]

EXPOSURE = ("ExposureTime", "ExposureTimeAbs")
GAIN = ("Gain", "GainAbs")
FRAME_RATE = ("AcquisitionFrameRate", "AcquisitionFrameRateAbs")
TEMPERATURE = ("DeviceTemperature", "TemperatureAbs", "SensorTemperature")
#: Automatic adjustments: the features that hold them, the value that switches each off
#: and the one that switches it on. The SFNC has no image stabilisation feature (industrial
#: cameras do not stabilise), so there is nothing to switch off, and asking for it is an
#: error.
AUTOMATIC: dict[str, tuple[tuple[str, ...], str, str]] = {
    "auto_exposure": (("ExposureAuto",), "Off", "Continuous"),
    "auto_gain": (("GainAuto",), "Off", "Continuous"),
    "stabilisation": ((), "Off", "On"),
}


class CameraSettingError(InvalidInputError):
    """A camera refuses a setting: the message names it and the range the camera allows."""


class Features(ABC):
    """The part of a GenICam node map that rtcorr uses.

    Parameters
    ----------
    where : str
        The camera, for messages (``"pylon camera Emulation (0815-0000)"``).
    """

    def __init__(self, where: str) -> None:
        self.where = where

    @abstractmethod
    def has(self, name: str) -> bool:
        """Whether the camera has the feature `name` and it can be read now."""

    @abstractmethod
    def writable(self, name: str) -> bool:
        """Whether the feature can be written now."""

    @abstractmethod
    def get(self, name: str) -> Any:
        """Return the feature's value: a number, a bool or an enumeration's symbol."""

    @abstractmethod
    def set(self, name: str, value: Any) -> None:
        """Write the feature."""

    @abstractmethod
    def limits(self, name: str) -> tuple[float, float] | None:
        """Return the ``(min, max)`` of a numeric feature, None for other kinds."""

    @abstractmethod
    def symbols(self, name: str) -> tuple[str, ...] | None:
        """Return the symbols an enumeration accepts now, None for other kinds."""

    def first(self, names: Sequence[str]) -> str | None:
        """Return the first of `names` that the camera has."""
        return next((name for name in names if self.has(name)), None)

    def value(self, names: Sequence[str]) -> Any:
        """Return the value of the first of `names` the camera has, None if it has none."""
        name = self.first(names)
        if name is None:
            return None
        try:
            return self.get(name)
        except Exception:  # a feature that exists but cannot be read now (locked, busy)
            return None


def _echo(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else repr(value)


def _set_number(
    features: Features, setting: str, names: Sequence[str], value: float, unit: str
) -> str:
    name = features.first(names)
    if name is None:
        raise CameraSettingError(
            f"{features.where} has no {' or '.join(names)} feature, so {setting} = "
            f"{_echo(value)} cannot be applied; remove it from the [camera] table"
        )
    limits = features.limits(name)
    if limits is not None:
        low, high = limits
        if not low <= value <= high:
            raise CameraSettingError(
                f"{setting} = {_echo(value)}{unit} is out of range for {features.where}: "
                f"{name} allows {low:g} to {high:g}{unit}"
            )
    if not features.writable(name):
        raise CameraSettingError(
            f"{features.where}: {name} is not writable now, so {setting} = {_echo(value)} "
            "cannot be applied (is an automatic mode or a user set locking it?)"
        )
    try:
        features.set(name, value)
    except Exception as exc:
        raise CameraSettingError(
            f"{features.where} refused {setting} = {_echo(value)}{unit} ({name}): {exc}"
        ) from None
    return name


def _set_symbol(features: Features, setting: str, name: str, value: str) -> None:
    allowed = features.symbols(name) or ()
    if allowed and value not in allowed:
        raise CameraSettingError(
            f"{setting} = {value!r} is not accepted by {features.where}: {name} allows "
            f"{', '.join(allowed)}"
        )
    try:
        features.set(name, value)
    except Exception as exc:
        raise CameraSettingError(
            f"{features.where} refused {setting} = {value!r} ({name}): {exc}"
        ) from None


def _set_integer(features: Features, setting: str, name: str, value: int) -> None:
    if not features.has(name):
        raise CameraSettingError(
            f"{features.where} has no {name} feature, so {setting} cannot be applied"
        )
    limits = features.limits(name)
    if limits is not None and not limits[0] <= value <= limits[1]:
        raise CameraSettingError(
            f"{setting}: {name} = {value} is out of range for {features.where}: allowed "
            f"{limits[0]:g} to {limits[1]:g}"
        )
    try:
        features.set(name, int(value))
    except Exception as exc:
        raise CameraSettingError(
            f"{features.where} refused {setting}: {name} = {value}: {exc}"
        ) from None


def requested_settings(
    *,
    exposure_us: float | None,
    gain_db: float | None,
    frame_rate: float | None,
    roi: Sequence[int] | None,
    binning: int | None,
    pixel_format: str | None,
    auto_exposure: bool,
    auto_gain: bool,
    stabilisation: bool,
    features: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Return the settings asked of a camera, as ``meta.json`` records them.

    The form every camera source keeps before applying them (`apply_settings`) and
    reading them back; ``features`` is left out when the driver has none.
    """
    requested: dict[str, Any] = {
        "exposure_us": exposure_us,
        "gain_db": gain_db,
        "frame_rate": frame_rate,
        "roi": None if roi is None else [int(v) for v in roi],
        "binning": binning,
        "pixel_format": pixel_format,
        "auto_exposure": bool(auto_exposure),
        "auto_gain": bool(auto_gain),
        "stabilisation": bool(stabilisation),
    }
    if features is not None:
        requested["features"] = dict(features)
    return requested


def apply_settings(features: Features, settings: Mapping[str, Any]) -> dict[str, Any]:
    """Apply camera settings and return them as the camera reports them afterwards.

    Parameters
    ----------
    features : Features
        The camera's node map.
    settings : mapping
        ``exposure_us``, ``gain_db``, ``frame_rate``, ``roi`` (``[x, y, width, height]``
        on the sensor, after binning), ``binning`` (the same factor both ways),
        ``pixel_format``, ``auto_exposure``, ``auto_gain``, ``stabilisation`` and
        ``features`` (other node names and values, set last, as given); None or absent
        leaves a value as the camera has it, except the automatic adjustments, which are
        switched off unless True.

    Returns
    -------
    dict
        What `read_settings` returns after the change.

    Raises
    ------
    CameraSettingError
        If the camera lacks a feature, or refuses a value; the message names the setting
        and the range or the symbols the camera allows.
    """
    for setting, (names, off, on) in AUTOMATIC.items():
        wanted = bool(settings.get(setting) or False)
        name = features.first(names)
        if name is None:
            if wanted:
                what = " or ".join(names) if names else "GenICam (SFNC)"
                raise CameraSettingError(
                    f"{setting} = true was asked, but {features.where} has no {what} feature"
                )
            continue
        if features.writable(name):
            _set_symbol(features, setting, name, on if wanted else off)
    if settings.get("pixel_format") is not None:
        _set_symbol(features, "pixel_format", "PixelFormat", str(settings["pixel_format"]))
    binning = settings.get("binning")
    if binning is not None:
        for axis in ("BinningHorizontal", "BinningVertical"):
            _set_integer(features, "binning", axis, int(binning))
    roi = settings.get("roi")
    if roi is not None:
        x, y, width, height = (int(v) for v in roi)
        for name in ("OffsetX", "OffsetY"):
            if features.has(name) and features.writable(name):
                features.set(name, 0)  # so that the new size is within the sensor
        _set_integer(features, "roi width", "Width", width)
        _set_integer(features, "roi height", "Height", height)
        for name, offset in (("OffsetX", x), ("OffsetY", y)):
            if offset or features.has(name):
                _set_integer(features, f"roi {name[-1].lower()}", name, offset)
    if settings.get("exposure_us") is not None:
        _set_number(features, "exposure_us", EXPOSURE, float(settings["exposure_us"]), " µs")
    if settings.get("gain_db") is not None:
        _set_number(features, "gain_db", GAIN, float(settings["gain_db"]), " dB")
    if settings.get("frame_rate") is not None:
        if features.has("AcquisitionFrameRateEnable"):
            features.set("AcquisitionFrameRateEnable", True)
        _set_number(features, "frame_rate", FRAME_RATE, float(settings["frame_rate"]), " Hz")
    for name, value in (settings.get("features") or {}).items():
        if not features.has(name):
            raise CameraSettingError(f"[camera.features]: {features.where} has no feature {name!r}")
        symbols = features.symbols(name)
        if symbols is not None:
            _set_symbol(features, f"features.{name}", name, str(value))
        else:
            try:
                features.set(name, value)
            except Exception as exc:
                raise CameraSettingError(
                    f"{features.where} refused features.{name} = {value!r}: {exc}"
                ) from None
    return read_settings(features)


def read_settings(features: Features) -> dict[str, Any]:
    """Read the camera's settings back, with rtcorr's names; None where it has none.

    Parameters
    ----------
    features : Features
        The camera's node map.

    Returns
    -------
    dict
        ``exposure_us``, ``gain_db``, ``frame_rate``, ``roi`` (``[x, y, width, height]``),
        ``binning`` (``[horizontal, vertical]``), ``pixel_format``, ``auto_exposure``,
        ``auto_gain``, ``stabilisation`` (True when on, False when off, None when the
        camera has no such feature), ``sensor`` (``[width, height]``).
    """

    def number(names: Sequence[str]) -> float | None:
        value = features.value(names)
        try:
            result = float(value)
        except (TypeError, ValueError):
            return None
        return result if math.isfinite(result) else None

    def integer(name: str) -> int | None:
        value = features.value((name,))
        return int(value) if value is not None else None

    read: dict[str, Any] = {
        "exposure_us": number(EXPOSURE),
        "gain_db": number(GAIN),
        "frame_rate": number(FRAME_RATE),
        "roi": [
            integer("OffsetX") or 0,
            integer("OffsetY") or 0,
            integer("Width"),
            integer("Height"),
        ],
        "binning": [integer("BinningHorizontal") or 1, integer("BinningVertical") or 1],
        "pixel_format": features.value(("PixelFormat",)),
    }
    for setting, (names, off, _on) in AUTOMATIC.items():
        state = features.value(names)
        read[setting] = None if state is None else str(state) != off
    sensor = [integer("SensorWidth"), integer("SensorHeight")]
    if sensor[0] is None:
        sensor = [integer("WidthMax"), integer("HeightMax")]
    read["sensor"] = sensor
    return read


def temperature(features: Features) -> float | None:
    """Return the chip temperature in °C if the camera reports one (the sensor's if it can)."""
    if features.has("DeviceTemperatureSelector"):
        symbols = features.symbols("DeviceTemperatureSelector") or ()
        if "Sensor" in symbols and features.writable("DeviceTemperatureSelector"):
            # if the selector refuses, the reading below still says what the camera has
            with contextlib.suppress(Exception):
                features.set("DeviceTemperatureSelector", "Sensor")
    value = features.value(TEMPERATURE)
    try:
        result = float(value)
    except (TypeError, ValueError):
        return None
    return result if math.isfinite(result) else None
