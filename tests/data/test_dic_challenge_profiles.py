"""Real images: v along y in DIC Challenge 2.0 sample 15, against ``command.csv``.

The full-field check of the v field, made with the tracker directly (the field engine
uses the same registrations): N = 32, a grid every 8 px along y at 19 columns, one
tracker per image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("tifffile", reason="install the test extra: pip install -e .[test]")
pytest.importorskip("matplotlib", reason="install the plot extra: pip install -e .[plot]")

from rtcorr.app.dic_challenge import IMAGES, ProfileResult, challenge_profiles

N = 32


@pytest.fixture(scope="module")
def profiles(dic_challenge: Path, tmp_path_factory: pytest.TempPathFactory) -> list[ProfileResult]:
    plots = tmp_path_factory.mktemp("profiles")
    return challenge_profiles(dic_challenge, subset=N, step=8, plots_dir=plots)


@pytest.mark.data
def test_every_image_is_measured_with_few_points_lost(profiles: list[ProfileResult]) -> None:
    assert [p.image for p in profiles] == list(IMAGES)
    for profile in profiles:
        assert profile.v.shape == (profile.y.size, profile.columns.size)
        assert profile.lost <= 0.01 * profile.v.size, profile.summary()
        assert profile.flat.sum() >= 15, profile.summary()


@pytest.mark.data
@pytest.mark.parametrize("index", range(len(IMAGES)))
def test_flat_regions_match_the_command(profiles: list[ProfileResult], index: int) -> None:
    profile = profiles[index]
    assert profile.flat_max_error <= 0.02, profile.summary()
    assert profile.flat_mean_abs_error <= 0.005, profile.summary()
    assert abs(profile.flat_mean_error) <= 0.005, profile.summary()
    assert profile.flat_max_u <= 0.1, profile.summary()


@pytest.mark.data
@pytest.mark.parametrize("index", range(len(IMAGES)))
def test_the_step_is_resolved(profiles: list[ProfileResult], index: int) -> None:
    profile = profiles[index]
    assert np.isfinite(profile.step_rms_error), profile.summary()
    assert np.isfinite(profile.step_computed_y), profile.summary()
    assert abs(profile.step_offset) <= N / 2, profile.summary()


@pytest.mark.data
def test_the_profile_plots_are_written(profiles: list[ProfileResult]) -> None:
    for profile in profiles:
        assert profile.plot is not None
        assert profile.plot.name == f"profile_{profile.image}.png"
        assert profile.plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert profile.plot.stat().st_size > 10_000
