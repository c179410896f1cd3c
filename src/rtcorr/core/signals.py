r"""Signals from displacement histories: audio conditioning and spectra (thesis 7.1).

A vibrating surface filmed by a high-speed camera acts as the diaphragm of a
microphone: the displacement of a subset, sampled at the frame rate, follows the
pressure of the sound that excites it (thesis section 7.1, after Davis et al.). This
module turns the ``(u, v)`` history of one or more tracked points into a sound signal
and analyses it. Everything is a pure function over NumPy arrays.

The chain of :func:`audio_signal`:

1. **projection** onto one direction (:func:`project`): the direction of largest motion
   (:func:`principal_direction`, the first principal component of the ``(u, v)``
   cloud) or the ``x`` / ``y`` axis;
2. **gaps** (frames where a point was lost, NaN) filled by linear interpolation
   (:func:`fill_gaps`) and reported with a :class:`GapsFilledWarning`;
3. **detrending** (:func:`scipy.signal.detrend`, linear): the static offset and a
   steady creep;
4. **high-pass**: a 4th-order Butterworth filter run forwards and backwards
   (:func:`scipy.signal.sosfiltfilt`, zero phase, effective order 8), 20 Hz by default
   as in the thesis, against draft and other slow motion of the specimen. Its start-up
   transient lasts some 50 ms at 20 Hz: in the first and last tenth of a 0.1 s
   record a tone is off by up to 30 % of its amplitude, in the middle by 1-8 %;
   beyond a few tenths of a second by less than 0.1 %;
5. **normalisation** to a peak of 0.99, ready for a WAV file.

:func:`resample_audio` brings the frame rate (20 kHz in the thesis) to a standard audio
rate; :func:`spectrum`, :func:`peak_frequencies` and :func:`spectrogram` give the
spectral analysis of Figs. 7.2-7.3.

References
----------
.. [1] Antoš, J. "Optical measurement of displacements using subpixel image
   registration", PhD thesis, 2020, section 7.1.
.. [2] Davis, A. et al. "The visual microphone: passive recovery of sound from video",
   ACM Transactions on Graphics 33 (2014) 79.
"""

from __future__ import annotations

import math
import warnings
from fractions import Fraction
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy import signal as sps

from rtcorr.core.errors import InvalidInputError, RtcorrWarning

__all__ = [
    "Direction",
    "GapsFilledWarning",
    "audio_signal",
    "fill_gaps",
    "peak_frequencies",
    "principal_direction",
    "project",
    "resample_audio",
    "spectrogram",
    "spectrum",
]

FloatArray = npt.NDArray[np.float64]

#: How a 2-D motion becomes one signal: the principal direction, an axis, or a vector.
Direction = Literal["auto", "x", "y"] | tuple[float, float]

#: Peak of a normalised signal: a little headroom below full scale.
PEAK = 0.99


class GapsFilledWarning(RtcorrWarning):
    """Samples of a signal were missing (NaN) and were filled by linear interpolation."""


def _history(values: npt.ArrayLike, name: str) -> FloatArray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 0 or array.size == 0:
        raise InvalidInputError(f"{name} must be a non-empty 1-D history, got {array.shape}")
    return array


