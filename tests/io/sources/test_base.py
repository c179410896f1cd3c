"""The pieces of the contract: Frame, grey conversion, natural order, JSON metadata."""

from __future__ import annotations

import json
import math
from datetime import datetime
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rtcorr.core.errors import InvalidInputError
from rtcorr.io.sources import Frame
from rtcorr.io.sources._base import jsonable, natural_key, to_grey


def test_frame_fields_and_repr() -> None:
    good = Frame(3, 0.5, np.zeros((2, 4), np.uint16))
    assert good.ok
    assert good.metadata == {}
    assert good.error is None
    assert repr(good) == "Frame(index=3, time=0.5, image=<2x4 uint16>)"
    bad = Frame(4, math.nan, None, {"path": "x"}, "truncated")
    assert not bad.ok
    assert "error='truncated'" in repr(bad)
    with pytest.raises(AttributeError):
        good.index = 5  # type: ignore[misc]


def test_to_grey_weights_and_orders() -> None:
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]]], dtype=np.uint8)
    assert to_grey(rgb).tolist() == [[76, 150, 29, 18]]
    assert to_grey(rgb[..., ::-1], order="bgr").tolist() == [[76, 150, 29, 18]]
    rgba = np.concatenate([rgb, np.full((1, 4, 1), 7, np.uint8)], axis=-1)
    assert to_grey(rgba).tolist() == [[76, 150, 29, 18]]
    assert to_grey(np.full((2, 2, 2), 9, np.uint16)).tolist() == [[9, 9], [9, 9]]
    assert to_grey(np.array([[True, False]])).tolist() == [[255, 0]]
    floats = to_grey(np.ones((1, 1, 3), np.float32))
    assert floats.dtype == np.float32
    assert floats[0, 0] == pytest.approx(1.0)
    with pytest.raises(InvalidInputError, match=r"shape \(2, 2, 5\)"):
        to_grey(np.zeros((2, 2, 5)))
    with pytest.raises(InvalidInputError, match="order must be"):
        to_grey(rgb, order="grb")


@given(arrays(np.uint16, (3, 4)))
def test_grey_colour_keeps_its_values(grey: np.ndarray) -> None:
    """R = G = B = g gives back g exactly, for every 16-bit value."""
    np.testing.assert_array_equal(to_grey(np.stack([grey] * 3, axis=-1)), grey)


@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=20, unique=True))
def test_natural_order_is_numeric(numbers: list[int]) -> None:
    names = [f"img_{n}.png" for n in numbers]
    assert sorted(names, key=natural_key) == [f"img_{n}.png" for n in sorted(numbers)]


def test_jsonable() -> None:
    value = {
        "a": np.float32(1.5),
        "b": (1, np.int64(2)),
        "c": math.nan,
        "d": b"cam\x00\x00",
        "e": datetime(2024, 1, 2, 3, 4, 5),
        "f": Fraction(1, 4),
        "g": Path("/x/y"),
        "h": np.arange(3),
        "i": {1: object},
    }
    out = jsonable(value)
    json.dumps(out, allow_nan=False)
    assert out["a"] == 1.5
    assert out["b"] == [1, 2]
    assert out["c"] is None
    assert out["d"] == "cam"
    assert out["e"] == "2024-01-02T03:04:05"
    assert out["f"] == 0.25
    assert out["g"] == "/x/y"
    assert out["h"] == [0, 1, 2]
    assert out["i"] == {"1": str(object)}
