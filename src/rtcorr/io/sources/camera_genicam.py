"""Any GenICam camera through harvesters: ``camera:genicam[:<serial or index>]``, `GenICamCamera`.

Industrial cameras of every make (Basler, Ximea, FLIR, Allied Vision, ...) speak
GenICam over USB3 Vision or GigE Vision; harvesters reaches them through the GenTL
producer (a ``.cti`` file) that the camera's maker ships. Which producer, in this order:

1. the ``cti`` option (a path, or several);
2. the ``RTCORR_GENTL_CTI`` environment variable (paths separated by ``os.pathsep``);
3. every ``.cti`` in the folders of ``GENICAM_GENTL64_PATH`` (or ``GENICAM_GENTL32_PATH``
   on 32-bit Python), the variable the makers' installers set.

``camera:genicam`` opens the first camera found, ``camera:genicam:<serial>`` the one
with that serial number, and ``camera:genicam:<n>`` the n-th (from 0) when no camera has
serial number ``<n>``.

Settings are those of `~rtcorr.io.sources.camera_pylon.PylonCamera` (the same SFNC
features, `~rtcorr.io.sources._features`), applied, read back and recorded; automatic
exposure and gain off unless asked for. Times are the buffer's time stamp when the
producer gives one, else the host's. Mono8 comes as uint8; Mono10/12/14/16 and the
packed Mono10p, Mono12p and Mono12Packed as uint16; colour formats are converted to grey.

Frames are grabbed in a thread of their own (`~rtcorr.io.sources._grabber`). harvesters
and genicam are the ``genicam`` extra: ``pip install 'rtcorr[genicam]'``; the ``genicam``
wheel ships a simulated camera's producer, ``genicam/viky.cti``, which the tests use.
"""

from __future__ import annotations

import contextlib
import glob
import os
import struct
import threading
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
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

__all__ = [
    "GenICamCamera",
    "find_producers",
    "installed_producers",
    "list_genicam_cameras",
    "trusted_producer",
]

_PREFIX = "camera:genicam"
EXTRA = "pip install 'rtcorr[genicam]'"
CTI_VARIABLE = "RTCORR_GENTL_CTI"


def _harvesters() -> tuple[Any, Any, Any]:
    try:
        with warnings.catch_warnings():
            # SWIG's modules warn while they load; under -W error that exception escapes
            # the extension's initialisation and crashes the interpreter.
            warnings.filterwarnings(
                "ignore", r"builtin type [Ss]wig\w* has no __module__", DeprecationWarning
            )
            from genicam import genapi, gentl
            from harvesters.core import Harvester
    except ImportError as exc:
        raise MissingDependencyError(
            f"GenICam cameras (camera:genicam) need the 'harvesters' and 'genicam' packages, "
            f"which could not be imported ({exc}); install the genicam extra: {EXTRA}"
        ) from exc
    return Harvester, genapi, gentl


_NO_PRODUCER = (
    "no GenTL producer (.cti) given or found: pass cti=PATH (rtcorr cameras --cti PATH, "
    f"rtcorr measure --cti PATH), set {CTI_VARIABLE}=PATH, or "
    "GENICAM_GENTL64_PATH to the folder of your camera maker's producer (the genicam "
    "package ships a simulated camera's, genicam/viky.cti)"
)


def find_producers(cti: str | os.PathLike[str] | Sequence[str] | None = None) -> list[str]:
    """Return the GenTL producers (``.cti`` files) to use, from the option or the environment.

    Parameters
    ----------
    cti : path or sequence of paths, optional
        The producer(s); when None, ``RTCORR_GENTL_CTI``, then the ``.cti`` files in the
        folders of ``GENICAM_GENTL64_PATH`` (``GENICAM_GENTL32_PATH`` on 32-bit Python).

    Returns
    -------
    list of str
        Existing ``.cti`` files; empty when none is given or found.

    Raises
    ------
    InvalidInputError
        If a producer given explicitly (option or ``RTCORR_GENTL_CTI``) does not exist.
    """
    if cti is not None:
        given = [os.fspath(cti)] if isinstance(cti, str | os.PathLike) else list(cti)
        where = "cti"
    elif os.environ.get(CTI_VARIABLE):
        given = [p for p in os.environ[CTI_VARIABLE].split(os.pathsep) if p]
        where = CTI_VARIABLE
    else:
        variable = "GENICAM_GENTL64_PATH" if struct.calcsize("P") == 8 else "GENICAM_GENTL32_PATH"
        found: list[str] = []
        for folder in os.environ.get(variable, "").split(os.pathsep):
            if folder:
                found += sorted(glob.glob(os.path.join(folder, "*.cti")))
        return found
    for path in given:
        if not Path(path).is_file():
            raise InvalidInputError(
                f"genicam: the GenTL producer {path!r} (from {where}) is not a file; give the "
                "path of the .cti your camera's maker installs"
            )
    return [str(p) for p in given]


