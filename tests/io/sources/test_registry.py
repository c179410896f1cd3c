"""Choosing a format, refusing clearly, importing lightly, and replaying in real time."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError, RtcorrError
from rtcorr.io.sources import (
    FORMATS,
    Frame,
    FrameSequence,
    FrameSource,
    ImageFolder,
    MissingDependencyError,
    SourceNotFoundError,
    SyntheticSource,
    UnsupportedSourceError,
    open_source,
    realtime,
)

HEAVY = ("tifffile", "PIL", "av", "pyMRAW", "cv2", "pims", "numba")


def test_public_names() -> None:
    import rtcorr.io.sources as sources

    for name in (
        "Frame",
        "FrameSource",
        "FrameSequence",
        "open_source",
        "realtime",
        "UnsupportedSourceError",
        "FORMATS",
    ):
        assert name in sources.__all__
    assert issubclass(UnsupportedSourceError, InvalidInputError)
    assert issubclass(UnsupportedSourceError, RtcorrError)
    assert issubclass(SourceNotFoundError, FileNotFoundError)
    assert issubclass(MissingDependencyError, ImportError)
    assert issubclass(FrameSequence, FrameSource)


def test_formats_declare_what_they_read() -> None:
    names = [cls.format_name for cls in FORMATS]
    assert names == [
        "synthetic",
        "opencv",
        "pylon",
        "genicam",
        "picamera2",
        "photron",
        "cine",
        "tiff",
        "video",
        "images",
    ]
    for cls in FORMATS:
        assert cls.extensions or cls.schemes
        assert all(e.startswith(".") and e == e.lower() for e in cls.extensions)


def test_import_is_light() -> None:
    code = f"import sys, rtcorr.io.sources; print([m for m in {HEAVY!r} if m in sys.modules])"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_unknown_file_lists_every_format_and_reason(tmp_path: Path) -> None:
    path = tmp_path / "notes.xyz"
    path.write_text("not a recording")
    with pytest.raises(UnsupportedSourceError) as info:
        open_source(path)
    message = str(info.value)
    assert str(path) in message
    for cls in FORMATS:
        assert f"- {cls.format_name} (" in message
    assert "not a .cine file" in message
    assert "not a .cih/.cihx file" in message
    assert "not a synthetic: URI" in message


def test_folder_without_images_says_so(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(UnsupportedSourceError, match="folder holds no PNG/TIFF/BMP/JPEG"):
        open_source(tmp_path)


def test_missing_path_says_it_does_not_exist(tmp_path: Path) -> None:
    missing = tmp_path / "run7" / "frames"
    with pytest.raises(SourceNotFoundError, match="does not exist") as info:
        open_source(missing)
    assert str(missing) in str(info.value)
    with pytest.raises(FileNotFoundError):
        open_source(str(tmp_path / "take.cine"))


def test_glob_that_matches_nothing(tmp_path: Path) -> None:
    with pytest.raises(UnsupportedSourceError, match="matches no files"):
        open_source(str(tmp_path / "*.png"))


def test_other_camera_driver_is_declined() -> None:
    with pytest.raises(UnsupportedSourceError) as info:
        open_source("camera:sony:0")
    message = str(info.value)
    assert "camera driver 'sony' is not 'opencv'" in message
    assert "not a camera:pylon[:<serial>] URI" in message
    assert "not a camera:genicam[:<serial or index>] URI" in message


def test_empty_and_wrong_type_sources() -> None:
    with pytest.raises(InvalidInputError, match="empty"):
        open_source("  ")
    with pytest.raises(InvalidInputError, match="path, glob pattern or URI"):
        open_source(42)  # type: ignore[arg-type]


def test_unknown_option_names_the_accepted_ones(make_case: Any) -> None:
    written = make_case("png8")
    with pytest.raises(InvalidInputError, match=r"do not take the option.*fsp.*they take: fps"):
        open_source(written.source, fsp=50)


def test_options_reach_the_format(make_case: Any) -> None:
    written = make_case("png8")
    with open_source(written.source, fps=25) as source:
        assert isinstance(source, ImageFolder)
        assert source.frame_rate == 25
        assert source[2].time == pytest.approx(0.08)


def test_synthetic_options_override_the_uri() -> None:
    with open_source("synthetic:?size=32x24", frames=4, noise=0) as source:
        assert isinstance(source, FrameSequence)
        assert len(source) == 4


def test_missing_library_names_the_extra(make_case: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    written = make_case("ffv1_8")
    monkeypatch.setitem(sys.modules, "av", None)  # import av now raises ImportError
    with pytest.raises(MissingDependencyError, match=r"'av'.*pip install 'rtcorr\[io\]'"):
        open_source(written.source)
    stack = make_case("stack8")
    monkeypatch.setitem(sys.modules, "tifffile", None)
    with pytest.raises(MissingDependencyError, match=r"tifffile.*rtcorr\[io\]"):
        open_source(stack.source)


# -- realtime -----------------------------------------------------------------------------


def test_realtime_paces_at_the_frame_rate() -> None:
    with open_source("synthetic:?size=32x24&fps=100&frames=10&noise=0") as source:
        start = time.perf_counter()
        frames = list(realtime(source))
        elapsed = time.perf_counter() - start
    assert [f.index for f in frames] == list(range(10))
    assert 0.09 <= elapsed < 1.0


def test_realtime_speed_and_owned_source() -> None:
    start = time.perf_counter()
    frames = list(realtime("synthetic:?size=32x24&fps=100&frames=30&noise=0", speed=3.0))
    elapsed = time.perf_counter() - start
    assert len(frames) == 30
    assert 0.096 <= elapsed < 0.25  # 0.29 s of recording, three times as fast


def test_realtime_replays_a_stream_until_stopped() -> None:
    with open_source("synthetic:?size=32x24&fps=200&noise=0") as stream:
        iterator = realtime(stream)
        start = time.perf_counter()
        first = [next(iterator) for _ in range(5)]
        assert time.perf_counter() - start >= 0.019
        assert [f.index for f in first] == list(range(5))


def test_realtime_refuses_a_source_without_frame_rate(make_case: Any) -> None:
    written = make_case("png8")
    with open_source(written.source) as source:
        assert source.frame_rate is None
        with pytest.raises(InvalidInputError, match=r"has no frame rate.*fps=100"):
            realtime(source)
    with pytest.raises(InvalidInputError, match="speed must be a finite number > 0"):
        realtime("synthetic:", speed=0)


def test_realtime_places_unreadable_frames_by_index() -> None:
    class Gappy(FrameSequence):
        format_name = "gappy"

        def __init__(self) -> None:
            self._source = "gappy"
            self._shape = (2, 2)
            self._dtype = np.dtype(np.uint8)
            self._frame_rate = 100.0
            self._extra = {}

        @classmethod
        def probe(cls, source: str) -> str | None:
            return "test only"

        def __len__(self) -> int:
            return 5

        def _read(self, index: int) -> Frame:
            raise OSError("no data")

    start = time.perf_counter()
    frames = list(realtime(Gappy()))
    assert time.perf_counter() - start >= 0.039
    assert all(f.image is None and "no data" in (f.error or "") for f in frames)


def test_synthetic_source_is_in_the_registry() -> None:
    assert FORMATS[0] is SyntheticSource
