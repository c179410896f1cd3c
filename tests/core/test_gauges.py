"""Points, extensometers and the scale: the formulas of DESIGN.md."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtcorr import Extensometer, InvalidInputError, Point, Scale
from rtcorr.core.gauges import extensometer_readings


def test_extensometer_formulas() -> None:
    a = np.array([[100.0, 200.0]])
    b = np.array([[400.0, 200.0]])
    da = np.array([[1.0, 0.5]])
    db = np.array([[4.0, -0.5]])
    dx, dy, extension, strain = extensometer_readings(a, b, da, db)
    assert dx[0] == 3.0
    assert dy[0] == -1.0
    expected = math.hypot(300 + 3.0, -1.0) - 300.0
    assert extension[0] == pytest.approx(expected, rel=1e-12)
    assert strain[0] == pytest.approx(expected / 300.0, rel=1e-12)


@given(
    ax=st.floats(-500, 500),
    ay=st.floats(-500, 500),
    length=st.floats(5, 500),
    angle=st.floats(0, 2 * math.pi),
    u=st.floats(-50, 50),
    v=st.floats(-50, 50),
)
def test_a_rigid_translation_gives_zero_extension(
    ax: float, ay: float, length: float, angle: float, u: float, v: float
) -> None:
    a = np.array([[ax, ay]])
    b = a + length * np.array([[math.cos(angle), math.sin(angle)]])
    d = np.array([[u, v]])
    dx, dy, extension, strain = extensometer_readings(a, b, d, d)
    assert dx[0] == 0
    assert dy[0] == 0
    assert abs(extension[0]) < 1e-9 * max(1.0, length)
    assert abs(strain[0]) < 1e-9


@given(length=st.floats(5, 500), angle=st.floats(0, 2 * math.pi), strain=st.floats(-0.2, 0.2))
def test_a_uniform_stretch_gives_its_strain(length: float, angle: float, strain: float) -> None:
    a = np.array([[10.0, 20.0]])
    direction = np.array([[math.cos(angle), math.sin(angle)]])
    b = a + length * direction
    _, _, extension, measured = extensometer_readings(a, b, 0 * a, strain * length * direction)
    assert measured[0] == pytest.approx(strain, abs=1e-9)
    assert extension[0] == pytest.approx(strain * length, abs=1e-9 * length)


def test_scale_from_two_points() -> None:
    scale = Scale.from_points((10.0, 10.0), (10.0 + 228.9, 10.0), 10.0)
    assert scale.px_per_mm == pytest.approx(22.89)
    assert scale.to_mm(22.89) == pytest.approx(1.0)
    with pytest.raises(InvalidInputError, match="coincide"):
        Scale.from_points((1.0, 1.0), (1.0, 1.0), 5.0)
    with pytest.raises(InvalidInputError, match="length_mm must be positive, got 0"):
        Scale.from_points((1.0, 1.0), (2.0, 1.0), 0)
    with pytest.raises(InvalidInputError, match="px_per_mm must be a positive number, got -2"):
        Scale(-2)


@pytest.mark.parametrize("name", ["", "a b", "a,b", "x=1", 3])
def test_bad_names_are_refused(name: object) -> None:
    with pytest.raises(InvalidInputError, match="name must be a non-empty string"):
        Point(name, 1.0, 2.0)  # type: ignore[arg-type]


def test_bad_points_and_extensometers_are_refused() -> None:
    with pytest.raises(InvalidInputError, match="x must be a finite number, got nan"):
        Point("p", float("nan"), 2.0)
    with pytest.raises(InvalidInputError, match="two different points, got 'p' twice"):
        Extensometer("e", "p", "p")