def installed_producers() -> list[str]:
    """Return the GenTL producers this machine's environment names: the allow-list.

    Those of ``RTCORR_GENTL_CTI`` (that exist) and the ``.cti`` files in the folders of
    ``GENICAM_GENTL64_PATH`` (``GENICAM_GENTL32_PATH`` on 32-bit Python), the variable
    the camera makers' installers set: what the user or the installer chose, never a
    config file's.

    Returns
    -------
    list of str
        Real paths (links resolved), in that order.
    """
    given = [p for p in os.environ.get(CTI_VARIABLE, "").split(os.pathsep) if p]
    variable = "GENICAM_GENTL64_PATH" if struct.calcsize("P") == 8 else "GENICAM_GENTL32_PATH"
    for folder in os.environ.get(variable, "").split(os.pathsep):
        if folder:
            given += sorted(glob.glob(os.path.join(folder, "*.cti")))
    found: list[str] = []
    for path in given:
        real = os.path.realpath(path)
        if Path(real).is_file() and real not in found:
            found.append(real)
    return found


def trusted_producer(cti: str | os.PathLike[str], where: str = "the config") -> str:
    """Return `cti` if it is an installed producer (`installed_producers`), else refuse it.

    A producer is a native library that is loaded, so its code runs: a config, which
    may come from a download, a colleague or the web app's page, may only name one that
    is installed. Another must be named by the user, on the command line (``--cti``).

    Parameters
    ----------
    cti : path
        The producer a config names.
    where : str
        Where it comes from, for the message.

    Returns
    -------
    str
        `cti`, unchanged.

    Raises
    ------
    InvalidInputError
        If it is not one of the installed producers.
    """
    path = os.fspath(cti)
    if os.path.realpath(path) in installed_producers():
        return path
    raise InvalidInputError(
        f"{where} names the GenTL producer {path!r}, which is not an installed one "
        f"({CTI_VARIABLE} or GENICAM_GENTL64_PATH): a producer is a library that runs when "
        "loaded, and a config may come from anyone; to load it, name it yourself: "
        f"--cti {path}"
    )


class HarvestersFeatures(Features):
    """`Features` over a harvesters (genicam.genapi) node map."""

    def __init__(self, node_map: Any, genapi: Any, where: str) -> None:
        super().__init__(where)
        self._map = node_map
        self._genapi = genapi

    def _node(self, name: str) -> Any:
        try:
            return self._map.get_node(name)
        except Exception:  # LogicalErrorException: "Node not existing"
            return None

    def has(self, name: str) -> bool:
        """Whether the feature exists and is readable."""
        node = self._node(name)
        return node is not None and bool(self._genapi.is_readable(node))

    def writable(self, name: str) -> bool:
        """Whether the feature is writable now."""
        node = self._node(name)
        return node is not None and bool(self._genapi.is_writable(node))

    def get(self, name: str) -> Any:
        """Return the feature's value (an enumeration's symbol)."""
        node = self._node(name)
        if node is None:
            raise KeyError(name)
        return node.value

    def set(self, name: str, value: Any) -> None:
        """Write the feature."""
        node = self._node(name)
        if node is None:
            raise KeyError(name)
        node.value = value

    def limits(self, name: str) -> tuple[float, float] | None:
        """Return ``(min, max)`` of a numeric feature."""
        node = self._node(name)
        if node is None or not isinstance(node, self._genapi.IInteger | self._genapi.IFloat):
            return None
        return float(node.min), float(node.max)

    def symbols(self, name: str) -> tuple[str, ...] | None:
        """Return the symbols an enumeration accepts now."""
        node = self._node(name)
        if node is None or not isinstance(node, self._genapi.IEnumeration):
            return None
        return tuple(str(s) for s in node.symbolics)


