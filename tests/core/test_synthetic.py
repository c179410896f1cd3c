"""Tests of the synthetic speckle specimen: exact motion, truth functions, noise, pattern."""

from __future__ import annotations

import itertools
import math
from typing import Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import erf

from rtcorr.core.synthetic import (
    CameraJitter,
    Harmonic,
    Motion,
    Specimen,
    Translation,
    UniformStrain,
    Vibration,
    render_speckles,
)

# Non-square everywhere, so that swapped axes show.
SHAPE = (60, 96)
TRUNCATE = 4.0


def continuous_reference(
    specimen: Specimen, x: np.ndarray, y: np.ndarray, *, sampling: str = "point"
) -> np.ndarray:
    """Brute force: the reference pattern of `specimen` at arbitrary points (x, y).

    Every speckle is evaluated, with the cut-off at TRUNCATE sigma that the renderer
    documents (pixel centre farther than TRUNCATE sigma from the speckle centre: nothing).
    """
    p = specimen.speckles
    x = np.asarray(x, dtype=float).reshape(-1, 1)
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    dx = x - p.x
    dy = y - p.y
    s = p.sigma
    if sampling == "area":
        k = 1.0 / (math.sqrt(2.0) * s)
        c = math.sqrt(math.pi / 2.0) * s
        gx = (erf((dx + 0.5) * k) - erf((dx - 0.5) * k)) * c
        gy = (erf((dy + 0.5) * k) - erf((dy - 0.5) * k)) * c
    else:
        gx = np.exp(-0.5 * (dx / s) ** 2)
        gy = np.exp(-0.5 * (dy / s) ** 2)
    reach = TRUNCATE * s + (0.5 if sampling == "area" else 0.0)
    gx = gx * (np.abs(dx) <= reach)
    gy = gy * (np.abs(dy) <= reach)
    background = 0.5 * specimen.max_value
    values: np.ndarray = background + np.sum(p.amplitude * gx * gy, axis=1)
    return values


def sample_pixels(shape: tuple[int, int], count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rows, cols = shape
    # Include the corners: the border pixels are where a windowing bug would show.
    r = np.concatenate([[0, 0, rows - 1, rows - 1], rng.integers(0, rows, count)])
    c = np.concatenate([[0, cols - 1, 0, cols - 1], rng.integers(0, cols, count)])
    return r, c


# --------------------------------------------------------------------------------------
# Output format
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("bit_depth", "dtype"),
    [(8, np.uint8), (10, np.uint16), (12, np.uint16), (14, np.uint16), (16, np.uint16)],
)
def test_dtype_shape_and_range_follow_the_bit_depth(bit_depth: int, dtype: type) -> None:
    specimen = Specimen((70, 130), bit_depth=bit_depth, noise=3.0)
    full = 2**bit_depth - 1
    assert specimen.bit_depth == bit_depth
    assert specimen.dtype == np.dtype(dtype)
    assert specimen.max_value == full
    for image in (specimen.reference(), specimen.frame(0), specimen.render(0.123)):
        assert image.shape == (70, 130)
        assert image.dtype == np.dtype(dtype)
        assert image.min() >= 0
        assert image.max() <= full
        # Grey levels scale with the bit depth: mid-grey and well spread.
        assert abs(image.mean() / full - 0.5) < 0.05
        assert 0.10 < image.std() / full < 0.20


def test_unquantized_output_is_float_and_not_rounded() -> None:
    specimen = Specimen(SHAPE, quantize=False)
    image = specimen.reference()
    assert specimen.dtype == np.dtype(np.float64)
    assert image.dtype == np.float64
    assert image.shape == SHAPE
    assert not np.allclose(image, np.round(image))


def test_quantized_is_the_rounded_clipped_float_image() -> None:
    exact = Specimen(SHAPE, quantize=False, contrast=0.3).reference()
    quantized = Specimen(SHAPE, contrast=0.3).reference()
    np.testing.assert_array_equal(quantized, np.clip(np.rint(exact), 0, 255).astype(np.uint8))
    assert np.any(quantized == 0)
    assert np.any(quantized == 255)


