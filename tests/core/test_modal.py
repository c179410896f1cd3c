"""Output-only modal identification: PSD, FDD and peak picking on known signals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal as sps

from rtcorr.core.errors import InvalidInputError
from rtcorr.core.modal import (
    Mode,
    cross_spectral_matrix,
    displacement_psd,
    fdd,
    mac,
    pick_modes,
    real_shape,
)

RATE = 200.0
X = np.linspace(0.05, 0.95, 9)


def _beam(samples: int = 400, noise: float = 0.01, seed: int = 0) -> np.ndarray:
    t = np.arange(samples) / RATE
    rng = np.random.default_rng(seed)
    clean = np.sin(np.pi * X)[:, None] * np.sin(2 * np.pi * 12.0 * t) + 0.4 * np.sin(2 * np.pi * X)[
        :, None
    ] * np.sin(2 * np.pi * 31.0 * t + 0.3)
    return clean + noise * rng.standard_normal(clean.shape)


def test_psd_is_welch_averaged_over_points() -> None:
    signals = _beam()
    freqs, psd = displacement_psd(signals, RATE, nperseg=128)
    _, each = sps.welch(signals, fs=RATE, window="hann", nperseg=128, detrend="linear")
    np.testing.assert_allclose(psd, each.mean(axis=0))
    assert freqs[-1] == pytest.approx(RATE / 2)


def test_cross_spectral_matrix_is_hermitian_with_psd_diagonal() -> None:
    signals = _beam(samples=256)
    freqs, g = cross_spectral_matrix(signals, RATE)
    assert g.shape == (freqs.size, X.size, X.size)
    np.testing.assert_allclose(g, np.conj(np.swapaxes(g, 1, 2)), atol=1e-15)
    _, each = sps.welch(signals, fs=RATE, window="hann", nperseg=128, detrend="linear")
    np.testing.assert_allclose(np.real(np.einsum("fkk->kf", g)), each, rtol=1e-10)


def test_fdd_finds_two_modes_their_shapes_and_nothing_else() -> None:
    freqs, s, u = fdd(_beam(), RATE)
    assert s.shape == (freqs.size, X.size)
    assert np.all(np.diff(s, axis=1) <= 1e-18)  # largest first
    modes = pick_modes(freqs, s[:, 0], vectors=u[:, :, 0])
    assert [m.frequency_hz for m in modes] == pytest.approx([12.0, 31.0], rel=0.01)
    assert mac(modes[0].shape, np.sin(np.pi * X)) > 0.99
    assert mac(modes[1].shape, np.sin(2 * np.pi * X)) > 0.99
    for mode in modes:
        assert np.max(np.abs(mode.shape)) == pytest.approx(1.0)
        assert mode.shape[np.argmax(np.abs(mode.shape))] == 1.0
        assert mode.collinearity > 0.99
        assert math.isnan(mode.damping)  # undamped: no wider than the window


def test_no_side_lobes_with_a_long_record_and_a_strong_peak() -> None:
    # A strong tone over a low noise floor: the Hann side lobes stand well above the floor
    # but are skirt bumps, not modes.
    t = np.arange(4000) / RATE
    rng = np.random.default_rng(1)
    tone = 100.0 * np.sin(2 * np.pi * 23.37 * t)
    signals = np.outer(np.sin(np.pi * X), tone) + 1e-3 * rng.standard_normal((X.size, t.size))
    freqs, s, u = fdd(signals, RATE, nperseg=512)
    modes = pick_modes(freqs, s[:, 0], vectors=u[:, :, 0])
    assert len(modes) == 1
    assert modes[0].frequency_hz == pytest.approx(23.37, rel=0.002)


def test_pure_noise_gives_no_mode() -> None:
    rng = np.random.default_rng(2)
    freqs, s, _ = fdd(rng.standard_normal((6, 2000)), RATE)
    assert pick_modes(freqs, s[:, 0]) == []


def test_damping_from_half_power_bandwidth() -> None:
    # Random excitation of a 2nd-order resonator at 20 Hz with ζ = 4 %.
    f0, zeta = 20.0, 0.04
    w0 = 2 * np.pi * f0
    # Impulse-invariant poles r·exp(±iθ) of the resonator.
    r = math.exp(-zeta * w0 / RATE)
    theta = w0 * math.sqrt(1 - zeta**2) / RATE
    b, a = [1.0], [1.0, -2 * r * math.cos(theta), r**2]
    rng = np.random.default_rng(3)
    response = sps.lfilter(b, a, rng.standard_normal(60_000))
    signals = np.outer(np.sin(np.pi * X), response) + 1e-3 * rng.standard_normal(
        (X.size, response.size)
    )
    freqs, s, u = fdd(signals, RATE, nperseg=1024)
    (mode,) = pick_modes(freqs, s[:, 0], vectors=u[:, :, 0], fmax=50.0)
    assert mode.frequency_hz == pytest.approx(f0, rel=0.01)
    assert mode.damping == pytest.approx(zeta, rel=0.2)


def test_count_fmax_and_fmin() -> None:
    freqs, s, _ = fdd(_beam(), RATE)
    (strongest,) = pick_modes(freqs, s[:, 0], count=1)
    assert strongest.frequency_hz == pytest.approx(12.0, rel=0.01)
    assert [round(m.frequency_hz) for m in pick_modes(freqs, s[:, 0], fmax=20.0)] == [12]
    assert [round(m.frequency_hz) for m in pick_modes(freqs, s[:, 0], fmin=20.0)] == [31]
    assert pick_modes(freqs, np.zeros_like(freqs)) == []
    assert isinstance(strongest, Mode)
    assert strongest.shape.size == 0


def test_real_shape_rotates_and_normalises() -> None:
    shape, mpc = real_shape(np.exp(0.7j) * np.array([0.5, -2.0, 1.0]))
    np.testing.assert_allclose(shape, [-0.25, 1.0, -0.5])
    assert mpc == pytest.approx(1.0)
    _, mixed = real_shape(np.array([1.0, 1j]))
    assert mixed == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: fdd(np.zeros((2, 4)), RATE), "at least 8 samples"),
        (lambda: fdd(np.full((2, 64), np.nan), RATE), "rows \\[0, 1\\]"),
        (lambda: fdd(np.zeros((2, 64)), 0.0), "rate must be a positive"),
        (lambda: displacement_psd(np.zeros((2, 64)), RATE, nperseg=100), "nperseg"),
        (lambda: fdd(np.zeros((2, 3, 64)), RATE), "shaped \\(points, samples\\)"),
        (lambda: pick_modes([0, 1, 2, 3, 4], [1, 2, -1, 0, 0]), "non-negative"),
        (lambda: pick_modes([0, 1, 2, 3, 4], [1, 2, 1, 0, 0], count=0), "count"),
        (lambda: mac([1, 2], [1, 2, 3]), "differ in length"),
    ],
)
def test_bad_input_is_refused(call, message) -> None:
    with pytest.raises(InvalidInputError, match=message):
        call()
