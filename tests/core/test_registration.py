"""Registration of subset pairs: sign, accuracy, dtypes, degenerate inputs, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.registration import phase_cross_correlation

from rtcorr import (
    DegenerateSubsetWarning,
    InvalidInputError,
    prepare_references,
    register,
    register_many,
)
from rtcorr.core.synthetic import Specimen, Translation

N = 64


@pytest.fixture(scope="module")
def pattern() -> np.ndarray:
    """A noise-free float speckle image, not periodic, 300 × 420 px (non-square)."""
    return Specimen((300, 420), seed=3, quantize=False).reference()


def _pairs(shifts: np.ndarray, *, seed: int = 3, noise: float = 0.0, n: int = N):
    """Subset pairs cut at fixed windows from the reference and shifted renderings."""
    refs, curs = [], []
    base = Specimen((300, 420), seed=seed, quantize=False, noise=noise)
    reference = base.reference()
    for k, (u, v) in enumerate(shifts):
        moved = Specimen(
            (300, 420), seed=seed, quantize=False, noise=noise, motions=[Translation(u=u, v=v)]
        )
        current = moved.frame(k + 1)
        y0, x0 = 60 + (k % 3) * 60, 60 + (k % 5) * 60
        refs.append(reference[y0 : y0 + n, x0 : x0 + n])
        curs.append(current[y0 : y0 + n, x0 : x0 + n])
    return np.array(refs), np.array(curs)


def test_sign_and_axes_follow_design(pattern: np.ndarray) -> None:
    # current(x + u, y + v) = reference(x, y) with u = 3 columns right, v = -2 rows.
    reference = pattern[100:164, 100:164]
    current = pattern[102:166, 97:161]
    result = register(reference, current)
    assert result.u == pytest.approx(3.0, abs=0.02)
    assert result.v == pytest.approx(-2.0, abs=0.02)
    assert result.quality > 0.9


def test_integer_shifts_of_periodic_images_match_scikit_image() -> None:
    # Where the plain method is exact (integer shifts of a periodic image) scikit-image
    # is an oracle; it returns (row, col) of the opposite sign.
    rng = np.random.default_rng(0)
    image = rng.normal(size=(48, 80))
    for dy, dx in [(0, 0), (3, -5), (-7, 11), (10, 2)]:
        shifted = np.roll(image, (dy, dx), axis=(0, 1))
        oracle, _, _ = phase_cross_correlation(image, shifted, normalization=None)
        ours = register(image, shifted, window=None)
        assert (ours.v, ours.u) == (-oracle[0], -oracle[1])
        assert (ours.u, ours.v) == (dx, dy)


def test_register_many_beats_windowed_scikit_image_on_isolated_pairs() -> None:
    rng = np.random.default_rng(1)
    shifts = rng.uniform(-2, 2, (24, 2))
    refs, curs = _pairs(shifts)
    result = register_many(refs, curs, upsample=1000)
    ours = np.sqrt(np.mean((result.u - shifts[:, 0]) ** 2 + (result.v - shifts[:, 1]) ** 2))

    window = np.outer(np.hanning(N), np.hanning(N))
    errors = []
    for ref, cur, (u, v) in zip(refs, curs, shifts, strict=True):
        a, b = (ref - ref.mean()) * window, (cur - cur.mean()) * window
        shift, _, _ = phase_cross_correlation(a, b, upsample_factor=1000, normalization=None)
        errors.append((-shift[1] - u) ** 2 + (-shift[0] - v) ** 2)
    windowed_skimage = np.sqrt(np.mean(errors))
    assert ours < windowed_skimage / 10
    assert ours < 0.005


def test_plain_method_is_biased_towards_zero() -> None:
    # window=None is the plain method; it must show the bias the module docstring
    # describes, or the comparison above means nothing.
    shifts = np.array([[1.5, 0.0], [0.0, -1.5], [1.8, 1.8]])
    refs, curs = _pairs(shifts)
    plain = register_many(refs, curs, window=None)
    measured = np.stack([plain.u, plain.v], axis=1)[shifts != 0]
    true = shifts[shifts != 0]
    assert np.all(np.abs(measured) < np.abs(true))
    assert np.max(np.abs(measured - true)) > 0.05


def test_iterations_reduce_the_error() -> None:
    rng = np.random.default_rng(2)
    shifts = rng.uniform(-2, 2, (12, 2))
    refs, curs = _pairs(shifts)
    errors = []
    for iterations in (0, 1, 2):
        r = register_many(refs, curs, upsample=1000, iterations=iterations)
        errors.append(np.sqrt(np.mean((r.u - shifts[:, 0]) ** 2 + (r.v - shifts[:, 1]) ** 2)))
    assert errors[0] > 5 * errors[1] > 5 * errors[2] * 0.9


@pytest.mark.parametrize("upsample", [1, 2, 10, 100, 1000])
def test_results_lie_on_the_upsampling_grid(upsample: int) -> None:
    refs, curs = _pairs(np.array([[0.537, -1.213], [1.01, 0.49]]))
    result = register_many(refs, curs, upsample=upsample)
    for value in np.concatenate([result.u, result.v]).astype(np.float64):
        assert value * upsample == pytest.approx(round(value * upsample), abs=1e-3)
    if upsample >= 10:
        assert result.u[0] == pytest.approx(0.537, abs=1.0 / upsample)


@pytest.mark.parametrize(
    ("dtype", "expected"),
    [
        (np.uint8, np.float32),
        (np.uint16, np.float32),
        (np.int16, np.float32),
        (np.float32, np.float32),
        (np.int32, np.float64),
        (np.float64, np.float64),
    ],
)
def test_dtypes(dtype: type, expected: type) -> None:
    specimen = Specimen((200, 240), seed=5, bit_depth=8)
    moved = Specimen((200, 240), seed=5, bit_depth=8, motions=[Translation(u=0.75, v=-1.25)])
    ref = specimen.reference()[60:124, 60:124].astype(dtype)
    cur = moved.frame(1)[60:124, 60:124].astype(dtype)
    result = register_many(ref[None], cur[None])
    assert result.u.dtype == expected
    assert result.quality.dtype == expected
    assert float(result.u[0]) == pytest.approx(0.75, abs=0.02)
    assert float(result.v[0]) == pytest.approx(-1.25, abs=0.02)


def test_prepared_references_give_the_same_result() -> None:
    rng = np.random.default_rng(4)
    shifts = rng.uniform(-1.5, 1.5, (6, 2))
    refs, curs = _pairs(shifts)
    prepared = prepare_references(refs)
    assert len(prepared) == 6
    direct = register_many(refs, curs)
    reused = register_many(prepared, curs)
    np.testing.assert_array_equal(direct.u, reused.u)
    np.testing.assert_array_equal(direct.v, reused.v)


def test_degenerate_subsets_give_nan_and_a_warning(pattern: np.ndarray) -> None:
    good = pattern[:64, :64]
    flat = np.full((64, 64), 117.0)
    saturated = np.clip(good * 4, 0, 255)
    nan = good.copy()
    nan[10, 10] = np.nan
    refs = np.stack([good, flat, good, good])
    curs = np.stack([good, good, np.full((64, 64), 255.0), nan])
    saturated_refs = np.stack([good, saturated])
    with pytest.warns(DegenerateSubsetWarning, match=r"3 of 4 subset pairs .*\[1, 2, 3\]"):
        result = register_many(refs, curs)
    assert result.u[0] == 0
    assert result.v[0] == 0
    assert result.quality[0] > 0.99
    assert np.isnan(result.u[1:]).all()
    assert np.isnan(result.v[1:]).all()
    assert (result.quality[1:] == 0).all()
    assert np.mean(saturated >= 255) > 0.5
    with pytest.warns(DegenerateSubsetWarning, match=r"1 of 2"):
        result = register_many(saturated_refs, saturated_refs)
    assert np.isnan(result.u[1])
    with pytest.warns(DegenerateSubsetWarning, match=r"1 of 1"):
        single = register(flat, good)
    assert np.isnan(single.u)
    assert np.isnan(single.v)
    assert single.quality == 0


def test_colour_images_are_refused_with_a_hint() -> None:
    rgb = np.zeros((64, 64, 3), dtype=np.uint8)
    with pytest.raises(InvalidInputError, match=r"colour image of shape \(64, 64, 3\).*grey"):
        register(rgb, rgb)
    with pytest.raises(InvalidInputError, match="colour subsets"):
        register_many(rgb[None], rgb[None])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"upsample": 0}, "upsample must be a positive integer, got 0"),
        ({"upsample": 2.5}, "got 2.5"),
        ({"window": "gauss"}, "window must be 'tukey', 'hann' or None, got 'gauss'"),
        ({"iterations": -1}, "iterations must be an integer >= 0"),
    ],
)
def test_bad_options_are_refused(kwargs: dict, match: str, pattern: np.ndarray) -> None:
    subset = pattern[:32, :32]
    with pytest.raises(InvalidInputError, match=match):
        register(subset, subset, **kwargs)


def test_shape_mismatch_and_complex_input_are_refused(pattern: np.ndarray) -> None:
    with pytest.raises(InvalidInputError, match=r"same shape, got \(32, 32\) and \(32, 40\)"):
        register(pattern[:32, :32], pattern[:32, :40])
    with pytest.raises(InvalidInputError, match="dtype complex128"):
        register(pattern[:32, :32].astype(complex), pattern[:32, :32])
    with pytest.raises(InvalidInputError, match=r"do not match the prepared references"):
        register_many(prepare_references(pattern[None, :32, :32]), pattern[None, :40, :40])


@settings(max_examples=25, deadline=None)
@given(
    u=st.floats(-2.0, 2.0),
    v=st.floats(-2.0, 2.0),
    rows=st.sampled_from([32, 48, 64]),
    cols=st.sampled_from([32, 48, 64]),
)
def test_a_shift_round_trips(u: float, v: float, rows: int, cols: int) -> None:
    # Forward and backward registrations of the same pair cancel, and both find the shift.
    base = Specimen((160, 200), seed=11, quantize=False)
    moved = Specimen((160, 200), seed=11, quantize=False, motions=[Translation(u=u, v=v)])
    ref = base.reference()[50 : 50 + rows, 60 : 60 + cols]
    cur = moved.frame(1)[50 : 50 + rows, 60 : 60 + cols]
    forward = register(ref, cur, upsample=1000)
    backward = register(cur, ref, upsample=1000)
    assert forward.u == pytest.approx(u, abs=0.02)
    assert forward.v == pytest.approx(v, abs=0.02)
    assert forward.u + backward.u == pytest.approx(0.0, abs=0.01)
    assert forward.v + backward.v == pytest.approx(0.0, abs=0.01)
