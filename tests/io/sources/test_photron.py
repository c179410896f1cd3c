"""Photron .cih/.cihx + .mraw: the real showcase file, honest times, memory, bit depths."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pyMRAW
import pytest

from rtcorr.io.sources import Photron, SourceOpenError, open_source, photron


def test_showcase_recording(photron_showcase: Path) -> None:
    with open_source(photron_showcase) as seq:
        assert isinstance(seq, Photron)
        assert len(seq) == 75
        assert seq.shape == (40, 640)
        assert seq.dtype == np.uint8
        assert seq.bit_depth == 8
        assert seq.record_rate == 15000
        assert seq.save_step == 100
        assert seq.frame_rate == 150.0
        assert seq[1].time == pytest.approx(1 / 150)
        assert seq[1].time == pytest.approx(100 / 15000)
        assert seq[-1].time == pytest.approx(74 / 150)
        assert seq[3].metadata["camera_frame"] == 300
        assert "150 fps (recorded at 15000 fps, save step 100)" in seq.description
        meta = json.loads(json.dumps(seq.metadata, allow_nan=False))
        assert meta["camera"].startswith("FASTCAM")
        assert meta["effective_bit_depth"] == 12


def test_showcase_matches_pymraw(photron_showcase: Path) -> None:
    images, _ = pyMRAW.load_video(str(photron_showcase))
    with open_source(photron_showcase) as seq:
        for i in (0, 37, 74):
            np.testing.assert_array_equal(seq[i].image, images[i])
    del images


def test_reading_the_last_frame_does_not_load_the_file(photron_showcase: Path) -> None:
    size = photron_showcase.with_suffix(".mraw").stat().st_size
    Photron(photron_showcase).close()  # import pyMRAW (and numba) outside the measurement
    tracemalloc.start()
    try:
        with Photron(photron_showcase) as seq:
            frame = seq.get_frame(74)
            images = seq._window
            assert isinstance(images, np.memmap)  # the file is mapped, not read
            assert frame.image is not None
            assert frame.image.base is None
            _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < size / 10, f"peak {peak} B of Python memory for a {size} B file"


def full_range(bits: int, count: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    top = 2**bits - 1
    dtype = np.uint8 if bits == 8 else np.uint16
    frames = [rng.integers(0, top + 1, (10, 16), dtype=dtype) for _ in range(count)]
    frames[0][0, :2] = (0, top)
    return frames


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_bit_depths_round_trip_full_range(tmp_path: Path, bits: int, writers: Any) -> None:
    frames = full_range(bits)
    cih = writers.write_mraw(tmp_path / "r.cih", frames, bits, 1000.0, 1)
    with open_source(cih) as seq:
        assert seq.bit_depth == bits
        assert seq.frame_rate == 1000.0
        for i, frame in enumerate(seq):
            np.testing.assert_array_equal(frame.image, frames[i])
    if bits == 12:  # our per-frame unpacking agrees with pyMRAW's whole-file one
        images, _ = pyMRAW.load_video(str(cih))
        with open_source(cih) as seq:
            np.testing.assert_array_equal(seq[-1].image, images[-1])


@pytest.mark.parametrize("bits", [8, 12, 16])
def test_frames_across_map_windows(
    tmp_path: Path, bits: int, writers: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A map of three frames at a time: every frame read, in order and out of it, is the
    # one written, and no more than a window of the file is mapped at once.
    frames = full_range(bits, count=10)
    cih = writers.write_mraw(tmp_path / "w.cih", frames, bits, 1000.0, 1)
    monkeypatch.setattr(photron, "_WINDOW_BYTES", 3 * 10 * 16 * bits // 8)
    with open_source(cih) as seq:
        for i in [*range(10), 9, 0, 5, 4, 8, 2]:
            np.testing.assert_array_equal(seq[i].image, frames[i])
            assert len(seq._window) <= 3
            assert seq._window_start <= i < seq._window_start + len(seq._window)


def test_truncated_mraw_gives_error_frames(tmp_path: Path, writers: Any) -> None:
    frames = full_range(8, count=5)
    cih = writers.write_mraw(tmp_path / "cut.cih", frames, 8, 1000.0, 2)
    mraw = cih.with_suffix(".mraw")
    data = mraw.read_bytes()
    mraw.write_bytes(data[: 3 * 160 + 50])  # three frames and a part
    with open_source(cih) as seq:
        assert len(seq) == 5
        assert seq.metadata["missing_frames"] == 2
        result = list(seq)
    assert [f.ok for f in result] == [True, True, True, False, False]
    assert "holds only 3 of the 5 frames" in result[3].error
    assert result[4].time == pytest.approx(4 * 2 / 1000)


def test_cihx_save_step(tmp_path: Path, writers: Any) -> None:
    frames = full_range(16, count=3)
    writers.write_mraw(tmp_path / "x.cih", frames, 16, 1000.0, 1)
    (tmp_path / "x.cih").unlink()
    xml = """<?xml version="1.0" encoding="UTF-8"?>
<cih>
<fileInfo><date>2024/01/02</date><time>10:11:12</time></fileInfo>
<deviceInfo><deviceName>FASTCAM test</deviceName></deviceInfo>
<recordInfo><recordRate>20000</recordRate><shutterSpeed>0.00001</shutterSpeed></recordInfo>
<frameInfo><totalFrame>3</totalFrame><recordedFrame>3000</recordedFrame>
<startFrame>0</startFrame><skipFrame>40</skipFrame></frameInfo>
<imageDataInfo><resolution><width>16</width><height>10</height></resolution>
<effectiveBit><depth>12</depth><side>Lower</side></effectiveBit>
<colorInfo><bit>16</bit></colorInfo></imageDataInfo>
<imageFileInfo><fileFormat>MRaw</fileFormat></imageFileInfo>
<basicInfo><comment>test</comment></basicInfo>
</cih>
"""
    (tmp_path / "x.cihx").write_text(xml)
    with open_source(tmp_path / "x.cihx") as seq:
        assert seq.save_step == 40
        assert seq.frame_rate == pytest.approx(500.0)
        assert seq[2].time == pytest.approx(2 * 40 / 20000)
        np.testing.assert_array_equal(seq[1].image, frames[1])


def test_refusals(tmp_path: Path, writers: Any) -> None:
    (tmp_path / "lonely.cih").write_text("#Camera Information Header\n")
    assert "no .mraw beside it" in Photron.probe(str(tmp_path / "lonely.cih"))
    frames = full_range(8, count=2)
    writers.write_mraw(tmp_path / "c.cih", frames, 8, 1000.0, 1)
    text = (tmp_path / "c.cih").read_text().replace("Color Type : Mono", "Color Type : Color")
    (tmp_path / "c.cih").write_text(text)
    with pytest.raises(SourceOpenError, match="colour recording"):
        open_source(tmp_path / "c.cih")
    text = (tmp_path / "c.cih").read_text().replace("File Format : MRaw", "File Format : TIFF")
    (tmp_path / "c.cih").write_text(text)
    with pytest.raises(SourceOpenError, match="saved as 'TIFF', not MRaw"):
        open_source(tmp_path / "c.cih")
    text = (tmp_path / "c.cih").read_text().replace("Image Width : 16\n", "")
    text = text.replace("File Format : TIFF", "File Format : MRaw")
    (tmp_path / "c.cih").write_text(text)
    with pytest.raises(SourceOpenError, match="lacks the entry 'Image Width'"):
        open_source(tmp_path / "c.cih")