def test_non_square_shape_is_rows_then_cols() -> None:
    specimen = Specimen((50, 120))
    assert specimen.shape == (50, 120)
    assert specimen.reference().shape == (50, 120)
    assert Specimen().shape == (480, 640)
    assert Specimen().frame(0).shape == (480, 640)


def test_properties() -> None:
    specimen = Specimen(SHAPE, fps=250.0, bit_depth=12, noise=1.5, margin=10.0)
    assert specimen.fps == 250.0
    assert specimen.noise == 1.5
    assert specimen.margin == 10.0
    assert "Specimen(shape=(60, 96)" in repr(specimen)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"bit_depth": 9}, "bit_depth"),
        ({"bit_depth": True}, "bit_depth"),
        ({"seed": -1}, "seed"),
        ({"speckle_size": 0.0}, "speckle_size"),
        ({"noise": -1.0}, "noise"),
        ({"fps": 0.0}, "fps"),
        ({"margin": -5.0}, "margin"),
        ({"size_spread": 1.0}, "size_spread"),
        ({"sampling": "bilinear"}, "sampling"),
        ({"motions": [42]}, "displacement"),
    ],
)
def test_bad_options_are_refused_with_the_value(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Specimen(SHAPE, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", [(0, 10), (10,), (10, -3), (2.5, 10)])
def test_bad_shapes_are_refused(shape: object) -> None:
    with pytest.raises(ValueError, match="shape"):
        Specimen(shape)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------
# Exact motion in the images
# --------------------------------------------------------------------------------------


def test_integer_translation_shifts_the_reference_exactly() -> None:
    u, v = 3, -2
    specimen = Specimen(SHAPE, motions=[Translation(u=u, v=v)], quantize=False)
    reference = specimen.reference()
    current = specimen.frame(1)
    rows, cols = SHAPE
    # current[y + v, x + u] == reference[y, x] for every (x, y) with both inside.
    yy, xx = np.mgrid[2:rows, 0 : cols - 3]
    np.testing.assert_allclose(current[yy + v, xx + u], reference[yy, xx], rtol=0, atol=1e-9)
    # ...and it is a real shift: the wrong sign or swapped axes do not match.
    yy, xx = np.mgrid[5 : rows - 5, 5 : cols - 5]
    assert np.abs(current[yy - v, xx - u] - reference[yy, xx]).max() > 10
    assert np.abs(current[yy + u, xx + v] - reference[yy, xx]).max() > 10
    assert np.abs(current - reference).max() > 10


@settings(max_examples=15, deadline=None)
@given(u=st.integers(-12, 12), v=st.integers(-12, 12))
def test_any_integer_translation_shifts_exactly(u: int, v: int) -> None:
    shape = (40, 56)
    specimen = Specimen(shape, motions=Translation(u=u, v=v), quantize=False, seed=3)
    reference = specimen.reference()
    current = specimen.frame(1)
    rows, cols = shape
    y0, y1 = max(0, -v), min(rows, rows - v)
    x0, x1 = max(0, -u), min(cols, cols - u)
    np.testing.assert_allclose(
        current[y0 + v : y1 + v, x0 + u : x1 + u], reference[y0:y1, x0:x1], rtol=0, atol=1e-9
    )


@pytest.mark.parametrize("sampling", ["point", "area"])
def test_subpixel_translation_is_the_analytic_pattern_moved(
    sampling: Literal["point", "area"],
) -> None:
    u, v = 0.37, -0.81
    specimen = Specimen(SHAPE, motions=[Translation(u=u, v=v)], quantize=False, sampling=sampling)
    current = specimen.frame(1)
    r, c = sample_pixels(SHAPE, 60, seed=1)
    # current(x, y) = reference(x - u, y - v): the material at x - u has moved to x.
    expected = continuous_reference(specimen, c - u, r - v, sampling=sampling)
    np.testing.assert_allclose(current[r, c], expected, rtol=0, atol=1e-9)
    # The reference itself is the brute-force sum at the pixel centres.
    np.testing.assert_allclose(
        specimen.reference()[r, c],
        continuous_reference(specimen, c, r, sampling=sampling),
        rtol=0,
        atol=1e-9,
    )


def test_cut_off_changes_the_pattern_by_less_than_its_bound() -> None:
    specimen = Specimen(SHAPE, quantize=False)
    p = specimen.speckles
    r, c = sample_pixels(SHAPE, 40, seed=2)
    dx = c.reshape(-1, 1) - p.x
    dy = r.reshape(-1, 1) - p.y
    untruncated = 127.5 + np.sum(
        p.amplitude * np.exp(-0.5 * (dx / p.sigma) ** 2 - 0.5 * (dy / p.sigma) ** 2), axis=1
    )
    error = np.abs(specimen.reference()[r, c] - untruncated)
    assert error.max() < 0.1  # grey levels of 255; each cut tail is < 3.4e-4 of a peak
    assert error.max() > 0  # the cut-off is real, so the brute force above must copy it


@settings(max_examples=20, deadline=None)
@given(
    u=st.floats(-6.0, 6.0, allow_nan=False),
    v=st.floats(-6.0, 6.0, allow_nan=False),
)
def test_any_subpixel_translation_is_exact(u: float, v: float) -> None:
    specimen = Specimen((32, 44), motions=[Translation(u=u, v=v)], quantize=False, seed=5)
    current = specimen.frame(1)
    r, c = sample_pixels((32, 44), 20, seed=0)
    expected = continuous_reference(specimen, c - u, r - v)
    np.testing.assert_allclose(current[r, c], expected, rtol=0, atol=1e-9)


def test_whole_pixel_steps_between_subpixel_offsets_are_exact_shifts() -> None:
    a = Specimen(SHAPE, motions=[Translation(u=0.37, v=0.2)], quantize=False).frame(1)
    b = Specimen(SHAPE, motions=[Translation(u=1.37, v=2.2)], quantize=False).frame(1)
    np.testing.assert_allclose(b[2:, 1:], a[:-2, :-1], rtol=0, atol=1e-9)


def test_velocity_moves_the_pattern_in_time() -> None:
    specimen = Specimen(SHAPE, motions=[Translation(velocity_u=50.0)], quantize=False, fps=100)
    # Frame 4 is t = 0.04 s: u = 2 px exactly.
    np.testing.assert_allclose(
        specimen.frame(4)[:, 2:], specimen.reference()[:, :-2], rtol=0, atol=1e-9
    )


def test_uniform_strain_renders_the_exact_mapped_pattern() -> None:
    exx, eyy = 0.02, -0.015
    specimen = Specimen(SHAPE, motions=[UniformStrain(exx=exx, eyy=eyy)], quantize=False)
    current = specimen.frame(1)
    rows, cols = SHAPE
    cx, cy = (cols - 1) / 2, (rows - 1) / 2
    r, c = sample_pixels(SHAPE, 60, seed=3)
    # The pixel (c, r) of the current image shows the material point that was at
    # cx + (c - cx) / (1 + exx), cy + (r - cy) / (1 + eyy): the inverse of the strain.
    x_ref = cx + (c - cx) / (1 + exx)
    y_ref = cy + (r - cy) / (1 + eyy)
    expected = continuous_reference(specimen, x_ref, y_ref)
    np.testing.assert_allclose(current[r, c], expected, rtol=0, atol=1e-9)
    # The speckles are stretched, not only moved: moving them alone does not match.
    p = specimen.speckles
    moved = render_speckles(
        SHAPE, p.x + exx * (p.x - cx), p.y + eyy * (p.y - cy), p.sigma, p.sigma, p.amplitude
    )
    assert np.abs(moved + 127.5 - current).max() > 1.0
    # Consistency with the truth function: x_ref + u(x_ref) lands on the pixel.
    u, v = specimen.displacement(x_ref, y_ref, 1 / specimen.fps)
    np.testing.assert_allclose(x_ref + u, c, atol=1e-12)
    np.testing.assert_allclose(y_ref + v, r, atol=1e-12)


def test_empty_pattern_is_the_background() -> None:
    specimen = Specimen(SHAPE, motions=[UniformStrain(exx=0.5)], quantize=False, density=0.0)
    assert specimen.speckles.x.size == 0
    np.testing.assert_array_equal(specimen.frame(0), 127.5)


def test_folding_motion_is_refused() -> None:
    specimen = Specimen(SHAPE, motions=[UniformStrain(exx=-1.5)])
    with pytest.raises(ValueError, match="folds"):
        specimen.frame(1)


def test_harmonic_and_jitter_frames_are_their_translation() -> None:
    for motion in (Harmonic(amplitude_u=2.5, amplitude_v=-1.2, frequency=3.0), CameraJitter()):
        specimen = Specimen(SHAPE, motions=[motion], quantize=False, fps=50.0)
        t = 7 / 50.0
        u, v = specimen.displacement(0.0, 0.0, t)
        r, c = sample_pixels(SHAPE, 30, seed=4)
        expected = continuous_reference(specimen, c - u, r - v)
        np.testing.assert_allclose(specimen.frame(7)[r, c], expected, rtol=0, atol=1e-9)


def test_vibration_frames_move_each_speckle_by_its_local_displacement() -> None:
    motion = Vibration(amplitude=2.0, frequency=5.0, mode=2)
    specimen = Specimen(SHAPE, motions=[motion], quantize=False)
    p = specimen.speckles
    t = 0.05  # sin(2π 5 0.05) = 1: full amplitude
    # Bending (axis v) has no ∂u/∂x and no ∂v/∂y: the speckles move and keep their size.
    _, dv = specimen.displacement(p.x, p.y, t)
    assert np.abs(dv).max() == pytest.approx(2.0, abs=0.01)
    r, c = sample_pixels(SHAPE, 60, seed=5)
    dx = c.reshape(-1, 1) - p.x
    dy = r.reshape(-1, 1) - (p.y + dv)
    inside = (np.abs(dx) <= TRUNCATE * p.sigma) & (np.abs(dy) <= TRUNCATE * p.sigma)
    g = np.exp(-0.5 * (dx / p.sigma) ** 2 - 0.5 * (dy / p.sigma) ** 2) * inside
    expected = 127.5 + np.sum(p.amplitude * g, axis=1)
    np.testing.assert_allclose(specimen.render(t)[r, c], expected, rtol=0, atol=1e-9)
    # At t = 0 the beam is straight: the image is the reference.
    np.testing.assert_allclose(specimen.render(0.0), specimen.reference(), rtol=0, atol=1e-9)


def test_margin_brings_new_pattern_in() -> None:
    shift = Translation(u=40.0)
    covered = Specimen(SHAPE, motions=[shift], margin=64.0).frame(1)
    bare = Specimen(SHAPE, motions=[shift], margin=0.0).frame(1)
    # The left 40 columns show material from the margin: pattern, not an empty border.
    assert covered[:, :30].std() > 20
    assert bare[:, :30].std() < 2
    assert abs(float(bare[:, :30].mean()) - 127.5) < 1


# --------------------------------------------------------------------------------------
# Truth functions
# --------------------------------------------------------------------------------------


def test_translation_truth() -> None:
    motion = Translation(u=1.5, v=-0.25, velocity_u=2.0, velocity_v=-4.0)
    x = np.array([[0.0, 10.0, 20.0]])
    y = np.array([[5.0], [7.0]])
    u, v = motion.displacement(x, y, 0.5)
    assert u.shape == v.shape == (2, 3)
    np.testing.assert_allclose(u, 2.5)
    np.testing.assert_allclose(v, -2.25)
    # At rest at t = 0 (frame 0, the reference); the offset is there at any t > 0.
    u0, v0 = motion.displacement(3.0, 4.0, 0.0)
    assert isinstance(u0, np.ndarray)
    assert (float(u0), float(v0)) == (0.0, 0.0)
    u1, v1 = motion.displacement(3.0, 4.0, 1e-9)
    assert (float(u1), float(v1)) == pytest.approx((1.5, -0.25))


def test_harmonic_truth_is_eq_6_6() -> None:
    t = np.linspace(0.0, 100.0, 7)
    u, v = Harmonic(amplitude_u=0.5, amplitude_v=0.93, frequency=0.017).displacement(0, 0, t)
    np.testing.assert_allclose(u, 0.5 * np.sin(2 * np.pi * 0.017 * t))
    np.testing.assert_allclose(v, 0.93 * np.sin(2 * np.pi * 0.017 * t))
    # With a phase, counted from its state at t = 0: it starts at rest.
    motion = Harmonic(amplitude_u=0.5, amplitude_v=0.93, frequency=0.017, phase=0.3)
    u, v = motion.displacement(0.0, 0.0, t)
    np.testing.assert_allclose(u, 0.5 * (np.sin(2 * np.pi * 0.017 * t + 0.3) - np.sin(0.3)))
    np.testing.assert_allclose(v, 0.93 * (np.sin(2 * np.pi * 0.017 * t + 0.3) - np.sin(0.3)))
    # The same for every point.
    u2, _ = motion.displacement(np.arange(5.0), 3.0, 12.0)
    np.testing.assert_allclose(u2, 0.5 * (np.sin(2 * np.pi * 0.017 * 12.0 + 0.3) - np.sin(0.3)))


def test_uniform_strain_truth() -> None:
    motion = UniformStrain(exx=0.01, eyy=-0.02, exx_rate=0.001, eyy_rate=0.002, centre=(10, 20))
    x = np.array([0.0, 10.0, 110.0])
    y = np.array([20.0, 70.0, -30.0])
    u, v = motion.displacement(x, y, 2.0)
    np.testing.assert_allclose(u, 0.012 * (x - 10))
    np.testing.assert_allclose(v, -0.016 * (y - 20))


def test_uniform_strain_centre_defaults_to_the_frame_centre() -> None:
    rows, cols = SHAPE
    with pytest.raises(ValueError, match="centre"):
        UniformStrain(exx=0.01).displacement(0.0, 0.0, 0.0)
    specimen = Specimen(SHAPE, motions=[UniformStrain(exx=0.01, eyy=0.03)])
    (motion,) = specimen.motions
    assert isinstance(motion, UniformStrain)
    assert motion.centre == ((cols - 1) / 2, (rows - 1) / 2)
    u, v = specimen.displacement([0.0, (cols - 1) / 2], [0.0, (rows - 1) / 2], 0.01)
    np.testing.assert_allclose(u, [-0.01 * (cols - 1) / 2, 0.0], atol=1e-15)
    np.testing.assert_allclose(v, [-0.03 * (rows - 1) / 2, 0.0], atol=1e-15)
    # An explicit centre is kept.
    kept = UniformStrain(exx=0.01, centre=(1.0, 2.0))
    assert kept.resolve(SHAPE) is kept


@pytest.mark.parametrize("axis", ["u", "v"])
def test_vibration_truth(axis: Literal["u", "v"]) -> None:
    motion = Vibration(amplitude=1.5, frequency=12.0, mode=3, axis=axis, length=200.0)
    x = np.linspace(0, 200, 11)
    t = 0.013
    u, v = motion.displacement(x, 5.0, t)
    expected = 1.5 * np.sin(3 * np.pi * x / 200.0) * np.sin(2 * np.pi * 12.0 * t)
    along, other = (u, v) if axis == "u" else (v, u)
    np.testing.assert_allclose(along, expected, atol=1e-15)
    np.testing.assert_array_equal(other, 0.0)
    np.testing.assert_allclose(motion.mode_shape(x), np.sin(3 * np.pi * x / 200.0))


def test_vibration_length_defaults_to_the_frame_width() -> None:
    _, cols = SHAPE
    with pytest.raises(ValueError, match="length"):
        Vibration().displacement(0.0, 0.0, 0.0)
    specimen = Specimen(SHAPE, motions=[Vibration(amplitude=2.0, frequency=10.0, mode=1)])
    (motion,) = specimen.motions
    assert isinstance(motion, Vibration)
    assert motion.length == cols - 1
    # Supports at the first and last pixel columns, the antinode in the middle.
    _, v = specimen.displacement([0.0, cols - 1.0, (cols - 1) / 2], 10.0, 0.025)
    np.testing.assert_allclose(v, [0.0, 0.0, 2.0], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"axis": "w"}, "axis"),
        ({"mode": 0}, "mode"),
        ({"mode": 1.5}, "mode"),
        ({"length": -1}, "length"),
    ],
)
def test_vibration_refuses_bad_parameters(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Vibration(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "motion",
    [
        Translation(u=1.5, v=-0.25, velocity_u=2.0),
        Harmonic(amplitude_u=2.0, amplitude_v=-1.0, frequency=3.0, phase=1.1),
        UniformStrain(exx=0.02, eyy=-0.01, exx_rate=0.1),
        Vibration(amplitude=2.0, frequency=5.0, mode=2, phase=0.7),
        CameraJitter(amplitude=1.0, seed=3),
    ],
    ids=lambda motion: type(motion).__name__,
)
def test_every_motion_starts_at_rest_in_frame_0(motion: Motion) -> None:
    # Frame 0 is the reference state, as rtcorr measure takes it; frame 1 has moved.
    specimen = Specimen(SHAPE, motions=[motion], quantize=False)
    p = specimen.speckles
    u, v = specimen.displacement(p.x, p.y, 0.0)
    np.testing.assert_allclose(u, 0.0, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(specimen.frame(0), specimen.reference(), rtol=0, atol=1e-9)
    u, v = specimen.displacement(p.x, p.y, 1 / specimen.fps)
    assert np.abs(u).max() + np.abs(v).max() > 0.01
    assert np.abs(specimen.frame(1) - specimen.reference()).max() > 1.0


def test_superposed_motions_add() -> None:
    motions: list[Motion] = [
        Translation(u=1.0, v=2.0),
        Harmonic(amplitude_u=0.5, frequency=2.0),
        UniformStrain(exx=0.01, centre=(0.0, 0.0)),
    ]
    specimen = Specimen(SHAPE, motions=motions)
    x, y, t = np.array([3.0, 40.0]), np.array([7.0, 30.0]), 0.1
    u, v = specimen.displacement(x, y, t)
    expected_u = 1.0 + 0.5 * np.sin(2 * np.pi * 2.0 * t) + 0.01 * x
    np.testing.assert_allclose(u, expected_u)
    np.testing.assert_allclose(v, 2.0)
    assert isinstance(motions[0], Motion)


def test_jitter_is_deterministic_rigid_smooth_and_has_the_rms() -> None:
    jitter = CameraJitter(amplitude=0.8, seed=11)
    t = np.arange(0.0, 400.0, 1e-3)
    u, v = jitter.displacement(0.0, 0.0, t)
    # Deterministic in t and in the seed.
    u2, v2 = CameraJitter(amplitude=0.8, seed=11).displacement(0.0, 0.0, t[:1000])
    np.testing.assert_array_equal(u[:1000], u2)
    np.testing.assert_array_equal(v[:1000], v2)
    u3, _ = CameraJitter(amplitude=0.8, seed=12).displacement(0.0, 0.0, t[:1000])
    assert np.abs(u3 - u2).max() > 0.1
    # The requested RMS on each axis, zero mean, u and v different.
    assert np.sqrt(np.mean(u**2)) == pytest.approx(0.8, rel=0.05)
    assert np.sqrt(np.mean(v**2)) == pytest.approx(0.8, rel=0.05)
    assert abs(np.mean(u)) < 0.05
    assert np.abs(u - v).max() > 0.1
    # Random-looking but smooth: bounded by the highest frequency, 30 Hz.
    # Σ|a_i| <= amplitude sqrt(2 n) for n sinusoids of RMS amplitude.
    peak = 0.8 * math.sqrt(2 * 5)
    assert np.abs(u).max() <= peak
    assert np.abs(np.diff(u)).max() / 1e-3 < peak * 2 * np.pi * 30
    assert np.abs(np.diff(u, 2)).max() / 1e-6 < peak * (2 * np.pi * 30) ** 2
    # ...and not slower than the lowest frequency, 1 Hz: it changes within a second.
    assert np.ptp(u[:1000]) > 0.1
    # The same for every point.
    ux, vx = jitter.displacement(np.arange(10.0), np.arange(10.0), 1.234)
    np.testing.assert_array_equal(ux, ux[0])
    np.testing.assert_array_equal(vx, vx[0])
    assert ux.shape == (10,)


def test_jitter_refuses_bad_parameters() -> None:
    with pytest.raises(ValueError, match="amplitude"):
        CameraJitter(amplitude=-1.0)
    with pytest.raises(ValueError, match="frequency_range"):
        CameraJitter(frequency_range=(10.0, 1.0))
    with pytest.raises(ValueError, match="components"):
        CameraJitter(components=0)


# --------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------


def test_noise_is_reproducible_per_index_and_independent_between_images() -> None:
    specimen = Specimen(SHAPE, noise=2.0)
    np.testing.assert_array_equal(specimen.frame(3), specimen.frame(3))
    np.testing.assert_array_equal(specimen.frame(3), specimen.render(3 / specimen.fps, index=3))
    np.testing.assert_array_equal(specimen.render(0.5), specimen.render(0.5))
    # A new specimen with the same seed gives the same images.
    np.testing.assert_array_equal(Specimen(SHAPE, noise=2.0).frame(3), specimen.frame(3))
    # Without motion all images show the same pattern; only the noise differs.
    images = [specimen.frame(0), specimen.frame(1), specimen.reference(), specimen.render(0.0)]
    for a, b in itertools.combinations(images, 2):
        assert np.any(a != b)


def test_noise_has_the_requested_sigma_and_keeps_the_pattern() -> None:
    sigma = 2.0
    clean = Specimen((120, 160), quantize=False)
    noisy = Specimen((120, 160), quantize=False, noise=sigma)
    np.testing.assert_array_equal(clean.speckles.x, noisy.speckles.x)
    for a, b in [(noisy.frame(0), clean.frame(0)), (noisy.reference(), clean.reference())]:
        diff = a - b
        assert diff.std() == pytest.approx(sigma, rel=0.03)
        assert abs(diff.mean()) < 0.05
    # Frame and reference noise are uncorrelated.
    n0 = noisy.frame(0) - clean.frame(0)
    nr = noisy.reference() - clean.reference()
    assert abs(np.corrcoef(n0.ravel(), nr.ravel())[0, 1]) < 0.03


def test_noise_is_in_grey_levels_of_the_output_bit_depth() -> None:
    clean = Specimen((100, 140), bit_depth=12, quantize=False).frame(0)
    noisy = Specimen((100, 140), bit_depth=12, noise=8.0).frame(0).astype(float)
    unclipped = (noisy > 0) & (noisy < 4095)
    assert np.mean(unclipped) > 0.99
    # Rounding adds 1/12 of a level² to the variance.
    expected = math.sqrt(8.0**2 + 1 / 12)
    assert (noisy - clean)[unclipped].std() == pytest.approx(expected, rel=0.03)


# --------------------------------------------------------------------------------------
# Pattern quality
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("bit_depth", [8, 12])
def test_default_pattern_is_a_good_dic_pattern(bit_depth: int) -> None:
    specimen = Specimen(bit_depth=bit_depth)
    image = specimen.reference()
    full = specimen.max_value
    grey = image.astype(float) * (255 / full)
    gy, gx = np.gradient(grey)
    mig = np.mean(np.hypot(gx, gy))
    assert mig > 8  # grey levels of 8 bits per px; a blank image has 0
    clipped = np.mean((image == 0) | (image == full))
    assert clipped < 0.01
    assert grey.std() == pytest.approx(0.15 * 255, rel=0.1)
    hist = np.bincount(np.round(grey).astype(int).ravel(), minlength=256) / grey.size
    p = hist[hist > 0]
    assert -(p * np.log2(p)).sum() > 6.5  # Shannon entropy in bits
    # No empty patches: every 16 x 16 block has texture.
    blocks = grey[:480, :640].reshape(30, 16, 40, 16).std(axis=(1, 3))
    assert blocks.min() > 10


def test_seed_changes_the_pattern() -> None:
    a = Specimen(SHAPE, seed=1).reference()
    b = Specimen(SHAPE, seed=2).reference()
    assert np.mean(a != b) > 0.9


def test_pattern_is_isotropic() -> None:
    grey = Specimen(quantize=False).reference()
    gy, gx = np.gradient(grey)
    assert np.mean(np.abs(gx)) == pytest.approx(np.mean(np.abs(gy)), rel=0.05)


# --------------------------------------------------------------------------------------
# Frames and render_speckles
# --------------------------------------------------------------------------------------


def test_frames_iterates_finitely_or_forever() -> None:
    specimen = Specimen(SHAPE, motions=[Translation(velocity_u=10.0)], noise=1.0)
    frames = list(specimen.frames(3, start=2))
    assert len(frames) == 3
    for i, image in zip(range(2, 5), frames, strict=True):
        np.testing.assert_array_equal(image, specimen.frame(i))
    endless = specimen.frames()
    first = list(itertools.islice(endless, 4))
    assert len(first) == 4
    np.testing.assert_array_equal(first[3], specimen.frame(3))
    np.testing.assert_array_equal(next(endless), specimen.frame(4))
    assert list(specimen.frames(0)) == []


def test_frame_is_render_at_index_over_fps() -> None:
    specimen = Specimen(SHAPE, motions=[Harmonic(amplitude_u=3.0, frequency=2.0)], fps=40.0)
    np.testing.assert_array_equal(specimen.frame(5), specimen.render(5 / 40.0, index=5))
    with pytest.raises(ValueError, match="index"):
        specimen.render(0.0, index=-1)


def test_render_speckles_single_speckle_is_a_sampled_gaussian() -> None:
    image = render_speckles((30, 50), [20.3], [11.6], [2.0], [1.5], [10.0])
    yy, xx = np.mgrid[0:30, 0:50]
    expected = 10.0 * np.exp(-0.5 * ((xx - 20.3) / 2.0) ** 2 - 0.5 * ((yy - 11.6) / 1.5) ** 2)
    expected *= (np.abs(xx - 20.3) <= 8.0) & (np.abs(yy - 11.6) <= 6.0)
    np.testing.assert_allclose(image, expected, rtol=0, atol=1e-12)
    # The cut-off belongs to each speckle: a large speckle elsewhere (a larger window for
    # all) does not change this one.
    both = render_speckles((30, 50), [20.3, -200.0], [11.6, 0.0], [2.0, 9.0], [1.5, 9.0], 10.0)
    np.testing.assert_allclose(both, expected, rtol=0, atol=1e-12)


def test_render_speckles_area_sampling_integrates_exactly() -> None:
    image = render_speckles((20, 30), [14.2], [9.7], [0.6], [0.6], [1.0], sampling="area")
    # A narrow speckle: the pixel means add up to its integral 2π σ², less the tails
    # beyond the cut-off at 4 σ (6e-5 on each axis).
    assert image.sum() == pytest.approx(2 * np.pi * 0.36, rel=2e-4)
    wide = render_speckles(
        (20, 30), [14.2], [9.7], [0.6], [0.6], [1.0], sampling="area", truncate=8.0
    )
    assert wide.sum() == pytest.approx(2 * np.pi * 0.36, rel=1e-12)
    point = render_speckles((20, 30), [14.2], [9.7], [0.6], [0.6], [1.0])
    assert image.max() < point.max()


def test_render_speckles_edge_cases() -> None:
    np.testing.assert_array_equal(render_speckles((4, 5), [], [], [], [], []), np.zeros((4, 5)))
    far = render_speckles((4, 5), [100.0], [100.0], [1.0], [1.0], [1.0])
    np.testing.assert_array_equal(far, 0.0)
    with pytest.raises(ValueError, match="sigma"):
        render_speckles((4, 5), [1.0], [1.0], [0.0], [1.0], [1.0])
    with pytest.raises(ValueError, match="one value per speckle"):
        render_speckles((4, 5), [1.0, 2.0], [1.0, 2.0, 3.0], 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        render_speckles((4, 5), [np.nan], [1.0], [1.0], [1.0], [1.0])
