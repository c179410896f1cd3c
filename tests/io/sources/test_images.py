"""Image folders and globs: natural order, bad frames, the JPEG warning, round trips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rtcorr.io.sources import (
    ImageFolder,
    LossyFormatWarning,
    SourceOpenError,
    open_source,
)


def save(path: Path, image: np.ndarray) -> Path:
    Image.fromarray(image).save(path)
    return path


def ramp(value: int, shape: tuple[int, int] = (6, 8), dtype: type = np.uint8) -> np.ndarray:
    return np.full(shape, value, dtype=dtype)


def test_natural_order(tmp_path: Path) -> None:
    for i in (10, 2, 1, 33, 3):
        save(tmp_path / f"frame{i}.png", ramp(i))
    (tmp_path / "notes.txt").write_text("ignored")
    (tmp_path / ".hidden.png").write_bytes(b"ignored")
    with open_source(tmp_path) as seq:
        assert [p.name for p in seq.files] == [
            "frame1.png",
            "frame2.png",
            "frame3.png",
            "frame10.png",
            "frame33.png",
        ]
        assert [int(f.image[0, 0]) for f in seq] == [1, 2, 3, 10, 33]
        assert seq[3].metadata["path"].endswith("frame10.png")


def test_without_fps_times_are_nan(tmp_path: Path) -> None:
    for i in range(3):
        save(tmp_path / f"{i}.png", ramp(i))
    with open_source(tmp_path) as seq:
        assert seq.frame_rate is None
        assert all(math.isnan(f.time) for f in seq)
        assert "no frame rate" in seq.description


def test_glob_and_single_file(tmp_path: Path) -> None:
    for i in range(4):
        save(tmp_path / f"a{i}.png", ramp(i))
        save(tmp_path / f"b{i}.png", ramp(100 + i))
    with open_source(str(tmp_path / "b*.png"), fps=10) as seq:
        assert len(seq) == 4
        assert int(seq[0].image[0, 0]) == 100
    with open_source(tmp_path / "a2.png") as single:
        assert len(single) == 1
        assert int(single[0].image[0, 0]) == 2


def test_corrupt_and_truncated_frames_do_not_stop_iteration(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (30, 40), dtype=np.uint8) for _ in range(5)]
    for i, image in enumerate(images):
        save(tmp_path / f"f{i}.png", image)
    good = (tmp_path / "f1.png").read_bytes()
    (tmp_path / "f1.png").write_bytes(good[: len(good) // 2])  # truncated
    (tmp_path / "f3.png").write_bytes(b"this is not a PNG")  # corrupt
    with open_source(tmp_path, fps=10) as seq:
        frames = list(seq)
    assert [f.ok for f in frames] == [True, False, True, False, True]
    assert "f1.png" in frames[1].metadata["path"]
    assert "could not be read" in frames[1].error
    assert "frame 3" in frames[3].error
    assert frames[3].time == pytest.approx(0.3)
    np.testing.assert_array_equal(frames[4].image, images[4])


def test_frame_of_another_size_is_flagged(tmp_path: Path) -> None:
    save(tmp_path / "f0.png", ramp(1, (30, 40)))
    save(tmp_path / "f1.png", ramp(2, (40, 30)))
    save(tmp_path / "f2.png", ramp(3, (30, 40)))
    save(tmp_path / "f3.png", ramp(4, (30, 40), np.uint16))
    with open_source(tmp_path) as seq:
        frames = list(seq)
    assert [f.ok for f in frames] == [True, False, True, False]
    assert frames[1].error == (
        f"frame 1 is 30x40 px, not 40x30 px like the first frame of {tmp_path}"
    )
    assert "uint16, not uint8" in frames[3].error


def test_first_readable_image_sets_the_shape(tmp_path: Path) -> None:
    (tmp_path / "f0.png").write_bytes(b"garbage")
    save(tmp_path / "f1.png", ramp(7, (12, 16)))
    with open_source(tmp_path) as seq:
        assert seq.shape == (12, 16)
        assert not seq[0].ok
        assert seq[1].ok


def test_nothing_decodes(tmp_path: Path) -> None:
    for i in range(3):
        (tmp_path / f"f{i}.png").write_bytes(b"garbage")
    with pytest.raises(SourceOpenError, match="could be decoded"):
        open_source(tmp_path)


def test_jpeg_warns_about_bias(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (16, 16), dtype=np.uint8)).save(
            tmp_path / f"f{i}.jpg", quality=90
        )
    with (
        pytest.warns(LossyFormatWarning, match=r"3 of the 3 images.*JPEG.*thesis section 2\.5"),
        open_source(tmp_path) as seq,
    ):
        assert len(seq) == 3
    assert issubclass(LossyFormatWarning, UserWarning)


def test_png_and_tiff_round_trip_full_range(tmp_path: Path) -> None:
    import tifffile

    rng = np.random.default_rng(2)
    g16 = rng.integers(0, 65536, (20, 24), dtype=np.uint16)
    g16[0, :2] = (0, 65535)
    g8 = rng.integers(0, 256, (20, 24), dtype=np.uint8)
    (tmp_path / "p16").mkdir()
    (tmp_path / "t16").mkdir()
    (tmp_path / "p8").mkdir()
    save(tmp_path / "p16" / "a.png", g16)
    tifffile.imwrite(tmp_path / "t16" / "a.tif", g16)
    save(tmp_path / "p8" / "a.png", g8)
    for folder, expected in (("p16", g16), ("t16", g16), ("p8", g8)):
        with open_source(tmp_path / folder) as seq:
            np.testing.assert_array_equal(seq[0].image, expected)
            assert seq.dtype == expected.dtype


def test_palette_bilevel_and_alpha_images(tmp_path: Path) -> None:
    rgba = np.zeros((8, 8, 4), dtype=np.uint8)
    rgba[..., 0] = 200
    rgba[..., 3] = 255
    Image.fromarray(rgba).save(tmp_path / "a.png")
    Image.fromarray(ramp(0, (8, 8))).convert("1").save(tmp_path / "b.png")
    Image.fromarray(rgba[..., :3]).convert("P").save(tmp_path / "c.png")
    with open_source(tmp_path) as seq:
        images = [f.image for f in seq]
    assert int(images[0][0, 0]) == round(0.299 * 200)
    assert images[1].dtype == np.uint8
    assert int(images[1].max()) == 0
    assert images[2].ndim == 2


def test_probe_reasons(tmp_path: Path) -> None:
    assert ImageFolder.probe(str(tmp_path / "none")) == "does not exist"
    (tmp_path / "x.txt").write_text("x")
    assert "not a folder, glob pattern" in ImageFolder.probe(str(tmp_path / "x.txt"))
    assert "matches 1 path(s) but no" in ImageFolder.probe(str(tmp_path / "*.txt"))
