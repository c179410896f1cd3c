"""The ``[camera]`` table of the measurement config: parsing, validation, round trip."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtcorr.io.config import CameraSettings, ConfigError, MeasurementConfig, load_config, merge

BASE = """subset = 32

[[points]]
name = "p1"
x = 100.0
y = 80.0
"""


def _load(tmp_path: Path, camera: str) -> MeasurementConfig:
    path = tmp_path / "config.toml"
    path.write_text(BASE + "\n" + camera, encoding="utf-8")
    return load_config(path)


def test_camera_table_is_parsed_and_round_trips(tmp_path: Path) -> None:
    config = _load(
        tmp_path,
        """[camera]
exposure_us = 2000
gain_db = 3.5
frame_rate = 100
roi = [0, 16, 640, 480]
binning = 2
pixel_format = "Mono12"
reconnect_timeout = 10
cti = "/opt/producer.cti"

[camera.features]
ImageFileMode = "On"
"Odd Name" = 3
Flag = true
""",
    )
    camera = config.camera
    assert camera == CameraSettings(
        exposure_us=2000.0,
        gain_db=3.5,
        frame_rate=100.0,
        roi=(0, 16, 640, 480),
        binning=2,
        pixel_format="Mono12",
        reconnect_timeout=10.0,
        cti="/opt/producer.cti",
        features={"ImageFileMode": "On", "Odd Name": 3, "Flag": True},
    )
    assert camera.auto_exposure is False
    assert camera.auto_gain is False
    assert camera.stabilisation is False
    again = tmp_path / "again.toml"
    again.write_text(config.to_toml(), encoding="utf-8")
    assert load_config(again) == config
    assert config.as_dict()["camera"]["roi"] == [0, 16, 640, 480]
    options = camera.options()
    assert options["exposure_us"] == 2000.0
    assert "auto_exposure" not in options  # the sources' defaults are off already
    assert merge(config, subset=64).camera == camera


def test_automatic_adjustments_are_recorded_even_when_off(tmp_path: Path) -> None:
    config = _load(tmp_path, "[camera]\nauto_gain = true\n")
    assert config.camera is not None
    assert config.camera.as_dict() == {
        "auto_exposure": False,
        "auto_gain": True,
        "stabilisation": False,
    }
    assert config.camera.options() == {"auto_gain": True}
    assert MeasurementConfig().camera is None
    assert "camera" not in MeasurementConfig().as_dict()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("exposure = 2000", r"unknown key 'exposure'; did you mean 'exposure_us'"),
        ("exposure_us = -1", r"camera.exposure_us must be a number > 0, got -1"),
        ("frame_rate = 'fast'", r"camera.frame_rate must be a number > 0"),
        ("roi = [0, 0, 640]", r"camera.roi must be \[x, y, width, height\]"),
        ("roi = [0, 0, 0, 480]", r"width, height ≥ 1, got \(0, 0, 0, 480\)"),
        ("binning = 0", r"camera.binning must be an integer ≥ 1, got 0"),
        ("auto_exposure = 'no'", r"camera.auto_exposure must be true or false, got 'no'"),
        ("gain_db = 'x'", r"camera.gain_db must be a number \(dB\)"),
        ("features = 3", r"camera.features must be a table"),
    ],
)
def test_bad_entries_are_named(tmp_path: Path, table: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _load(tmp_path, "[camera]\n" + table + "\n")
