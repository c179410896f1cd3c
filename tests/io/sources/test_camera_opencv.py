"""OpenCV captures: a video file through the real driver as emulated camera, and refusals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError
from rtcorr.io.sources import FrameSequence, OpenCVCamera, SourceOpenError, open_source


def test_file_as_camera_is_a_stream_that_ends(tmp_path: Path, writers: Any) -> None:
    frames = writers.grey_frames(8, count=7)
    path = writers.write_video(tmp_path / "cam.mkv", frames, "ffv1", "gray", "gray", rate=25)
    with open_source(f"camera:opencv:{path}") as camera:
        assert isinstance(camera, OpenCVCamera)
        assert not isinstance(camera, FrameSequence)
        assert camera.frame_rate == pytest.approx(25)
        assert camera.metadata["backend"]
        got = list(camera)  # ends with the file, no error frame
    assert [f.index for f in got] == list(range(7))
    assert [f.time for f in got] == pytest.approx([i / 25 for i in range(7)])
    assert got[1].metadata["clock"] == "capture"
    for frame, written in zip(got, frames, strict=True):
        np.testing.assert_array_equal(frame.image, written)


def test_colour_capture_is_converted_to_grey(tmp_path: Path, writers: Any) -> None:
    rgb = [writers.colourise(g) for g in writers.grey_frames(8, count=2)]
    path = writers.write_video(tmp_path / "rgb.mkv", rgb, "ffv1", "bgr0", "rgb24")
    with open_source(f"camera:opencv:{path}") as camera:
        first = next(iter(camera))
    assert first.image.ndim == 2
    np.testing.assert_array_equal(first.image, writers.luminance(rgb[0]))


def test_camera_that_is_not_there() -> None:
    with pytest.raises(SourceOpenError, match=r"could not open camera 7 .*try camera:opencv:0"):
        open_source("camera:opencv:7")


def test_camera_0_that_is_not_there_is_not_told_to_try_itself(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cv2 = pytest.importorskip("cv2")

    class Closed:
        def __init__(self, *args: object) -> None:
            pass

        def isOpened(self) -> bool:
            return False

        def release(self) -> None:
            pass

    monkeypatch.setattr(cv2, "VideoCapture", Closed)
    with pytest.raises(SourceOpenError, match="could not open camera 0 ") as raised:
        open_source("camera:opencv:0")
    message = str(raised.value)
    assert "try camera:opencv:0" not in message
    assert "rtcorr cameras --driver opencv" in message


def test_missing_url_and_bad_options(tmp_path: Path) -> None:
    with pytest.raises(SourceOpenError, match="check the URL or path"):
        OpenCVCamera(f"camera:opencv:{tmp_path / 'none.avi'}")
    with pytest.raises(InvalidInputError, match="unknown capture backend 'warp'"):
        OpenCVCamera("camera:opencv:0", backend="warp")
    with pytest.raises(InvalidInputError, match="max_failures must be an integer >= 1"):
        OpenCVCamera("camera:opencv:0", max_failures=0)
    assert OpenCVCamera.probe("camera:opencv") is None
    assert OpenCVCamera.probe("camera:opencv:rtsp://host/stream") is None
    assert "not a camera:opencv" in OpenCVCamera.probe("/dev/video0")


class FlakyCapture:
    """Stands in for a live cv2.VideoCapture whose grabs fail: only the failure path."""

    def __init__(self, good: list[np.ndarray], failures: int) -> None:
        self.good, self.failures = list(good), failures

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.failures:
            self.failures -= 1
            return False, None
        if self.good:
            return True, self.good.pop(0)
        return False, None

    def get(self, prop: int) -> float:
        return 0.0

    def release(self) -> None:
        pass


def test_failed_grabs_give_error_frames_then_the_stream_ends(tmp_path: Path, writers: Any) -> None:
    frames = writers.grey_frames(8, count=2)
    path = writers.write_video(tmp_path / "cam.mkv", frames, "ffv1", "gray", "gray")
    camera = OpenCVCamera(f"camera:opencv:{path}", max_failures=3)
    camera._capture.release()
    bgr = np.repeat(frames[1][..., None], 3, axis=2)
    camera._capture = FlakyCapture([bgr], failures=2)
    camera._file_frames = None  # behave as a live camera: no end of file
    with camera:
        got = list(camera)
    # The frame grabbed at opening, two failed grabs, a good one, then 3 failures: the end.
    assert [f.ok for f in got] == [True, False, False, True, False, False, False]
    assert "grab failed" in got[1].error
    assert got[3].metadata["clock"] == "wall clock"  # no capture time stamp: wall clock
    assert got[3].time >= 0
    np.testing.assert_array_equal(got[3].image, frames[1])
