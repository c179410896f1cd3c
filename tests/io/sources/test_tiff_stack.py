"""Multi-page TIFF stacks: memory mapping, ImageJ frame rates, page shapes, round trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile

from rtcorr.io.sources import SourceOpenError, TiffStack, open_source


def stack(count: int = 4, dtype: type = np.uint16) -> np.ndarray:
    rng = np.random.default_rng(3)
    top = np.iinfo(dtype).max
    data = rng.integers(0, top + 1, (count, 10, 14), dtype=dtype)
    data[0, 0, :2] = (0, top)
    return data


def test_uncompressed_stack_is_memory_mapped_and_exact(tmp_path: Path) -> None:
    data = stack()
    tifffile.imwrite(tmp_path / "s.tif", data, photometric="minisblack")
    with open_source(tmp_path / "s.tif") as seq:
        assert isinstance(seq, TiffStack)
        assert seq.metadata["memory_mapped"] is True
        assert seq.frame_rate is None
        for i in range(len(data)):
            np.testing.assert_array_equal(seq[i].image, data[i])
        image = seq[1].image
        image[0, 0] = 1  # frames are copies, not read-only views of the map
        assert seq[1].image[0, 0] == data[1, 0, 0]


def test_compressed_stack_is_decoded_page_by_page(tmp_path: Path) -> None:
    data = stack(dtype=np.uint8)
    tifffile.imwrite(tmp_path / "z.tif", data, photometric="minisblack", compression="zlib")
    with open_source(tmp_path / "z.tif") as seq:
        assert seq.metadata["memory_mapped"] is False
        assert seq.metadata["compression"] == "ADOBE_DEFLATE"
        np.testing.assert_array_equal(np.stack([f.image for f in seq]), data)


@pytest.mark.parametrize(
    ("metadata", "rate"),
    [
        ({"finterval": 0.02}, 50.0),
        ({"finterval": 4.0, "unit": "um", "tunit": "ms"}, 250.0),
        ({"fps": 30}, 30.0),
    ],
)
def test_imagej_frame_rate(tmp_path: Path, metadata: dict[str, object], rate: float) -> None:
    tifffile.imwrite(
        tmp_path / "ij.tif",
        stack(dtype=np.uint8),
        imagej=True,
        metadata={"axes": "TYX", **metadata},
    )
    with open_source(tmp_path / "ij.tif") as seq:
        assert seq.frame_rate == pytest.approx(rate)
        assert seq[2].time == pytest.approx(2 / rate)
        assert seq.metadata["imagej"] is True
    with open_source(tmp_path / "ij.tif", fps=10) as seq:
        assert seq.frame_rate == 10
        assert seq.metadata["frame_rate_from"] == "fps option"


def test_single_page_is_a_stack_of_one(tmp_path: Path) -> None:
    tifffile.imwrite(tmp_path / "one.tif", stack()[0])
    with open_source(tmp_path / "one.tif") as seq:
        assert isinstance(seq, TiffStack)
        assert len(seq) == 1


def test_pages_of_another_shape_are_flagged(tmp_path: Path) -> None:
    data = stack(3)
    with tifffile.TiffWriter(tmp_path / "mixed.tif") as tif:
        tif.write(data[0])
        tif.write(data[1][:5, :5])
        tif.write(data[2])
    with open_source(tmp_path / "mixed.tif") as seq:
        frames = list(seq)
    assert len(frames) == 3
    assert [f.ok for f in frames] == [True, False, True]
    assert "5x5 px, not 14x10 px" in frames[1].error
    np.testing.assert_array_equal(frames[2].image, data[2])


def test_not_a_tiff(tmp_path: Path) -> None:
    (tmp_path / "fake.tif").write_bytes(b"GIF89a....")
    assert "not a TIFF file" in TiffStack.probe(str(tmp_path / "fake.tif"))
    (tmp_path / "broken.tif").write_bytes(b"II*\x00" + b"\xff" * 8)
    with pytest.raises(SourceOpenError, match=r"broken\.tif"):
        TiffStack(tmp_path / "broken.tif")


def test_planar_colour_stack_is_grey(tmp_path: Path) -> None:
    rgb = stack(3, np.uint8)[:, None].repeat(3, axis=1)  # (frames, 3 planes, rows, cols)
    rgb[:, 1] //= 2
    tifffile.imwrite(tmp_path / "planar.tif", rgb, photometric="rgb", planarconfig="separate")
    with open_source(tmp_path / "planar.tif") as seq:
        assert len(seq) == 3
        assert seq.shape == (10, 14)
        frame = seq[2].image
    r, g, b = (rgb[2, k].astype(float) for k in range(3))
    expected = np.rint(0.299 * r + 0.587 * g + 0.114 * b)
    assert np.abs(frame - expected).max() <= 1
