"""Phantom .cine: the real file, time blocks, implausible stamps, refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.io.sources import Cine, SourceOpenError, open_source
from rtcorr.io.sources.cine import cine_times


def test_real_cine(phantom_cine: Path) -> None:
    with open_source(phantom_cine) as seq:
        assert isinstance(seq, Cine)
        assert len(seq) == 235
        assert seq.shape == (32, 256)
        assert seq.dtype == np.uint16
        assert seq.bit_depth == 10
        assert seq.frame_rate == 100.0
        frames = list(seq)
        meta = json.loads(json.dumps(seq.metadata, allow_nan=False))
    times = np.array([f.time for f in frames])
    assert times[0] == 0.0
    assert np.all(np.diff(times) > 0)  # increasing
    # Consecutive frames 10 ms apart, from the file's own time block...
    assert np.allclose(np.diff(times), 0.01, atol=1e-5)
    assert frames[100].metadata["time_source"] == "time block"
    # ...except its last entry, which is a year off and replaced from the frame rate.
    assert meta["implausible_time_stamps"] == [234]
    assert frames[234].metadata["time_source"] == "frame rate"
    assert all(f.ok and f.image.max() < 1024 for f in frames)  # 10 significant bits
    assert meta["real_bpp"] == 10
    assert meta["stored_bits"] == 16


def test_time_block_gives_the_times(tmp_path: Path, writers: Any) -> None:
    frames = writers.grey_frames(8, count=4)
    stamps = [0.0, 0.01, 0.025, 0.03]  # an uneven recording: the stamps, not the rate, rule
    path = writers.write_cine(tmp_path / "t.cine", frames, 100.0, stamps=stamps)
    with open_source(path) as seq:
        assert [f.time for f in seq] == pytest.approx(stamps, abs=1e-7)
        assert seq[0].metadata["exposure_s"] == pytest.approx(0.001)


def test_without_time_block_times_come_from_the_rate(tmp_path: Path, writers: Any) -> None:
    frames = writers.grey_frames(8, count=3)
    path = writers.write_cine(tmp_path / "n.cine", frames, 40.0, time_block=False)
    with open_source(path) as seq:
        assert [f.time for f in seq] == pytest.approx([0.0, 0.025, 0.05])
        assert seq.metadata["time_stamps"] == "frame rate"
        np.testing.assert_array_equal(seq[2].image, frames[2])


def test_implausible_stamps_are_replaced() -> None:
    from datetime import datetime

    base = 1_700_000_000.0

    def stamp(t: float) -> tuple[datetime, float]:
        whole = math.floor(base + t)
        return datetime.fromtimestamp(whole), base + t - whole

    stamps = [stamp(t) for t in (0.0, 0.01, -5.0, 0.03, 9e6, 0.05)]
    times, sources, replaced = cine_times(stamps, 6, 100.0)
    assert replaced == [2, 4]
    assert times == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04, 0.05], abs=1e-6)
    assert sources[2] == "frame rate"
    assert sources[3] == "time block"


def test_refusals(tmp_path: Path, writers: Any) -> None:
    path = writers.write_cine(tmp_path / "c.cine", writers.grey_frames(8, count=2), 50.0)
    data = bytearray(path.read_bytes())
    data[4:6] = (1).to_bytes(2, "little")  # compression: JPEG
    (tmp_path / "jpeg.cine").write_bytes(bytes(data))
    with pytest.raises(SourceOpenError, match=r"JPEG-compressed.*export it uncompressed"):
        open_source(tmp_path / "jpeg.cine")
    (tmp_path / "short.cine").write_bytes(path.read_bytes()[:60])
    with pytest.raises(SourceOpenError, match="could not read the header"):
        open_source(tmp_path / "short.cine")
    (tmp_path / "other.cine").write_bytes(b"XX" + bytes(10))
    assert "not a Phantom cine" in Cine.probe(str(tmp_path / "other.cine"))
