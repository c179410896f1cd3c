"""Writing image sequences: every format reads back exactly with an independent reader."""

from __future__ import annotations

import sys
import warnings
import weakref
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyMRAW
import pytest
import tifffile
from PIL import Image

from rtcorr import InvalidInputError
from rtcorr.io.writers import FORMATS, write_sequence

DEPTHS = (8, 12, 16)


def make_frames(bit_depth: int, count: int = 5, shape: tuple[int, int] = (30, 44)) -> list[Any]:
    """Random frames over the whole range of the bit depth, both extremes included."""
    rng = np.random.default_rng(bit_depth)
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    top = 2**bit_depth - 1
    frames = []
    for _ in range(count):
        frame = rng.integers(0, top, shape, endpoint=True).astype(dtype)
        frame[0, :2] = (0, top)
        frames.append(frame)
    return frames


def read_back(path: Path, format: str) -> tuple[list[np.ndarray], float]:
    """Frames and frame rate, read with tifffile, Pillow, PyAV or pyMRAW (not rtcorr)."""
    if format == "png":
        frames, rates = [], set()
        for file in sorted(path.glob("frame_*.png")):
            with Image.open(file) as image:
                frames.append(np.asarray(image))
                rates.add(float(image.text["fps"]))
        (rate,) = rates
        return frames, rate
    if format == "tiff":
        frames, rates = [], set()
        for file in sorted(path.glob("frame_*.tif")):
            with tifffile.TiffFile(file) as tif:
                frames.append(tif.asarray())
                rates.add(1 / tif.imagej_metadata["finterval"])
        (rate,) = rates
        return frames, rate
    if format == "tiff-stack":
        with tifffile.TiffFile(path) as tif:
            assert tif.is_imagej
            series = tif.series[0]
            stack = series.asarray()
            assert series.axes in ("TYX", "YX")
            metadata = tif.imagej_metadata
            assert metadata["frames" if len(tif.pages) > 1 else "images"] == len(tif.pages)
            return list(stack.reshape(-1, *stack.shape[-2:])), 1 / metadata["finterval"]
    if format == "ffv1":
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.name == "ffv1"
            frames = []
            for picture in container.decode(stream):
                assert picture.key_frame
                frames.append(picture.to_ndarray())
            return frames, float(stream.average_rate)
    assert format == "mraw"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        images, cih = pyMRAW.load_video(str(path))
    # pyMRAW warns about every MRAW that is not 12-bit: a quirk of the reader.
    assert [str(w.message) for w in caught] == (
        [] if cih["Color Bit"] == 12 else ["Not 12bit image!"]
    )
    assert cih["Save Step"] == 1
    assert cih["Total Frame"] == len(images)
    return list(np.array(images)), float(cih["Record Rate(fps)"])


@pytest.mark.parametrize("bit_depth", DEPTHS)
@pytest.mark.parametrize("format", FORMATS)
def test_round_trip_is_exact(tmp_path: Path, format: str, bit_depth: int) -> None:
    frames = make_frames(bit_depth)
    path = write_sequence(
        (f for f in frames), tmp_path / "seq", format=format, fps=250, bit_depth=bit_depth
    )
    expected_name = {"png": "seq", "tiff": "seq", "tiff-stack": "seq.tif", "ffv1": "seq.mkv"}
    assert path == tmp_path / expected_name.get(format, "seq.cih")
    back, rate = read_back(path, format)
    assert len(back) == len(frames)
    for original, copy in zip(frames, back, strict=True):
        assert copy.dtype == original.dtype
        np.testing.assert_array_equal(copy, original)
    assert rate == pytest.approx(250, rel=1e-12)
    assert not list(tmp_path.glob(".*"))  # no temporary file is left


@pytest.mark.parametrize("format", FORMATS)
def test_a_non_integer_frame_rate(tmp_path: Path, format: str) -> None:
    path = write_sequence(make_frames(8, 2), tmp_path / "seq", format=format, fps=29.97)
    assert read_back(path, format)[1] == pytest.approx(29.97, rel=1e-9)


