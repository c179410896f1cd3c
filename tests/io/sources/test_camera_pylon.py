"""Basler cameras through the real pypylon driver and the pylon camera emulator.

The emulator (``PYLON_CAMEMU``) is part of pypylon and runs without hardware: these tests
go through the whole driver path (transport layer, node map, stream grabber). It replays
a folder of images (``ImageFileMode``), in name order, one file per grab, looping; the
end-to-end test feeds it the synthetic specimen and checks the motion `rtcorr measure`
recovers against the exact truth.
"""

from __future__ import annotations

import csv
import importlib
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

# The emulator's devices are created when pylon starts, i.e. at the first import of
# pypylon.pylon: set the variable at collection, before any test can import it.
os.environ.setdefault("PYLON_CAMEMU", "2")

from rtcorr.core.synthetic import Specimen, Translation
from rtcorr.io.sources import (
    CameraSettingError,
    MissingDependencyError,
    PylonCamera,
    SourceOpenError,
    open_source,
)
from rtcorr.io.sources._grabber import DISCONNECTED
from rtcorr.io.sources.camera_pylon import _pylon, list_pylon_cameras

FIRST, SECOND = "0815-0000", "0815-0001"


def _require(module: str, extra: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        message = f"{module} is not installed ({exc}): pip install 'rtcorr[{extra}]'"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def emulator() -> Any:
    """pypylon with at least two emulated cameras."""
    try:
        pylon, _genicam = _pylon()  # imported as the source does, its warnings filtered
    except MissingDependencyError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(str(exc))
        pytest.skip(str(exc))
    serials = [d.GetSerialNumber() for d in pylon.TlFactory.GetInstance().EnumerateDevices()]
    if FIRST not in serials or SECOND not in serials:
        pytest.fail(
            f"the pylon emulator shows {serials}, not {FIRST} and {SECOND}: was pypylon "
            "imported before PYLON_CAMEMU=2 was set?"
        )
    return pylon


def _write_frames(folder: Path, frames: list[np.ndarray]) -> Path:
    image = _require("PIL.Image", "io")
    folder.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        image.fromarray(frame).save(folder / f"frame_{k:06d}.png")
    return folder


def _replay(folder: Path) -> dict[str, str]:
    return {"TestImageSelector": "Off", "ImageFileMode": "On", "ImageFilename": str(folder)}


def test_discovery_lists_the_emulated_cameras(emulator: Any) -> None:
    cameras = {c["serial"]: c for c in list_pylon_cameras()}
    assert {FIRST, SECOND} <= set(cameras)
    first = cameras[FIRST]
    assert first["uri"] == f"camera:pylon:{FIRST}"
    assert first["model"] == "Emulation"
    assert first["vendor"] == "Basler"
    assert first["sensor"] == [4096, 4096]
    assert first["pixel_format"] == "Mono8"
    assert first["temperature_c"] is None  # the emulator has no DeviceTemperature
    assert first["error"] is None


def test_settings_are_applied_read_back_and_recorded(emulator: Any) -> None:
    with open_source(
        f"camera:pylon:{SECOND}",
        exposure_us=1500,
        gain_db=6.0,
        frame_rate=40,
        roi=[16, 8, 120, 90],
        binning=2,
        pixel_format="Mono12",
    ) as camera:
        assert isinstance(camera, PylonCamera)
        settings = camera.metadata["settings"]
        assert settings["exposure_us"] == pytest.approx(1500)
        assert settings["gain_db"] == pytest.approx(6.0, abs=0.1)
        assert settings["frame_rate"] == pytest.approx(40)
        assert settings["roi"] == [16, 8, 120, 90]
        assert settings["binning"] == [2, 2]
        assert settings["pixel_format"] == "Mono12"
        assert settings["auto_exposure"] is False
        assert settings["auto_gain"] is False
        assert settings["stabilisation"] is None  # no such feature on this camera
        assert camera.metadata["requested"]["exposure_us"] == 1500
        assert camera.shape == (90, 120)
        assert camera.dtype == np.uint16
        assert camera.bit_depth == 12
        assert camera.frame_rate == pytest.approx(40)
        status = camera.status()
        assert status["driver"] == "pylon"
        assert status["serial"] == SECOND
        assert status["exposure_us"] == pytest.approx(1500)
        assert status["connected"] is True
        assert status["temperature_c"] is None
        frame = next(iter(camera))
        assert frame.image.shape == (90, 120)
        assert frame.image.dtype == np.uint16
        assert int(frame.image.max()) <= 4095
        assert frame.metadata["clock"] == "host"  # the emulator has no time stamps


def test_auto_adjustments_are_off_unless_asked(emulator: Any) -> None:
    with PylonCamera(f"camera:pylon:{FIRST}", auto_exposure=True, auto_gain=True) as camera:
        assert camera.metadata["settings"]["auto_exposure"] is True
        assert camera.metadata["settings"]["auto_gain"] is True
    with PylonCamera(f"camera:pylon:{FIRST}") as camera:  # the emulator keeps its state
        assert camera.metadata["settings"]["auto_exposure"] is False
        assert camera.metadata["settings"]["auto_gain"] is False


def test_refused_settings_name_the_setting_and_range(emulator: Any) -> None:
    with pytest.raises(
        CameraSettingError, match=r"exposure_us = 1e\+09 µs is out of range .*allows 1 to 1e\+07"
    ):
        PylonCamera(f"camera:pylon:{FIRST}", exposure_us=1e9)
    with pytest.raises(CameraSettingError, match=r"pixel_format = 'Mono13' .*allows Mono8, Mono10"):
        PylonCamera(f"camera:pylon:{FIRST}", pixel_format="Mono13")
    with pytest.raises(CameraSettingError, match=r"roi width: Width = 5000 is out of range"):
        PylonCamera(f"camera:pylon:{FIRST}", roi=[0, 0, 5000, 100])
    with pytest.raises(CameraSettingError, match="has no feature 'Warp'"):
        PylonCamera(f"camera:pylon:{FIRST}", features={"Warp": 9})
    with pytest.raises(SourceOpenError, match=r"no camera with serial number '42'; pylon sees"):
        PylonCamera("camera:pylon:42")
    # a refused setting leaves the camera free for the next user
    with PylonCamera(f"camera:pylon:{FIRST}") as camera:
        assert camera.status()["connected"]


def test_replayed_images_come_out_in_order_and_loop(emulator: Any, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (48, 64), dtype=np.uint8) for _ in range(3)]
    folder = _write_frames(tmp_path / "frames", frames)
    with PylonCamera(
        f"camera:pylon:{FIRST}", roi=[0, 0, 64, 48], pixel_format="Mono8", features=_replay(folder)
    ) as camera:
        stream = iter(camera)
        got = [next(stream) for _ in range(7)]
    for k, frame in enumerate(got):
        np.testing.assert_array_equal(frame.image, frames[k % 3])
    assert [f.metadata["camera_frame"] for f in got] == list(range(1, 8))


