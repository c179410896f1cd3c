"""Real images: DIC Challenge 2.0 sample 15 (iDICs), against the commanded displacement."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from rtcorr import Point, Tracker

tifffile = pytest.importorskip("tifffile", reason="install the test extra: pip install -e .[test]")

IMAGES = ["K50", "K100", "K150", "K200", "K250", "K300", "K350", "K400"]
N = 64


def _command(folder: Path) -> np.ndarray:
    with (folder / "command.csv").open() as handle:
        return np.array([[float(value) for value in row] for row in csv.reader(handle)])


def _flat_points(v: np.ndarray) -> tuple[list[Point], np.ndarray]:
    """Subsets whose rows all have the same commanded v (±1e-4 px), in both plateaus."""
    margin = N // 2 + 12
    flat = [
        y
        for y in range(margin, v.size - margin, 8)
        if np.ptp(v[y - margin : y + margin]) < 1e-4
        and (abs(v[y] + 9.571) < 0.01 or abs(v[y]) < 0.01)
    ]
    rows = flat[:: max(1, len(flat) // 6)]
    points = [
        Point(f"p{k}", float(x), float(y))
        for k, (y, x) in enumerate((y, x) for y in rows for x in range(100, 1900, 150))
    ]
    return points, np.array([float(v[int(p.y)]) for p in points])


@pytest.mark.data
@pytest.mark.parametrize("index", range(len(IMAGES)))
def test_flat_regions_match_the_commanded_displacement(dic_challenge: Path, index: int) -> None:
    reference = tifffile.imread(dic_challenge / "Reference.tif")
    current = tifffile.imread(dic_challenge / f"P200_{IMAGES[index]}_N2.tif")
    assert reference.shape == (1000, 2000)
    points, truth = _flat_points(_command(dic_challenge)[:, 1 + index])
    assert len(points) >= 12
    sample = Tracker(reference, points, subset=N, upsample=1000).update(current)
    errors = np.concatenate([sample.v - truth, sample.u])
    assert np.abs(errors).max() <= 0.02
    assert abs(np.mean(sample.v - truth)) <= 0.005
    assert abs(np.mean(sample.u)) <= 0.005
