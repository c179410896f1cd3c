"""The HDF5 field file: layout, appending, resume, refusal of other settings, CSV."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from rtcorr.core.field import grid_points
from rtcorr.io.fields import (
    FieldFormatError,
    FieldResults,
    FieldWriter,
    read_field,
    write_long_csv,
)

SETTINGS = {
    "subset": 16,
    "step": 8,
    "roi": None,
    "mask": "",
    "mode": "small",
    "strain_window": 5,
    "strain": "green-lagrange",
    "strain_definition": "E = 1/2 (F^T F - I)",
    "upsample": 100,
    "units": "px",
    "px_per_mm": None,
    "source": "synthetic test",
}


@pytest.fixture
def grid():
    mask = np.ones((48, 64), dtype=bool)
    mask[:20, :20] = False
    return grid_points((48, 64), subset=16, step=8, mask=mask)


def _row(grid, k):
    base = np.arange(grid.count, dtype=float) + 100 * k
    return [base, -base, np.full(grid.count, 0.9), base * 1e-3, -base * 1e-4, base * 1e-5]


def test_layout(tmp_path, grid):
    path = tmp_path / "field.h5"
    with FieldWriter(path, grid, attrs=SETTINGS, frames_hint=5) as writer:
        for k in range(3):
            writer.write(10 + k, 0.01 * k, *_row(grid, k))
        assert writer.completed_frames == 3
    ny, nx = grid.shape
    with h5py.File(path, "r") as file:
        for name in ("x", "y"):
            assert file[name].shape == (ny, nx)
            assert file[name].dtype == np.float64
        np.testing.assert_array_equal(file["x"][...], grid.x)
        np.testing.assert_array_equal(file["valid"][...], grid.valid)
        for name in ("u", "v", "quality", "exx", "eyy", "exy"):
            dataset = file[name]
            assert dataset.shape == (3, ny, nx)  # trimmed from the hint of 5
            assert dataset.dtype == np.float32
            assert dataset.chunks == (1, ny, nx)
            assert dataset.maxshape == (None, ny, nx)
        assert file["time"].shape == (3,)
        assert file["frame"].dtype == np.int64
        np.testing.assert_array_equal(file["frame"][...], [10, 11, 12])
        np.testing.assert_array_equal(file["done"][...], [1, 1, 1])
        attrs = dict(file.attrs)
    for key in ("subset", "step", "mode", "strain_window", "strain", "upsample", "units"):
        assert attrs[key] == SETTINGS[key]
    assert attrs["strain_definition"] == SETTINGS["strain_definition"]
    assert attrs["source"] == "synthetic test"
    assert attrs["rtcorr_version"]
    assert attrs["created"]
    assert json.loads(attrs["settings"])["subset"] == 16
    field = read_field(path)
    assert isinstance(field, FieldResults)
    assert len(field) == 3
    u = field.u[2][grid.valid]
    np.testing.assert_array_equal(u, _row(grid, 2)[0].astype(np.float32))
    assert np.isnan(field.u[:, ~grid.valid]).all()
    np.testing.assert_allclose(field.time, [0.0, 0.01, 0.02])


def test_append_and_resume_after_interruption(tmp_path, grid):
    path = tmp_path / "field.h5"
    writer = FieldWriter(path, grid, attrs=SETTINGS, frames_hint=10)
    for k in range(3):
        writer.write(k, k / 100, *_row(grid, k))
    # A crash mid-row: its data written, its done flag not.
    writer._sets[0][3] = np.ones(grid.shape, dtype=np.float32)
    writer._file.flush()
    writer._file.close()  # no trimming: as a killed process leaves it
    assert len(read_field(path)) == 3
    with FieldWriter(path, grid, attrs=SETTINGS) as resumed:
        assert resumed.completed_frames == 3
        resumed.write(3, 0.03, *_row(grid, 3))
        resumed.write(4, 0.04, *_row(grid, 4))
    field = read_field(path)
    assert len(field) == 5
    np.testing.assert_array_equal(field.frame, np.arange(5))
    np.testing.assert_array_equal(field.u[3][grid.valid], _row(grid, 3)[0].astype(np.float32))


def test_other_settings_are_refused(tmp_path, grid):
    path = tmp_path / "field.h5"
    with FieldWriter(path, grid, attrs=SETTINGS) as writer:
        writer.write(0, 0.0, *_row(grid, 0))
    other = {**SETTINGS, "subset": 32, "strain": "engineering"}
    with pytest.raises(FieldFormatError, match=r"other settings \(strain: .*subset: file 16"):
        FieldWriter(path, grid, attrs=other)
    other_grid = grid_points((48, 64), subset=16, step=4)
    with pytest.raises(FieldFormatError, match="another grid"):
        FieldWriter(path, other_grid, attrs=SETTINGS)
    # Run-time options do not block a resume.
    with FieldWriter(path, grid, attrs={**SETTINGS, "workers": 4}) as writer:
        assert writer.completed_frames == 1


def test_not_a_field_file(tmp_path, grid):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as file:
        file["data"] = np.zeros(3)
    with pytest.raises(FieldFormatError, match="not an rtcorr field file"):
        FieldWriter(path, grid, attrs=SETTINGS)


def test_long_csv(tmp_path, grid):
    path = tmp_path / "field.h5"
    with FieldWriter(path, grid, attrs=SETTINGS) as writer:
        for k in range(2):
            writer.write(k, k / 100, *_row(grid, k))
    target = write_long_csv(read_field(path), tmp_path / "field.csv")
    with target.open(newline="") as stream:
        rows = list(csv.reader(stream))
    assert rows[0] == ["frame", "time_s", "x", "y", "u", "v", "quality", "exx", "eyy", "exy"]
    assert len(rows) == 1 + 2 * grid.count
    first = grid.points()[0]
    line = rows[1 + grid.count]  # frame 1, first valid point
    assert int(line[0]) == 1
    assert float(line[1]) == 0.01
    assert (float(line[2]), float(line[3])) == (first.x, first.y)
    assert float(line[4]) == 100.0
    assert float(line[5]) == -100.0
    assert float(line[6]) == pytest.approx(0.9)
    assert float(line[7]) == pytest.approx(0.1)


def test_resume_after_the_writer_was_killed(tmp_path):
    # A killed SWMR writer leaves the file marked open for writing; resume recovers it.
    path = tmp_path / "field.h5"
    code = f"""
import os
import numpy as np
from rtcorr.core.field import grid_points
from rtcorr.io.fields import FieldWriter
grid = grid_points((48, 64), subset=16, step=8)
writer = FieldWriter({str(path)!r}, grid, attrs={{"subset": 16}}, frames_hint=10)
zero = np.zeros(grid.count)
for k in range(3):
    writer.write(k, k / 100, zero + k, zero, zero, zero, zero, zero)
os._exit(9)
"""
    done = subprocess.run([sys.executable, "-c", code], check=False)
    assert done.returncode == 9
    assert len(read_field(path)) == 3
    grid = grid_points((48, 64), subset=16, step=8)
    with FieldWriter(path, grid, attrs={"subset": 16}) as writer:
        assert writer.completed_frames == 3
        zero = np.zeros(grid.count)
        writer.write(3, 0.03, zero + 3, zero, zero, zero, zero, zero)
    field = read_field(path)
    np.testing.assert_array_equal(field.frame, [0, 1, 2, 3])
    np.testing.assert_array_equal(field.u[:, 0, 0], [0, 1, 2, 3])
