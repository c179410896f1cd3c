"""Signal conditioning and spectra for audio recovery (thesis 7.1), on exact arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError
from rtcorr.core.signals import (
    GapsFilledWarning,
    audio_signal,
    fill_gaps,
    peak_frequencies,
    principal_direction,
    project,
    resample_audio,
    spectrogram,
    spectrum,
)

RATE = 20000.0


def tone(frequency: float, n: int = 2000, amplitude: float = 1.0, rate: float = RATE):
    return amplitude * np.sin(2 * np.pi * frequency * np.arange(n) / rate)


# -- direction and projection ---------------------------------------------------------


def test_principal_direction_of_a_diagonal_motion() -> None:
    rng = np.random.default_rng(1)
    s = tone(440, amplitude=0.3)
    u = s / math.sqrt(2) + rng.normal(0, 0.01, s.size)
    v = s / math.sqrt(2) + rng.normal(0, 0.01, s.size)
    dx, dy = principal_direction(u, v)
    assert math.hypot(dx, dy) == pytest.approx(1.0)
    assert math.degrees(math.atan2(dy, dx)) == pytest.approx(45.0, abs=0.5)


def test_principal_direction_sign_and_nans() -> None:
    s = tone(300)
    u, v = -0.8 * s, 0.6 * s
    u[::7] = np.nan  # ignored
    dx, dy = principal_direction(u, v)
    assert (dx, dy) == pytest.approx((0.8, -0.6), abs=1e-9)  # within 90° of 30° below x
    assert principal_direction(-0.6 * s, 0.8 * s) == pytest.approx((0.6, -0.8), abs=1e-9)
    # Near an axis or a diagonal, the sign does not follow the side noise tilts it to.
    for tilt in (-0.001, 0.001):
        assert principal_direction(tilt * s, s)[1] == pytest.approx(1.0, abs=1e-5)
        assert principal_direction(s, (-1 + tilt) * s)[0] > 0
    assert principal_direction(np.zeros(10), s[:10]) == pytest.approx((0.0, 1.0))
    assert principal_direction(-s[:10] * 0, np.full(10, 3.0)) == (1.0, 0.0)  # still


def test_principal_direction_needs_two_samples() -> None:
    with pytest.raises(InvalidInputError, match="at least two finite"):
        principal_direction([1.0, np.nan], [np.nan, 2.0])
    with pytest.raises(InvalidInputError, match="same shape"):
        principal_direction([1.0, 2.0], [1.0, 2.0, 3.0])


def test_project_axes_vector_and_points() -> None:
    s = tone(500, n=100)
    u, v = 0.6 * s, 0.8 * s
    assert np.allclose(project(u, v, "x"), u)
    assert np.allclose(project(u, v, "y"), v)
    assert np.allclose(project(u, v, "auto"), s)
    assert np.allclose(project(u, v, (3.0, 4.0)), s)
    # Two points averaged per frame, a lost one left out of its frame's mean.
    uu = np.stack([u, u + 1.0], axis=1)
    uu[5, 1] = np.nan
    out = project(uu, np.zeros_like(uu), "x")
    assert out[5] == pytest.approx(u[5])
    assert out[6] == pytest.approx(u[6] + 0.5)
    with pytest.raises(InvalidInputError, match="direction must be"):
        project(u, v, "z")
    with pytest.raises(InvalidInputError, match="non-zero"):
        project(u, v, (0.0, 0.0))


# -- the audio chain ------------------------------------------------------------------


def test_audio_signal_is_normalised_and_keeps_the_tone() -> None:
    n = 10000  # 0.5 s: the 20 Hz filter's start-up transient lasts some 50 ms
    sound = audio_signal(np.zeros(n), tone(440, n=n, amplitude=0.01), RATE)
    assert np.abs(sound).max() == pytest.approx(0.99)
    inner = slice(n // 5, -n // 5)
    assert np.corrcoef(sound[inner], tone(440, n=n)[inner])[0, 1] > 0.9999
    raw = audio_signal(np.zeros(n), tone(440, n=n, amplitude=0.01), RATE, normalise=False)
    assert np.abs(raw[inner]).max() == pytest.approx(0.01, rel=0.01)  # px


def test_highpass_removes_slow_drift_and_keeps_440_hz() -> None:
    n = 20000  # 1 s
    t = np.arange(n) / RATE
    wanted = tone(440, n=n, amplitude=0.02)
    drift = 3.0 * np.sin(2 * np.pi * 2.0 * t) + 1.5 * np.sin(2 * np.pi * 7.0 * t) + 4.0 * t
    v = wanted + drift
    kept = audio_signal(np.zeros(n), v, RATE, normalise=False)
    inner = slice(n // 10, -n // 10)  # away from the filter's start and end
    residual = kept[inner] - wanted[inner]
    assert np.sqrt(np.mean(residual**2)) < 0.02 * 0.05  # < 5 % of the tone
    assert np.corrcoef(kept[inner], wanted[inner])[0, 1] > 0.998
    # Without the filter the drift dominates (detrending removes only its linear part).
    unfiltered = audio_signal(np.zeros(n), v, RATE, highpass=0, normalise=False)
    assert np.std(unfiltered) > 20 * np.std(wanted)
    freqs, _ = peak_frequencies(kept, RATE, 1)
    assert freqs[0] == pytest.approx(440.0, abs=RATE / n)


def test_audio_signal_fills_and_reports_gaps() -> None:
    v = tone(440, amplitude=0.1)
    v[100:103] = np.nan
    with pytest.warns(GapsFilledWarning, match="3 of 2000 samples"):
        sound = audio_signal(np.zeros_like(v), v, RATE, direction="y")
    assert np.all(np.isfinite(sound))
    filled, count = fill_gaps([np.nan, 1.0, np.nan, 3.0])
    assert filled.tolist() == [1.0, 1.0, 2.0, 3.0]
    assert count == 2
    with pytest.raises(InvalidInputError, match="no finite sample"):
        fill_gaps([np.nan, np.nan])


def test_audio_signal_bad_input() -> None:
    v = tone(440)
    with pytest.raises(InvalidInputError, match="Nyquist"):
        audio_signal(v, v, RATE, highpass=RATE)
    with pytest.raises(InvalidInputError, match="highpass"):
        audio_signal(v, v, RATE, highpass=-1)
    with pytest.raises(InvalidInputError, match="rate"):
        audio_signal(v, v, 0.0)
    with pytest.raises(InvalidInputError, match="needs more than"):
        audio_signal(v[:10], v[:10], RATE)
    assert audio_signal(v[:10], v[:10], RATE, highpass=0).shape == (10,)  # no filter: fine
    assert not np.any(audio_signal(np.zeros(100), np.zeros(100), RATE))  # silence stays silent


# -- resampling and spectra -----------------------------------------------------------


@pytest.mark.parametrize("target", [44100, 48000])
def test_resample_keeps_length_and_tone(target: int) -> None:
    x = tone(440, n=4000)
    y = resample_audio(x, RATE, target)
    assert y.size == round(4000 * target / RATE)
    freqs, _ = peak_frequencies(y, target, 1)
    assert freqs[0] == pytest.approx(440.0, abs=target / y.size)
    assert np.array_equal(resample_audio(x, RATE, RATE), x)


def test_spectrum_is_calibrated_and_one_sided() -> None:
    x = tone(1000, amplitude=0.25) + 0.1  # a bin frequency, plus an offset (ignored)
    freqs, amplitude = spectrum(x, RATE)
    assert freqs.size == amplitude.size == 1001
    assert freqs[1] - freqs[0] == pytest.approx(RATE / 2000)
    assert freqs[np.argmax(amplitude)] == 1000.0
    assert amplitude.max() == pytest.approx(0.25, rel=1e-6)
    assert amplitude[0] < 1e-12
    with pytest.raises(InvalidInputError, match="NaN"):
        spectrum([0.0, np.nan, 1.0], RATE)


def test_two_tones_within_one_bin() -> None:
    n = 2000
    rng = np.random.default_rng(3)
    x = tone(437.0, n=n) + 0.4 * tone(1213.0, n=n) + rng.normal(0, 0.05, n)
    freqs, amplitude = peak_frequencies(x, RATE, 2)
    bin_ = RATE / n
    assert freqs[0] == pytest.approx(437.0, abs=bin_)
    assert freqs[1] == pytest.approx(1213.0, abs=bin_)
    assert amplitude[0] > amplitude[1]
    # The refinement between bins does better than a bin.
    assert abs(freqs[0] - 437.0) < 0.2 * bin_


def test_spectrogram_shows_the_tone() -> None:
    x = tone(2000, n=20000)
    freqs, times, power = spectrogram(x, RATE)
    assert power.shape == (freqs.size, times.size)
    assert freqs[1] - freqs[0] == pytest.approx(RATE / 1024)
    assert np.all(np.abs(freqs[np.argmax(power, axis=0)] - 2000) <= RATE / 1024)
    f, t, _ = spectrogram(x[:100], RATE, segment=64, overlap=0)
    assert (f.size, t.size) == (33, 1)
    with pytest.raises(InvalidInputError, match="segment"):
        spectrogram(x[:100], RATE, segment=200)
    with pytest.raises(InvalidInputError, match="overlap"):
        spectrogram(x[:100], RATE, segment=64, overlap=64)