def test_sixteen_bit_images_through_mono16_and_mono12(emulator: Any, tmp_path: Path) -> None:
    tifffile = _require("tifffile", "io")
    values = ((np.arange(48 * 64, dtype=np.uint32).reshape(48, 64) * 977) % 65536).astype(np.uint16)
    folder = tmp_path / "sixteen"
    folder.mkdir()
    tifffile.imwrite(folder / "frame.tif", values)
    for fmt, expected in (("Mono16", values), ("Mono12", values >> 4)):
        with PylonCamera(
            f"camera:pylon:{FIRST}", roi=[0, 0, 64, 48], pixel_format=fmt, features=_replay(folder)
        ) as camera:
            frame = next(iter(camera))
        assert frame.image.dtype == np.uint16
        np.testing.assert_array_equal(frame.image, expected)


def test_a_failed_buffer_is_a_bad_frame_not_an_exception(emulator: Any) -> None:
    with PylonCamera(f"camera:pylon:{FIRST}", roi=[0, 0, 64, 48]) as camera:
        stream = iter(camera)
        assert next(stream).ok
        nodes = camera._camera.GetNodeMap()  # the emulator's test features
        nodes.GetNode("ForceFailedBufferCount").SetValue(2)
        nodes.GetNode("ForceFailedBuffer").Execute()
        frames = [next(stream) for _ in range(12)]
    bad = [f for f in frames if not f.ok]
    assert bad
    assert "failed grab" in bad[0].error
    assert frames[-1].ok


def test_a_removed_camera_is_reconnected(emulator: Any, caplog: pytest.LogCaptureFixture) -> None:
    # FirePnPCallback makes pylon report the device removed, as an unplugged cable does;
    # the emulated device itself stays, so it can be found again by its serial number.
    with (
        caplog.at_level(logging.WARNING, logger="rtcorr.camera"),
        PylonCamera(
            f"camera:pylon:{SECOND}",
            roi=[0, 0, 64, 48],
            frame_rate=50,
            exposure_us=100,
            retry_interval=0.3,
        ) as camera,
    ):
        stream = iter(camera)
        before = [next(stream) for _ in range(3)]
        camera._camera.GetNodeMap().GetNode("FirePnPCallback").Execute()
        after = []
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            frame = next(stream)
            after.append(frame)
            if frame.ok and any(not f.ok for f in after):
                break
        status = camera.status()
    assert all(f.ok for f in before)
    gap = [f for f in after if not f.ok]
    assert gap
    assert all(f.error == DISCONNECTED for f in gap)
    assert after[-1].ok
    assert after[-1].image.shape == (48, 64)
    indices = [f.index for f in before + after]
    assert indices == sorted(indices)
    assert status["reconnects"] == 1
    assert status["connected"] is True
    assert status["disconnected_frames"] == len(gap)
    assert "disconnected" in caplog.text
    assert "reconnected after" in caplog.text