def test_details_of_the_formats(tmp_path: Path) -> None:
    frames = make_frames(16, 3)
    # FFV1 keeps 12 bits in gray12le, 16 in gray16le.
    for bit_depth, pix_fmt in ((8, "gray"), (12, "gray12le"), (16, "gray16le")):
        path = write_sequence(
            make_frames(bit_depth, 1),
            tmp_path / f"v{bit_depth}",
            format="ffv1",
            fps=10,
            bit_depth=bit_depth,
        )
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert stream.codec_context.pix_fmt == pix_fmt
            assert stream.average_rate == Fraction(10)
    # A 12-bit MRAW is packed: 1.5 bytes a pixel; the header says 12 bits.
    path = write_sequence(
        make_frames(12, 3), tmp_path / "m12.cih", format="mraw", fps=5000, bit_depth=12
    )
    assert path.with_suffix(".mraw").stat().st_size == 3 * 30 * 44 * 3 // 2
    cih = pyMRAW.get_cih(str(path))
    assert (cih["Color Bit"], cih["EffectiveBit Depth"], cih["Record Rate(fps)"]) == (12, 12, 5000)
    assert cih["Shutter Speed(s)"] == "1/5000"
    path = write_sequence(frames, tmp_path / "m16.mraw", format="mraw", fps=50, bit_depth=16)
    assert path == tmp_path / "m16.cih"
    assert pyMRAW.get_cih(str(path))["EffectiveBit Depth"] == 16
    # A 1-frame stack is one ImageJ image; the rate is still there.
    path = write_sequence(
        frames[:1], tmp_path / "one.tiff", format="tiff-stack", fps=4, bit_depth=16
    )
    assert path.name == "one.tiff"
    back, rate = read_back(path, "tiff-stack")
    np.testing.assert_array_equal(back[0], frames[0])
    assert rate == 4
    # Folders are numbered from frame_000000.
    folder = write_sequence(frames, tmp_path / "pngs", format="png", fps=1, bit_depth=16)
    assert sorted(p.name for p in folder.iterdir()) == [f"frame_00000{k}.png" for k in range(3)]


@pytest.mark.parametrize("format", FORMATS)
def test_a_generator_is_consumed_lazily(tmp_path: Path, format: str) -> None:
    count = 12
    alive_most = 0
    produced = 0

    def frames() -> Iterator[np.ndarray]:
        nonlocal alive_most, produced
        refs: list[weakref.ref[np.ndarray]] = []
        for k in range(count):
            alive_most = max(alive_most, sum(r() is not None for r in refs))
            frame = np.full((64, 64), k, dtype=np.uint8)
            refs.append(weakref.ref(frame))
            produced += 1
            yield frame
            del frame

    generator = frames()
    path = write_sequence(generator, tmp_path / "seq", format=format, fps=100)
    assert produced == count
    assert next(generator, None) is None  # consumed once, to the end
    # Only the frame being written (and at most the one before) is alive at any time.
    assert alive_most <= 2
    back, _ = read_back(path, format)
    assert [int(f[0, 0]) for f in back] == list(range(count))


