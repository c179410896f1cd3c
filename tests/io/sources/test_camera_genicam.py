"""GenICam cameras through the real harvesters and the simulated producer of ``genicam``.

The ``genicam`` wheel ships ``viky.cti``, a GenTL producer with three simulated cameras
(serial numbers 0, 1 and 2; 100-800 px a side; RGBa8 or Mono8; 1-200 frames/s; no
exposure, gain, offsets, time stamps or temperature): discovery, settings, acquisition
and pixel-format handling run through harvesters, the producer and the GenApi node map.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError
from rtcorr.io.sources import (
    CameraSettingError,
    GenICamCamera,
    MissingDependencyError,
    SourceOpenError,
    open_source,
)
from rtcorr.io.sources._base import to_grey
from rtcorr.io.sources.camera_genicam import (
    CTI_VARIABLE,
    _harvesters,
    find_producers,
    list_genicam_cameras,
)
from rtcorr.io.sources.cameras import list_cameras


@pytest.fixture(scope="module")
def viky() -> str:
    """The simulated GenTL producer's path."""
    try:
        _harvesters()
        import genicam
    except (MissingDependencyError, ImportError) as exc:
        message = f"{exc}: pip install 'rtcorr[genicam]'"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    path = Path(genicam.__file__).parent / "viky.cti"
    if not path.is_file():
        pytest.fail(f"the genicam package has no simulated producer at {path}")
    return str(path)


def test_discovery_through_the_producer(viky: str) -> None:
    cameras = list_genicam_cameras(viky)
    assert [c["serial"] for c in cameras] == ["0", "1", "2"]
    first = cameras[0]
    assert first["uri"] == "camera:genicam:0"
    assert first["model"] == "Viky"
    assert first["vendor"] == "Machine Vision Games Ltd."
    assert first["pixel_format"] in ("RGBa8", "Mono8")
    assert first["sensor"][0] >= 100
    assert first["temperature_c"] is None
    assert first["error"] is None


def test_producer_from_option_or_environment(
    viky: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv(CTI_VARIABLE, raising=False)
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(Path(viky).parent))
    assert viky in find_producers()
    monkeypatch.setenv(CTI_VARIABLE, viky)
    assert find_producers() == [viky]
    assert find_producers(viky) == [viky]
    with pytest.raises(
        InvalidInputError, match=r"producer '.*none.cti' \(from cti\) is not a file"
    ):
        find_producers(str(tmp_path / "none.cti"))
    monkeypatch.delenv(CTI_VARIABLE)
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(tmp_path))
    with pytest.raises(SourceOpenError, match=r"no GenTL producer \(.cti\) given or found"):
        GenICamCamera("camera:genicam")
    (listed,) = list_cameras(drivers=("genicam",))  # said, not "no camera found"
    assert listed.missing is not None
    assert "RTCORR_GENTL_CTI" in listed.missing
    monkeypatch.setenv(CTI_VARIABLE, viky)
    with GenICamCamera("camera:genicam") as camera:  # from the environment
        assert camera.metadata["producers"] == [viky]


def test_settings_acquisition_and_mono8(viky: str) -> None:
    with open_source(
        "camera:genicam:1", cti=viky, frame_rate=120, roi=[0, 0, 320, 240], pixel_format="Mono8"
    ) as camera:
        assert isinstance(camera, GenICamCamera)
        assert camera.metadata["serial"] == "1"
        settings = camera.metadata["settings"]
        assert settings["frame_rate"] == pytest.approx(120)
        assert settings["roi"] == [0, 0, 320, 240]
        assert settings["pixel_format"] == "Mono8"
        assert settings["exposure_us"] is None  # viky has no ExposureTime
        assert settings["auto_exposure"] is None  # nor ExposureAuto to switch off
        assert camera.shape == (240, 320)
        assert camera.dtype == np.uint8
        assert camera.bit_depth == 8
        stream = iter(camera)
        frames = [next(stream) for _ in range(5)]
        status = camera.status()
    assert all(f.ok for f in frames)
    assert all(f.image.shape == (240, 320) and f.image.dtype == np.uint8 for f in frames)
    assert [f.index for f in frames] == list(range(5))
    assert [f.metadata["camera_frame"] for f in frames] == [1, 2, 3, 4, 5]
    assert frames[0].metadata["clock"] == "host"  # the producer has no time stamps
    times = [f.time for f in frames]
    assert times == sorted(times)
    assert status["driver"] == "genicam"
    assert status["frame_rate"] == pytest.approx(120)
    assert status["temperature_c"] is None
    assert status["dropped_frames"] == 0


def test_colour_format_is_unpacked_and_converted_to_grey(viky: str) -> None:
    with GenICamCamera(
        "camera:genicam:2", cti=viky, roi=[0, 0, 200, 120], pixel_format="RGBa8"
    ) as camera:
        # one buffer through the driver's own steps, as the grabbing thread takes it
        camera._start()
        try:
            grabbed = None
            while grabbed is None:
                grabbed = camera._grab_one()
        finally:
            camera._stop()
        frame = camera._frame(grabbed)
    assert grabbed.image is not None
    assert grabbed.image.shape == (120, 200, 4)  # RGBa8, unpacked
    assert frame.image.shape == (120, 200)
    assert frame.image.dtype == np.uint8
    np.testing.assert_array_equal(frame.image, to_grey(grabbed.image))


def test_refused_settings_name_the_setting_and_range(viky: str) -> None:
    with pytest.raises(CameraSettingError, match="has no ExposureTime or ExposureTimeAbs"):
        GenICamCamera("camera:genicam", cti=viky, exposure_us=100)
    with pytest.raises(CameraSettingError, match=r"frame_rate = 1000 Hz .*allows 1 to 200 Hz"):
        GenICamCamera("camera:genicam", cti=viky, frame_rate=1000)
    with pytest.raises(CameraSettingError, match=r"pixel_format = 'Mono12' .*allows RGBa8, Mono8"):
        GenICamCamera("camera:genicam", cti=viky, pixel_format="Mono12")
    with pytest.raises(CameraSettingError, match=r"roi width: Width = 900 is out of range"):
        GenICamCamera("camera:genicam", cti=viky, roi=[0, 0, 900, 100])
    with pytest.raises(CameraSettingError, match="auto_gain = true was asked"):
        GenICamCamera("camera:genicam", cti=viky, auto_gain=True)
    with pytest.raises(SourceOpenError, match=r"no camera with serial number '7'.*see 0, 1, 2"):
        GenICamCamera("camera:genicam:7", cti=viky)
    # a refused setting releases the producer: the cameras are free again
    with GenICamCamera("camera:genicam:0", cti=viky) as camera:
        assert camera.status()["connected"]


def test_unknown_uris_are_declined() -> None:
    assert GenICamCamera.probe("camera:genicam") is None
    assert GenICamCamera.probe("camera:genicam:21345678") is None
    assert "not a camera:genicam" in (GenICamCamera.probe("camera:pylon") or "")