def _pair(u: npt.ArrayLike, v: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    ua, va = _history(u, "u"), _history(v, "v")
    if ua.shape != va.shape:
        raise InvalidInputError(f"u and v must have the same shape, got {ua.shape} and {va.shape}")
    if ua.ndim > 2:
        raise InvalidInputError(f"u and v must be 1-D (T,) or 2-D (T, K), got {ua.shape}")
    return ua, va


def _rate(rate: Any, name: str = "rate") -> float:
    try:
        value = float(rate)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number in Hz, got {rate!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise InvalidInputError(f"{name} must be a positive number of Hz, got {rate!r}")
    return value


def _signal(values: npt.ArrayLike) -> FloatArray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1 or array.size == 0:
        raise InvalidInputError(f"a signal must be a non-empty 1-D array, got shape {array.shape}")
    return array


#: The direction of largest motion is turned to within 90° of this one (30° below x).
_SIGN_REFERENCE = (math.cos(math.radians(30.0)), math.sin(math.radians(30.0)))


def principal_direction(u: npt.ArrayLike, v: npt.ArrayLike) -> tuple[float, float]:
    """Return the unit vector of largest motion of a displacement history.

    The first principal component of the ``(u, v)`` points about their mean: the
    eigenvector of the largest eigenvalue of their 2 × 2 covariance matrix. Samples
    where `u` or `v` is NaN are ignored.

    Parameters
    ----------
    u, v : array_like
        Displacement histories in px, same shape; several points' histories (shape
        ``(T, K)``) are pooled.

    Returns
    -------
    dx, dy : float
        The direction, ``dx**2 + dy**2 == 1``. Its sign is fixed so that it lies within
        90° of ``(cos 30°, sin 30°)`` (right and a little down): a motion along x, along y
        or along either diagonal keeps its sign, and a sound its polarity, whichever side
        the noise tilts it (the sign turns over only near -60° and 120°). A still
        history (no motion at all) gives ``(1.0, 0.0)``.

    Raises
    ------
    InvalidInputError
        If `u` and `v` differ in shape or fewer than two samples are finite.

    Examples
    --------
    >>> t = np.linspace(0.0, 1.0, 500)
    >>> s = np.sin(2 * np.pi * 5 * t)
    >>> dx, dy = principal_direction(0.6 * s, -0.8 * s)
    >>> round(dx, 6), round(dy, 6)
    (0.6, -0.8)
    """
    ua, va = _pair(u, v)
    good = np.isfinite(ua) & np.isfinite(va)
    if np.count_nonzero(good) < 2:
        raise InvalidInputError(
            "the principal direction needs at least two finite (u, v) samples, got "
            f"{np.count_nonzero(good)}"
        )
    points = np.stack([ua[good], va[good]], axis=1)
    points -= points.mean(axis=0)
    covariance = points.T @ points
    if not np.any(covariance):
        return 1.0, 0.0
    _, vectors = np.linalg.eigh(covariance)
    dx, dy = (float(c) for c in vectors[:, -1])  # eigh sorts eigenvalues ascending
    if dx * _SIGN_REFERENCE[0] + dy * _SIGN_REFERENCE[1] < 0:
        dx, dy = -dx, -dy
    norm = math.hypot(dx, dy)
    return dx / norm + 0.0, dy / norm + 0.0


def _direction(u: FloatArray, v: FloatArray, direction: Any) -> tuple[float, float]:
    if isinstance(direction, str):
        key = direction.strip().lower()
        if key == "auto":
            return principal_direction(u, v)
        if key in ("x", "u"):
            return 1.0, 0.0
        if key in ("y", "v"):
            return 0.0, 1.0
        raise InvalidInputError(
            f"direction must be 'auto', 'x', 'y' or a vector (dx, dy), got {direction!r}"
        )
    try:
        dx, dy = (float(c) for c in direction)
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"direction must be 'auto', 'x', 'y' or a vector (dx, dy), got {direction!r}"
        ) from None
    norm = math.hypot(dx, dy)
    if not math.isfinite(norm) or norm == 0:
        raise InvalidInputError(
            f"a direction vector must be finite and non-zero, got {direction!r}"
        )
    return dx / norm, dy / norm


def project(u: npt.ArrayLike, v: npt.ArrayLike, direction: Direction = "auto") -> FloatArray:
    """Project a displacement history onto one direction: one signal.

    Parameters
    ----------
    u, v : array_like, shape (T,) or (T, K)
        Displacement histories in px. Several points (``(T, K)``) are averaged per
        frame over the points measured in it (NaN only where none is).
    direction : {"auto", "x", "y"} or (dx, dy), optional
        ``"auto"`` (default): the :func:`principal_direction` of the history; ``"x"`` or
        ``"y"``: that axis (`u` or `v` alone); a vector: that direction (normalised).

    Returns
    -------
    ndarray, shape (T,)
        ``u * dx + v * dy`` in px; NaN where a frame has no measurement.

    Raises
    ------
    InvalidInputError
        For an unknown direction or mismatched shapes.

    Examples
    --------
    >>> project([1.0, 2.0], [3.0, 4.0], "y")
    array([3., 4.])
    >>> project([[1.0, 3.0], [2.0, np.nan]], [[0.0, 0.0], [0.0, np.nan]], "x")
    array([2., 2.])
    """
    ua, va = _pair(u, v)
    if ua.ndim == 2:
        ua, va = _mean_points(ua), _mean_points(va)
    dx, dy = _direction(ua, va, direction)
    projected: FloatArray = ua * dx + va * dy
    return projected


def _mean_points(values: FloatArray) -> FloatArray:
    good = np.isfinite(values)
    count = good.sum(axis=1)
    total = np.where(good, values, 0.0).sum(axis=1)
    mean: FloatArray = np.full(values.shape[0], np.nan)
    np.divide(total, count, out=mean, where=count > 0)
    return mean


def fill_gaps(values: npt.ArrayLike) -> tuple[FloatArray, int]:
    """Fill the NaN samples of a signal by linear interpolation between its neighbours.

    Gaps at the start or the end take the first or last finite value.

    Parameters
    ----------
    values : array_like, shape (T,)
        The signal.

    Returns
    -------
    filled : ndarray, shape (T,)
        A copy without NaN.
    count : int
        How many samples were filled.

    Raises
    ------
    InvalidInputError
        If no sample is finite.

    Examples
    --------
    >>> fill_gaps([0.0, np.nan, 2.0, np.nan])
    (array([0., 1., 2., 2.]), 2)
    """
    array = _signal(values).copy()
    good = np.isfinite(array)
    missing = int(array.size - np.count_nonzero(good))
    if missing == array.size:
        raise InvalidInputError("the signal has no finite sample: nothing was measured")
    if missing:
        index = np.arange(array.size)
        array[~good] = np.interp(index[~good], index[good], array[good])
    return array, missing


def _highpass(values: FloatArray, rate: float, cutoff: float) -> FloatArray:
    if not 0 < cutoff < rate / 2:
        raise InvalidInputError(
            f"the high-pass cut-off must lie between 0 and the Nyquist frequency "
            f"{rate / 2:g} Hz (0 disables it), got {cutoff:g} Hz"
        )
    sos = sps.butter(4, cutoff, btype="highpass", fs=rate, output="sos")
    minimum = 3 * (2 * len(sos) + 1)  # sosfiltfilt's own padding
    if values.size <= minimum:
        raise InvalidInputError(
            f"the high-pass filter needs more than {minimum} samples, got {values.size}; "
            "measure more frames or disable it (highpass=0)"
        )
    # Pad by odd reflection over three periods of the cut-off (at most the signal): the
    # start-up transient, some 50 ms at 20 Hz, then falls mostly in the padding.
    padlen = min(values.size - 1, max(minimum, round(3 * rate / cutoff)))
    filtered: FloatArray = sps.sosfiltfilt(sos, values, padlen=padlen)
    return filtered


def audio_signal(
    u: npt.ArrayLike,
    v: npt.ArrayLike,
    rate: float,
    *,
    direction: Direction = "auto",
    highpass: float = 20.0,
    normalise: bool = True,
) -> FloatArray:
    """Turn a displacement history into a sound signal (thesis 7.1).

    Projection (:func:`project`), gap filling (:func:`fill_gaps`), linear detrending,
    zero-phase Butterworth high-pass and normalisation, in that order (see the module
    notes).

    Parameters
    ----------
    u, v : array_like, shape (T,) or (T, K)
        Displacement histories in px, one sample per frame; several points are averaged.
    rate : float
        Sampling rate in Hz: the frame rate of the recording.
    direction : {"auto", "x", "y"} or (dx, dy), optional
        The direction of the projection; ``"auto"`` (default) takes the direction of
        largest motion. Its sign is arbitrary (``dx >= 0``), as a sound's polarity is.
    highpass : float, optional
        Cut-off in Hz of the 4th-order Butterworth high-pass, run forwards and backwards
        (zero phase). Default 20 Hz as in the thesis; 0 disables it.
    normalise : bool, optional
        Scale to a peak of 0.99 (default), ready for a WAV file; otherwise the signal
        stays in px.

    Returns
    -------
    ndarray, shape (T,)
        The sound, float64. A still history gives zeros.

    Warns
    -----
    GapsFilledWarning
        When frames without a measurement (NaN) were filled; the message says how many.

    Raises
    ------
    InvalidInputError
        For a bad rate, direction or cut-off, a history too short for the filter, or one
        with no finite sample.

    Examples
    --------
    >>> rate = 20000.0
    >>> t = np.arange(4000) / rate
    >>> v = 0.01 * np.sin(2 * np.pi * 440 * t) + 5.0 * t  # a tone on a slow drift
    >>> sound = audio_signal(np.zeros_like(v), v, rate)
    >>> round(float(np.abs(sound).max()), 2)
    0.99
    """
    fs = _rate(rate)
    cutoff = float(highpass)
    if not math.isfinite(cutoff) or cutoff < 0:
        raise InvalidInputError(f"highpass must be a cut-off >= 0 Hz, got {highpass!r}")
    projected = project(u, v, direction)
    if projected.ndim != 1:
        raise InvalidInputError(f"u and v must be 1-D (T,) or 2-D (T, K), got {projected.shape}")
    filled, missing = fill_gaps(projected)
    if missing:
        warnings.warn(
            GapsFilledWarning(
                f"{missing} of {filled.size} samples had no measurement and were filled "
                "by linear interpolation"
            ),
            stacklevel=2,
        )
    sound: FloatArray = sps.detrend(filled, type="linear") if filled.size > 1 else filled * 0.0
    if cutoff > 0:
        sound = _highpass(sound, fs, cutoff)
    if normalise:
        peak = float(np.max(np.abs(sound)))
        if peak > 0:
            sound = sound * (PEAK / peak)
    return sound


def resample_audio(values: npt.ArrayLike, rate: float, target: float) -> FloatArray:
    """Resample a signal from `rate` to `target` Hz with a polyphase filter.

    :func:`scipy.signal.resample_poly` with ``up / down`` the rational approximation
    of ``target / rate`` (denominator at most 1000): 20 000 → 44 100 Hz is exactly
    441/200, 20 000 → 48 000 Hz 12/5.

    Parameters
    ----------
    values : array_like, shape (T,)
        The signal, sampled at `rate`.
    rate, target : float
        Its sampling rate and the one wanted, in Hz.

    Returns
    -------
    ndarray, shape (ceil(T * up / down),)
        The resampled signal. Its peak may exceed the input's slightly (the filter's
        ringing): normalise again before writing a file.

    Raises
    ------
    InvalidInputError
        For a rate that is not a positive number, or an empty signal.

    Examples
    --------
    >>> resample_audio(np.zeros(200), 20000, 44100).shape
    (441,)
    """
    array = _signal(values)
    fs, goal = _rate(rate), _rate(target, "target")
    ratio = (Fraction(goal) / Fraction(fs)).limit_denominator(1000)
    if ratio == 1:
        return array.copy()
    resampled: FloatArray = sps.resample_poly(array, ratio.numerator, ratio.denominator)
    return resampled


def spectrum(values: npt.ArrayLike, rate: float) -> tuple[FloatArray, FloatArray]:
    """Return the one-sided amplitude spectrum of a signal, Hann-windowed.

    The signal's mean is removed, it is multiplied by a Hann window and transformed by a
    real FFT. The amplitude is scaled by twice the window's sum, so that a sine of
    amplitude ``A`` at a bin frequency reads ``A`` (the DC and Nyquist bins are not
    doubled). The bins are ``rate / T`` apart.

    Parameters
    ----------
    values : array_like, shape (T,)
        The signal; NaN is refused (fill gaps first, :func:`fill_gaps`).
    rate : float
        Sampling rate in Hz.

    Returns
    -------
    freqs : ndarray, shape (T // 2 + 1,)
        Frequencies in Hz.
    amplitude : ndarray, shape (T // 2 + 1,)
        Amplitudes, in the unit of the signal.

    Raises
    ------
    InvalidInputError
        For a bad rate, or a signal that is empty or not finite.

    Examples
    --------
    >>> rate = 1000.0
    >>> t = np.arange(1000) / rate
    >>> freqs, amplitude = spectrum(0.5 * np.sin(2 * np.pi * 50 * t), rate)
    >>> float(freqs[np.argmax(amplitude)]), round(float(amplitude.max()), 3)
    (50.0, 0.5)
    """
    array = _signal(values)
    fs = _rate(rate)
    if not np.all(np.isfinite(array)):
        raise InvalidInputError("the signal has NaN or infinite samples: fill the gaps first")
    window = sps.get_window("hann", array.size, fftbins=True) if array.size > 1 else np.ones(1)
    spectrum_ = np.fft.rfft((array - array.mean()) * window)
    amplitude: FloatArray = np.abs(spectrum_) / window.sum()
    last = amplitude.size if array.size % 2 else amplitude.size - 1
    amplitude[1:last] *= 2.0
    freqs: FloatArray = np.asarray(np.fft.rfftfreq(array.size, d=1.0 / fs), dtype=np.float64)
    return freqs, amplitude


def peak_frequencies(
    values: npt.ArrayLike,
    rate: float,
    count: int = 5,
    *,
    relative_height: float = 0.05,
    min_frequency: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """Return the dominant frequencies of a signal: the highest peaks of its spectrum.

    Peaks of the :func:`spectrum` at least four bins apart (the width of the Hann
    window's main lobe) and at least `relative_height` of the highest are kept, the
    highest first. Each frequency is refined between bins by a parabola through the
    logarithms of the peak and its two neighbours (exact for a Gaussian lobe; within a
    few hundredths of a bin for Hann).

    Parameters
    ----------
    values : array_like, shape (T,)
        The signal.
    rate : float
        Sampling rate in Hz.
    count : int, optional
        Most peaks returned (default 5).
    relative_height : float, optional
        Smallest peak kept, as a fraction of the highest (default 0.05).
    min_frequency : float, optional
        Peaks below this frequency in Hz are ignored (default 0: all but DC).

    Returns
    -------
    freqs : ndarray
        Peak frequencies in Hz, by decreasing amplitude.
    amplitude : ndarray
        Their amplitudes (the spectrum's value at the peak bin).

    Examples
    --------
    >>> rate = 20000.0
    >>> t = np.arange(2000) / rate
    >>> x = np.sin(2 * np.pi * 440 * t) + 0.5 * np.sin(2 * np.pi * 1000 * t)
    >>> freqs, _ = peak_frequencies(x, rate, 2)
    >>> [round(float(f)) for f in freqs]
    [440, 1000]
    """
    freqs, amplitude = spectrum(values, rate)
    if count < 1:
        raise InvalidInputError(f"count must be at least 1, got {count!r}")
    top = float(amplitude[1:].max()) if amplitude.size > 1 else 0.0
    if top <= 0:
        return np.zeros(0), np.zeros(0)
    peaks, _ = sps.find_peaks(amplitude, height=relative_height * top, distance=4)
    peaks = peaks[freqs[peaks] >= min_frequency]
    peaks = peaks[np.argsort(amplitude[peaks])[::-1][:count]]
    step = float(freqs[1] - freqs[0])
    refined: FloatArray = np.array(freqs[peaks], dtype=np.float64)
    for i, k in enumerate(peaks):
        a, b, c = (math.log(max(float(amplitude[j]), 1e-300)) for j in (k - 1, k, k + 1))
        denominator = a - 2 * b + c
        if denominator < 0:
            refined[i] += step * 0.5 * (a - c) / denominator
    return refined, amplitude[peaks].copy()


def spectrogram(
    values: npt.ArrayLike,
    rate: float,
    *,
    segment: int | None = None,
    overlap: int | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return the spectrogram of a signal: power spectral density over time.

    :func:`scipy.signal.spectrogram` with a Hann window, linear detrending of each
    segment and density scaling (unit²/Hz).

    Parameters
    ----------
    values : array_like, shape (T,)
        The signal.
    rate : float
        Sampling rate in Hz.
    segment : int, optional
        Samples per segment: the frequency resolution is ``rate / segment``. Default
        the power of two nearest ``rate / 20`` (50 ms: 1024 at 20 kHz), between 16 and
        ``T``.
    overlap : int, optional
        Samples shared by consecutive segments; default three quarters of `segment`.

    Returns
    -------
    freqs : ndarray, shape (F,)
        Frequencies in Hz.
    times : ndarray, shape (S,)
        Segment centres in s from the first sample.
    power : ndarray, shape (F, S)
        Power spectral density.

    Examples
    --------
    >>> f, t, p = spectrogram(np.random.default_rng(0).normal(size=20000), 20000.0)
    >>> f.size, p.shape == (f.size, t.size), float(f[1] - f[0])
    (513, True, 19.53125)
    """
    array = _signal(values)
    fs = _rate(rate)
    if not np.all(np.isfinite(array)):
        raise InvalidInputError("the signal has NaN or infinite samples: fill the gaps first")
    if segment is None:
        nearest = 2 ** round(math.log2(max(fs / 20.0, 1.0)))
        segment = int(min(max(nearest, 16), array.size))
    if not isinstance(segment, int | np.integer) or not 1 <= segment <= array.size:
        raise InvalidInputError(
            f"segment must be an integer between 1 and the signal's {array.size} samples, "
            f"got {segment!r}"
        )
    segment = int(segment)
    overlap = (3 * segment) // 4 if overlap is None else int(overlap)
    if not 0 <= overlap < segment:
        raise InvalidInputError(f"overlap must lie in [0, {segment}), got {overlap!r}")
    freqs, times, power = sps.spectrogram(
        array,
        fs=fs,
        window="hann",
        nperseg=segment,
        noverlap=overlap,
        detrend="linear",
        scaling="density",
        mode="psd",
    )
    return (
        np.asarray(freqs, dtype=np.float64),
        np.asarray(times, dtype=np.float64),
        np.asarray(power, dtype=np.float64),
    )
