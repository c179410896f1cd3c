"""Video files through PyAV: lossless round trips, seeking, time stamps, lossy warning."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest

from rtcorr.io.sources import LossyFormatWarning, SourceOpenError, Video, open_source


def write(
    path: Path,
    frames: list[np.ndarray],
    codec: str,
    pix_fmt: str,
    fmt: str,
    rate: int = 25,
    gop: int | None = None,
    time_base: Any = None,
) -> Path:
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = pix_fmt
        if gop:
            stream.codec_context.gop_size = gop
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format=fmt)):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def random_frames(count: int, dtype: type, shape: tuple[int, int] = (24, 32)) -> list[np.ndarray]:
    rng = np.random.default_rng(4)
    top = np.iinfo(dtype).max
    frames = [rng.integers(0, top + 1, shape, dtype=dtype) for _ in range(count)]
    frames[0][0, :2] = (0, top)
    return frames


@pytest.mark.parametrize(("pix_fmt", "dtype"), [("gray", np.uint8), ("gray16le", np.uint16)])
def test_ffv1_round_trip_full_range(tmp_path: Path, pix_fmt: str, dtype: type) -> None:
    frames = random_frames(5, dtype)
    path = write(tmp_path / "v.mkv", frames, "ffv1", pix_fmt, pix_fmt)
    with open_source(path) as seq:
        assert isinstance(seq, Video)
        assert seq.dtype == dtype
        assert seq.metadata["lossless"] is True
        assert seq.metadata["frame_count_from"] == "packets counted"  # MKV gives no count
        for i, frame in enumerate(seq):
            np.testing.assert_array_equal(frame.image, frames[i])


def test_random_access_seeks_to_the_right_frame(tmp_path: Path) -> None:
    frames = [np.full((16, 16), 10 * i, dtype=np.uint8) for i in range(20)]
    path = write(tmp_path / "gop.mkv", frames, "ffv1", "gray", "gray", gop=4)
    with open_source(path) as seq:
        assert len(seq) == 20
        for i in (17, 3, 3, 19, 0, 8, 9, 10, 5):
            frame = seq.get_frame(i)
            assert frame.index == i
            assert int(frame.image[0, 0]) == 10 * i
            assert frame.time == pytest.approx(i / 25)
        assert [int(f.image[0, 0]) for f in seq[12:16]] == [120, 130, 140, 150]


def test_times_come_from_the_time_stamps(tmp_path: Path) -> None:
    frames = random_frames(4, np.uint8)
    path = write(tmp_path / "v.mkv", frames, "ffv1", "gray", "gray", rate=30)
    with open_source(path) as seq:
        assert seq.frame_rate == pytest.approx(30)
        assert [f.metadata["pts"] for f in seq] == [0, 33, 67, 100]  # MKV: 1 ms time base
        assert [f.time for f in seq] == pytest.approx([0.0, 0.033, 0.067, 0.1])


def test_mjpeg_warns_that_it_is_lossy(tmp_path: Path) -> None:
    rgb = [np.stack([f, f, f], axis=-1) for f in random_frames(3, np.uint8)]
    path = write(tmp_path / "m.avi", rgb, "mjpeg", "yuvj420p", "rgb24")
    with pytest.warns(LossyFormatWarning, match=r"mjpeg, a lossy codec.*FFV1"):
        seq = open_source(path)
    with seq:
        assert len(seq) == 3
        assert seq.metadata["grey_from"] == "luma plane"
        assert seq.metadata["frame_count_from"] == "container"


def test_not_a_video(tmp_path: Path) -> None:
    (tmp_path / "fake.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(SourceOpenError, match=r"fake\.mp4"):
        open_source(tmp_path / "fake.mp4")
    assert Video.probe(str(tmp_path / "x.txt")).startswith("not a video file")