def test_unknown_format_lists_the_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError) as caught:
        write_sequence(make_frames(8), tmp_path / "x", format="avi", fps=10)
    message = str(caught.value)
    assert "unknown format 'avi'" in message
    for format in FORMATS:
        assert repr(format) in message


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"fps": 0}, "fps must be a finite number > 0"),
        ({"fps": -5.0}, "fps must be a finite number > 0"),
        ({"fps": float("nan")}, "fps must be a finite number > 0"),
        ({"fps": "30"}, "fps must be a number"),
        ({"bit_depth": 10}, "bit_depth must be 8, 12 or 16, got 10"),
        ({"bit_depth": True}, "bit_depth must be 8, 12 or 16"),
    ],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict[str, Any], message: str) -> None:
    arguments: dict[str, Any] = {"format": "png", "fps": 10, **kwargs}
    with pytest.raises(InvalidInputError, match=message):
        write_sequence(make_frames(8), tmp_path / "x", **arguments)
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("format", FORMATS)
def test_bad_frames_leave_nothing_behind(tmp_path: Path, format: str) -> None:
    def frames_then(bad: Any) -> Iterator[Any]:
        yield from make_frames(8, 3)
        yield bad

    cases = [
        (np.zeros((30, 44), np.uint16), r"frame 3 is uint16, but bit_depth=8 needs uint8"),
        (np.zeros((31, 44), np.uint8), r"frame 3 has shape \(31, 44\), frame 0 \(30, 44\)"),
        (np.zeros((30, 44, 3), np.uint8), r"frame 3 has shape \(30, 44, 3\).*2-D"),
    ]
    for bad, message in cases:
        with pytest.raises(InvalidInputError, match=message):
            write_sequence(frames_then(bad), tmp_path / "seq", format=format, fps=10)
        assert not list(tmp_path.iterdir()), list(tmp_path.iterdir())
    with pytest.raises(InvalidInputError, match="there are no frames to write"):
        write_sequence(iter([]), tmp_path / "seq", format=format, fps=10)
    with pytest.raises(InvalidInputError, match="holds the value 4096, above 4095"):
        write_sequence(
            [np.full((4, 4), 4096, np.uint16)],
            tmp_path / "seq",
            format=format,
            fps=10,
            bit_depth=12,
        )
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("format", FORMATS)
def test_existing_output_is_kept_unless_asked(tmp_path: Path, format: str) -> None:
    first = write_sequence(make_frames(8, 3), tmp_path / "seq", format=format, fps=10)
    with pytest.raises(InvalidInputError, match="overwrite=True"):
        write_sequence(make_frames(8, 2), tmp_path / "seq", format=format, fps=10)
    assert len(read_back(first, format)[0]) == 3
    frames = make_frames(16, 2)
    second = write_sequence(
        frames, tmp_path / "seq", format=format, fps=20, bit_depth=16, overwrite=True
    )
    assert second == first
    back, rate = read_back(second, format)
    assert len(back) == 2
    np.testing.assert_array_equal(back[1], frames[1])
    assert rate == 20


def test_paths(tmp_path: Path) -> None:
    frames = make_frames(8, 1)
    with pytest.raises(InvalidInputError, match=r"writes a \.mkv file, got .*seq\.avi.*seq\.mkv"):
        write_sequence(frames, tmp_path / "seq.avi", format="ffv1", fps=10)
    with pytest.raises(InvalidInputError, match=r"\.tif or \.tiff"):
        write_sequence(frames, tmp_path / "seq.png", format="tiff-stack", fps=10)
    (tmp_path / "folder.mkv").mkdir()
    with pytest.raises(InvalidInputError, match="is a folder"):
        write_sequence(frames, tmp_path / "folder.mkv", format="ffv1", fps=10)
    (tmp_path / "file").write_text("x")
    with pytest.raises(InvalidInputError, match="is a file"):
        write_sequence(frames, tmp_path / "file", format="png", fps=10)
    nested = write_sequence(frames, tmp_path / "a" / "b" / "seq", format="mraw", fps=10)
    assert nested == tmp_path / "a" / "b" / "seq.cih"
    assert nested.with_suffix(".mraw").exists()


def test_a_12_bit_mraw_needs_pairs_of_pixels(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="odd number of pixels"):
        write_sequence(
            [np.zeros((3, 5), np.uint16)], tmp_path / "seq", format="mraw", fps=10, bit_depth=12
        )
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("format", "module", "package"),
    [
        ("png", "PIL.Image", "Pillow"),
        ("tiff", "tifffile", "tifffile"),
        ("tiff-stack", "tifffile", "tifffile"),
        ("ffv1", "av", "PyAV"),
        ("mraw", "pyMRAW", "pyMRAW"),
    ],
)
def test_a_missing_library_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, format: str, module: str, package: str
) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # importing it now fails
    with pytest.raises(ImportError, match=rf"needs {package}: .*pip install 'rtcorr\[io\]'"):
        write_sequence(make_frames(8, 1), tmp_path / "seq", format=format, fps=10)
    assert not list(tmp_path.iterdir())
