"""The one contract every frame source keeps, run against a recording of each format.

The recordings (conftest.py) show a specimen translated by a known 0.3 px right and 0.2 px
up per frame, at 50 fps, in every format, bit depth and colour the format supports.
"""

from __future__ import annotations

import json
import math
from itertools import islice
from typing import Any

import numpy as np
import pytest

from rtcorr.core.registration import register
from rtcorr.io.sources import (
    FORMATS,
    Frame,
    FrameSequence,
    FrameSource,
    SourceClosedError,
)

Written = Any  # conftest.Written: a recording and what reading it must give
COUNT = 6  # frames of every recording (conftest.COUNT)


def take(source: FrameSource, count: int = COUNT) -> list[Frame]:
    return list(islice(iter(source), count))


def check_image(frame: Frame, written: Written, i: int) -> None:
    assert frame.error is None, frame.error
    assert frame.image is not None
    assert frame.image.ndim == 2
    assert frame.image.dtype == written.dtype
    expected = written.frames[i]
    if written.exact:
        np.testing.assert_array_equal(frame.image, expected)
    else:
        diff = np.abs(frame.image.astype(np.float64) - expected.astype(np.float64))
        assert diff.mean() <= written.tolerance, f"frame {i}: mean |difference| {diff.mean()}"


def test_open_source_chooses_the_format(written: Written, opened: Any) -> None:
    assert opened.format_name == written.format_name
    cls = type(opened)
    assert any(issubclass(cls, f) for f in FORMATS)
    assert cls.probe(written.source) is None
    assert isinstance(opened, FrameSequence) == written.sequence


def test_shape_dtype_rate_bits(written: Written, opened: Any) -> None:
    assert opened.shape == written.shape
    assert opened.dtype == written.dtype
    assert opened.frame_rate == pytest.approx(written.frame_rate)
    assert opened.bit_depth == written.bit_depth
    if written.sequence:
        assert len(opened) == COUNT


def test_frames_are_grey_with_index_and_time(written: Written, opened: Any) -> None:
    frames = take(opened)
    assert len(frames) == COUNT
    for i, frame in enumerate(frames):
        assert frame.index == i
        assert frame.time == pytest.approx(written.times[i], abs=1e-6)
        check_image(frame, written, i)


def test_known_translation_is_measured(written: Written, opened: Any) -> None:
    """Orientation and axes survive the format: the measured motion is the written one."""
    frames = take(opened)
    last = COUNT - 1
    result = register(frames[0].image, frames[last].image)
    true_u, true_v = (last * d for d in written.shift_per_frame)
    tolerance = 0.1 if written.exact else 0.25
    assert result.u == pytest.approx(true_u, abs=tolerance)
    assert result.v == pytest.approx(true_v, abs=tolerance)


def test_get_frame_equals_iteration(written: Written, opened: Any) -> None:
    if not written.sequence:
        pytest.skip("a stream has no random access")
    iterated = list(opened)
    assert len(iterated) == COUNT
    for i in (3, 0, COUNT - 1, 1):  # out of order: random access by seeking
        frame = opened.get_frame(i)
        assert frame.index == i
        assert frame.time == iterated[i].time
        np.testing.assert_array_equal(frame.image, iterated[i].image)
        np.testing.assert_array_equal(opened[i].image, frame.image)


def test_negative_index_and_range(written: Written, opened: Any) -> None:
    if not written.sequence:
        pytest.skip("a stream has no random access")
    last = opened[-1]
    assert last.index == COUNT - 1
    np.testing.assert_array_equal(last.image, opened.get_frame(COUNT - 1).image)
    assert opened[-COUNT].index == 0
    with pytest.raises(IndexError, match=f"frame index {COUNT} is out of range"):
        opened.get_frame(COUNT)
    with pytest.raises(IndexError, match="out of range"):
        opened[-COUNT - 1]
    with pytest.raises(TypeError, match="integers or slices"):
        opened["1"]


def test_slicing_is_lazy_and_correct(
    written: Written, opened: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not written.sequence:
        pytest.skip("a stream cannot be sliced")
    reads: list[int] = []
    original = type(opened)._read

    def counting(self: Any, index: int) -> Frame:
        reads.append(index)
        return original(self, index)

    monkeypatch.setattr(type(opened), "_read", counting)
    view = opened[1:5:2]
    reversed_view = opened[::-1][1:3]
    assert reads == []  # slicing read nothing
    assert isinstance(view, FrameSequence)
    assert len(view) == 2
    assert len(reversed_view) == 2
    assert view.shape == opened.shape
    assert view.dtype == opened.dtype
    assert view.frame_rate == opened.frame_rate
    assert [f.index for f in view] == [1, 3]
    assert [f.index for f in reversed_view] == [COUNT - 2, COUNT - 3]
    assert view[-1].index == 3
    assert set(reads) == {1, 3, COUNT - 3, COUNT - 2}
    if written.exact:
        np.testing.assert_array_equal(view[0].image, written.frames[1])
    assert view[1].time == pytest.approx(written.times[3], abs=1e-6)
    assert "frames 1:5:2" in view.description
    json.dumps(view.metadata, allow_nan=False)


def test_context_manager_closes(written: Written) -> None:
    with written.open() as source:
        assert not source.closed
        first = next(iter(source))
        assert first.ok
    assert source.closed
    read = source.get_frame if isinstance(source, FrameSequence) else lambda _: next(iter(source))
    with pytest.raises(SourceClosedError, match="closed"):
        read(0)
    source.close()  # closing twice is harmless


def test_closing_the_file_closes_its_views(written: Written) -> None:
    if not written.sequence:
        pytest.skip("a stream has no views")
    source = written.open()
    view = source[1:]
    view.close()
    assert view.closed
    assert not source.closed
    assert source[1].ok
    other = source[2:]
    source.close()
    assert other.closed
    with pytest.raises(SourceClosedError):
        other.get_frame(0)


def test_description_and_metadata_are_json(written: Written, opened: Any) -> None:
    description = opened.description
    assert isinstance(description, str)
    rows, cols = written.shape
    assert f"{cols}x{rows} px" in description
    assert opened.source == written.source
    # The source as given, or for synthetic: its canonical URI with every parameter.
    assert written.source in description or opened.metadata["uri"] in description
    metadata = opened.metadata
    text = json.dumps(metadata, allow_nan=False)
    assert json.loads(text) == metadata
    assert metadata["format"] == written.format_name
    assert (metadata["rows"], metadata["cols"]) == written.shape
    assert metadata["dtype"] == str(written.dtype)
    assert metadata["frames"] == (COUNT if written.sequence else None)
    assert math.isclose(metadata["frame_rate"], written.frame_rate or math.nan)
    assert repr(opened).startswith("<")


def test_frame_metadata_is_json(opened: Any) -> None:
    for frame in take(opened, 2):
        json.dumps(dict(frame.metadata), allow_nan=False)
        assert repr(frame).startswith(f"Frame(index={frame.index}")