def test_a_slow_consumer_drops_frames_and_counts_them(emulator: Any) -> None:
    with PylonCamera(
        f"camera:pylon:{FIRST}", roi=[0, 0, 64, 48], exposure_us=100, frame_rate=100, queue_size=2
    ) as camera:
        stream = iter(camera)
        first = next(stream)
        time.sleep(0.5)
        later = [next(stream) for _ in range(3)]
        dropped = camera.dropped_frames
        assert camera.status()["dropped_frames"] == dropped
    assert dropped > 10  # about 50 frames came in the half second, two are kept
    assert later[0].index - first.index > dropped / 2


# -- the whole path: synthetic specimen → emulator → rtcorr measure → results ----------


def _truth(rows: int, cols: int, count: int, points: list[tuple[float, float]]) -> Any:
    specimen = Specimen(
        (rows, cols),
        motions=[Translation(velocity_u=30.0, velocity_v=-20.0)],
        noise=0.5,
        fps=100.0,
        seed=4,
    )
    frames = [specimen.frame(i) for i in range(count)]
    xs = np.array([p[0] for p in points])
    ys = np.array([p[1] for p in points])
    truth = []
    for i in range(count):
        u, v = specimen.displacement(xs, ys, i / 100.0)
        truth.append((np.asarray(u), np.asarray(v)))
    return frames, truth


def test_rtcorr_measure_camera_pylon_recovers_the_known_motion(
    emulator: Any, tmp_path: Path
) -> None:
    rows, cols, count = 200, 280, 12
    points = [(70.0, 100.0), (210.0, 100.0)]
    frames, truth = _truth(rows, cols, count, points)
    folder = _write_frames(tmp_path / "frames", frames)
    config = tmp_path / "camera.toml"
    config.write_text(
        f"""subset = 48
upsample = 100

[[points]]
name = "a"
x = {points[0][0]}
y = {points[0][1]}

[[points]]
name = "b"
x = {points[1][0]}
y = {points[1][1]}

[[extensometers]]
name = "ab"
a = "a"
b = "b"

[camera]
exposure_us = 200.0
frame_rate = 50.0
roi = [0, 0, {cols}, {rows}]
pixel_format = "Mono8"

[camera.features]
TestImageSelector = "Off"
ImageFileMode = "On"
ImageFilename = "{folder}"
""",
        encoding="utf-8",
    )
    out = tmp_path / "out"
    environment = {**os.environ, "PYLON_CAMEMU": "1"}
    # A process of its own, so that pylon starts there with exactly one emulated camera.
    command = [sys.executable, "-c", "from rtcorr.app.cli import main; main()"]
    arguments = ["measure", "camera:pylon", "-c", str(config), "-o", str(out)]
    done = subprocess.run(
        [*command, *arguments, "--frames", str(2 * count + 3), "--no-plot"],
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "dropped frames: 0" in done.stdout
    with open(out / "results.csv", encoding="utf-8") as file:
        table = list(csv.DictReader(file))
    assert len(table) == 2 * count + 3
    assert "temperature_c" not in table[0]  # the emulator reports no temperature
    errors = []
    for row in table:
        k = int(row["frame"]) % count  # the emulator loops over the files
        u, v = truth[k]
        for j, name in enumerate("ab"):
            # displacement from the first frame, which is file 0 (truth 0 there)
            errors.append(float(row[f"{name}_u"]) - (u[j] - truth[0][0][j]))
            errors.append(float(row[f"{name}_v"]) - (v[j] - truth[0][1][j]))
    assert max(abs(e) for e in errors) < 0.05
    # and the motion is really there: 0.3 px right and 0.2 px up per frame
    last = table[count - 1]
    assert float(last["a_u"]) == pytest.approx(0.3 * (count - 1), abs=0.05)
    assert float(last["a_v"]) == pytest.approx(-0.2 * (count - 1), abs=0.05)
    meta = json.loads((out / "meta.json").read_text(encoding="utf-8"))
    assert meta["status"] == "limit"
    assert meta["dropped_frames"] == 0
    assert meta["camera"]["driver"] == "pylon"
    assert meta["source"]["metadata"]["settings"]["frame_rate"] == pytest.approx(50)
    assert meta["config"]["camera"]["features"]["ImageFileMode"] == "On"