class GenICamCamera(CameraSource):
    """A GenICam camera, through harvesters and a GenTL producer, as a live stream.

    Parameters
    ----------
    source : str
        ``camera:genicam``, ``camera:genicam:<serial>`` or ``camera:genicam:<index>``.
    cti : path or sequence of paths, optional
        The GenTL producer(s); default from the environment (see the module's notes).
    exposure_us, gain_db, frame_rate, roi, binning, pixel_format, auto_exposure, \
auto_gain, stabilisation, features
        Camera settings, as for `~rtcorr.io.sources.camera_pylon.PylonCamera`.
    queue_size, reconnect_timeout, retry_interval, grab_timeout
        Of the grabbing thread; see `~rtcorr.io.sources._grabber.CameraSource`.

    Raises
    ------
    SourceOpenError
        If no producer is found, the producer sees no camera (or none with that serial
        number or index), or the camera cannot be opened.
    CameraSettingError
        If the camera lacks a feature or refuses a value.
    MissingDependencyError
        If harvesters or genicam is missing: ``pip install 'rtcorr[genicam]'``.
    """

    format_name = "genicam"
    format_title = "GenICam camera"
    schemes = ("camera:genicam",)

    @classmethod
    def probe(cls, source: str) -> str | None:
        """Accept ``camera:genicam`` with an optional ``:<serial or index>``."""
        lower = source.lower()
        if lower == _PREFIX or lower.startswith(_PREFIX + ":"):
            return None
        return "not a camera:genicam[:<serial or index>] URI"

    def __init__(
        self,
        source: str | os.PathLike[str] = "camera:genicam",
        *,
        cti: str | os.PathLike[str] | Sequence[str] | None = None,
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
            raise InvalidInputError(f"genicam: {text!r}: {reason}")
        self._harvester_class, self._genapi, self._gentl = _harvesters()
        self._producers = find_producers(cti)
        if not self._producers:
            raise SourceOpenError(f"genicam: {_NO_PRODUCER}")
        self._source = text
        rest = text[len(_PREFIX) :]
        self._target = rest[1:].strip() or None if rest else None
        self._serial: str | None = None
        self._identity = f"GenICam camera {self._target or '(first found)'}"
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
        self._harvester: Any = None
        self._acquirer: Any = None
        self._features: HarvestersFeatures | None = None
        self._init_grabbing(
            queue_size=queue_size,
            reconnect_timeout=reconnect_timeout,
            retry_interval=retry_interval,
            grab_timeout=grab_timeout,
        )
        try:
            self._connect()
        except BaseException:
            self._release_harvester()
            raise
        settings = self._settings
        fmt = str(settings["pixel_format"] or "Mono8")
        self._pixel_format = fmt
        self._shape = (int(settings["roi"][3]), int(settings["roi"][2]))
        self._dtype, self._bit_depth = pixel_dtype(fmt)
        self._colour_order = "bgr" if fmt.startswith("BGR") else "rgb"
        self._frame_rate = settings["frame_rate"]
        self._extra = {
            "driver": "harvesters",
            "producers": self._producers,
            "model": self._model,
            "vendor": self._vendor,
            "serial": self._serial,
            "requested": self._requested,
            "settings": settings,
        }

    # -- device ----------------------------------------------------------------------

    def _pick(self, devices: list[Any]) -> int:
        if not devices:
            raise SourceOpenError(
                f"genicam: the producer(s) {', '.join(self._producers)} see no camera; is it "
                "connected and powered, and not opened by another program?"
            )
        serial = self._serial or self._target
        if serial is None:
            return 0
        serials = [str(d.serial_number) for d in devices]
        if serial in serials:
            return serials.index(serial)
        if self._serial is None and serial.isdigit() and int(serial) < len(devices):
            return int(serial)
        raise SourceOpenError(
            f"genicam: no camera with serial number {serial!r} (or index, from 0); the "
            f"producers see {', '.join(serials)}"
        )

    def _connect(self) -> None:
        with self._device_lock:
            if self._harvester is None:
                harvester = self._harvester_class()
                for path in self._producers:
                    harvester.add_file(path)
                self._harvester = harvester
            self._harvester.update()
            devices = list(self._harvester.device_info_list)
            index = self._pick(devices)
            info = devices[index]
            try:
                acquirer = self._harvester.create(index)
            except Exception as exc:
                raise SourceOpenError(
                    f"genicam: camera {info.display_name} could not be opened "
                    f"({describe_exception(exc)}); is another program using it?"
                ) from None
            self._serial = str(info.serial_number)
            self._model = str(info.model)
            self._vendor = str(info.vendor)
            self._identity = f"GenICam camera {self._vendor} {self._model} ({self._serial})"
            features = HarvestersFeatures(
                acquirer.remote_device.node_map, self._genapi, self._identity
            )
            try:
                self._settings = apply_settings(features, self._requested)
            except CameraSettingError:
                acquirer.destroy()
                raise
            self._acquirer = acquirer
            self._features = features

    def _start(self) -> None:
        with self._device_lock:
            self._acquirer.start()

    def _grab_one(self) -> Grabbed | None:
        acquirer = self._acquirer
        if acquirer is None:
            raise DeviceLost("the camera is not open")
        try:
            buffer = acquirer.try_fetch(timeout=self._grab_timeout)
        except self._gentl.TimeoutException:
            return None
        except Exception as exc:
            # harvesters turns a lost device into GenTL errors of several kinds
            raise DeviceLost(describe_exception(exc)) from exc
        if buffer is None:
            return None
        try:
            meta: dict[str, Any] = {}
            with contextlib.suppress(Exception):  # a producer may not number its buffers
                meta["camera_frame"] = int(buffer.frame_id)
            try:
                stamp = int(buffer.timestamp_ns)
            except Exception:  # "timestamps not supported by the device"
                stamp = 0
            component = buffer.payload.components[0]
            width, height = int(component.width), int(component.height)
            fmt = str(component.data_format)
            data = np.asarray(component.data)
            if data.size == width * height:
                image = data.reshape(height, width).copy()
            elif fmt in ("RGB8", "BGR8", "RGBa8", "BGRa8") or data.size in (
                width * height * 3,
                width * height * 4,
            ):
                image = data.reshape(height, width, -1).copy()
            else:
                image = unpack_mono(data, width, height, fmt)
        finally:
            buffer.queue()
        return Grabbed(image, stamp * 1e-9 if stamp else None, meta)

    def _stop(self) -> None:
        with self._device_lock:
            if self._acquirer is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    self._acquirer.stop()

    def _disconnect(self) -> None:
        with self._device_lock:
            acquirer, self._acquirer, self._features = self._acquirer, None, None
            if acquirer is not None:
                with contextlib.suppress(Exception):  # the device may be gone already
                    acquirer.destroy()

    def _release_harvester(self) -> None:
        # The producer's devices stay claimed until the Harvester that loaded it resets.
        with self._device_lock:
            if self._harvester is not None:
                self._harvester.reset()
                self._harvester = None

    def _close(self) -> None:
        super()._close()
        self._release_harvester()

    # -- live state ------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """Return what the camera reports now; see `FrameSource.status`."""
        state: dict[str, Any] = {
            "driver": "genicam",
            "model": self._model,
            "serial": self._serial,
            **self._grab_state(),
        }
        with self._device_lock:
            features = self._features
            read = self._settings
            if features is not None and not self._closed:
                try:
                    read = read_settings(features)
                    state["temperature_c"] = temperature(features)
                except Exception:  # the device went away between the check and the read
                    read = self._settings
        for key in ("exposure_us", "gain_db", "frame_rate", "pixel_format"):
            state[key] = read.get(key)
        return state


def list_genicam_cameras(
    cti: str | os.PathLike[str] | Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Describe every camera the GenTL producers see.

    Parameters
    ----------
    cti : path or sequence of paths, optional
        The producers; default from the environment (see `find_producers`).

    Returns
    -------
    list of dict
        As `~rtcorr.io.sources.camera_pylon.list_pylon_cameras`, plus ``producer``.

    Raises
    ------
    MissingDependencyError
        If harvesters or genicam is missing.
    """
    harvester_class, genapi, _gentl = _harvesters()
    producers = find_producers(cti)
    if not producers:
        raise MissingDependencyError(_NO_PRODUCER)
    harvester = harvester_class()
    found = []
    try:
        for path in producers:
            harvester.add_file(path)
        harvester.update()
        for index, info in enumerate(harvester.device_info_list):
            serial = str(info.serial_number)
            entry: dict[str, Any] = {
                "driver": "genicam",
                "uri": f"{_PREFIX}:{serial}",
                "model": str(info.model),
                "serial": serial,
                "vendor": str(info.vendor),
                "interface": str(info.tl_type),
                "producer": ", ".join(producers),
                "sensor": None,
                "pixel_format": None,
                "temperature_c": None,
                "error": None,
            }
            try:
                acquirer = harvester.create(index)
                try:
                    features = HarvestersFeatures(acquirer.remote_device.node_map, genapi, serial)
                    read = read_settings(features)
                    entry.update(
                        sensor=read["sensor"] if read["sensor"][0] else read["roi"][2:],
                        pixel_format=read["pixel_format"],
                        temperature_c=temperature(features),
                    )
                finally:
                    acquirer.destroy()
            except Exception as exc:  # in use by another program: still listed
                entry["error"] = f"could not be opened: {describe_exception(exc)}"
            found.append(entry)
    finally:
        harvester.reset()
    return found
