"""``rtcorr cameras`` and ``rtcorr measure`` with a camera's settings, through the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rtcorr.app.cameras import camera_lines
from rtcorr.io.sources.cameras import DriverCameras, list_cameras

pytest.importorskip("typer")

CLI = [sys.executable, "-c", "from rtcorr.app.cli import main; main()"]


def _run(*arguments: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, *arguments],
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_lines_say_what_each_driver_saw() -> None:
    found = [
        DriverCameras(
            "pylon",
            cameras=[
                {
                    "uri": "camera:pylon:123",
                    "vendor": "Basler",
                    "model": "a2A1920",
                    "serial": "123",
                    "sensor": [1920, 1200],
                    "pixel_format": "Mono12",
                    "temperature_c": 41.25,
                }
            ],
        ),
        DriverCameras("genicam"),
        DriverCameras("picamera2", missing="needs picamera2"),
        DriverCameras("opencv", error="RuntimeError: boom"),
    ]
    assert camera_lines(found) == [
        "pylon: 1 camera(s)",
        "  camera:pylon:123  Basler a2A1920, serial 123, sensor 1920 x 1200 px, Mono12, "
        "temperature 41.2 °C",
        "genicam: no camera found",
        "picamera2: not installed: needs picamera2",
        "opencv: failed: RuntimeError: boom",
    ]


def test_a_missing_driver_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", None)
    (entry,) = list_cameras(drivers=("picamera2",))
    assert entry.missing is not None
    assert "rtcorr[pi]" in entry.missing
    with pytest.raises(ValueError, match="unknown camera driver 'sony'"):
        list_cameras(drivers=("sony",))


def test_rtcorr_cameras_lists_the_pylon_emulator_and_viky() -> None:
    try:
        import genicam
    except ImportError as exc:
        message = f"genicam is not installed ({exc}): pip install 'rtcorr[genicam]'"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    cti = str(Path(genicam.__file__).parent / "viky.cti")
    done = _run("cameras", "--json", env={"PYLON_CAMEMU": "1", "RTCORR_GENTL_CTI": cti})
    assert done.returncode == 0, done.stderr
    found = {entry["driver"]: entry for entry in json.loads(done.stdout)}
    if found["pylon"]["missing"]:
        message = found["pylon"]["missing"]
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    assert [c["serial"] for c in found["pylon"]["cameras"]] == ["0815-0000"]
    assert [c["serial"] for c in found["genicam"]["cameras"]] == ["0", "1", "2"]
    assert "rtcorr[pi]" in found["picamera2"]["missing"]
    table = _run("cameras", "-d", "pylon", env={"PYLON_CAMEMU": "1"})
    assert "camera:pylon:0815-0000  Basler Emulation, serial 0815-0000" in table.stdout
    assert "sensor 4096 x 4096 px, Mono8, temperature n/a" in table.stdout


def test_measure_reports_a_refused_camera_setting(tmp_path: Path) -> None:
    config = tmp_path / "camera.toml"
    config.write_text(
        '[[points]]\nname = "p"\nx = 50.0\ny = 50.0\n\n[camera]\nexposure_us = 1e9\n',
        encoding="utf-8",
    )
    done = _run(
        "measure",
        "camera:pylon",
        "-c",
        str(config),
        "-o",
        str(tmp_path / "out"),
        env={"PYLON_CAMEMU": "1"},
    )
    if "pip install 'rtcorr[pylon]'" in done.stderr:
        if os.environ.get("CI") == "true":
            pytest.fail(done.stderr)
        pytest.skip(done.stderr)
    assert done.returncode == 2
    assert "exposure_us = 1e+09 µs is out of range" in done.stderr
    assert "ExposureTime allows 1 to 1e+07 µs" in done.stderr
    assert not (tmp_path / "out").exists()
