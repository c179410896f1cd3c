r"""Output-only modal analysis of displacement histories (thesis 7.2).

The displacement histories of K tracked points, sampled at a frame rate, give the
natural frequencies and the operational deflection shapes of a vibrating structure
without knowing the excitation:

:func:`displacement_psd`
    Welch's power spectral density of each point, averaged over the points.
:func:`fdd`
    Frequency domain decomposition (Brincker, Zhang & Andersen 2001): the K × K
    cross-spectral density matrix :math:`G(f)` (:func:`scipy.signal.csd`) is decomposed
    at each frequency, :math:`G(f) = U(f)\,S(f)\,U(f)^H`. Near a natural frequency one
    mode dominates the response, so the first singular value :math:`s_1(f)` peaks there
    and the first singular vector is the mode's shape.
:func:`pick_modes`
    The peaks of :math:`s_1` that are modes: a peak must stand clearly above the local
    floor of the spectrum and above the valleys on both sides (a side lobe or a leakage
    bump on the skirt of a stronger peak does not), and lie a few resolution bins from any
    stronger peak.

Why not sdypy-EMA: its LSCF identification fits frequency response functions, which
need the measured excitation force; video gives the response only, so FDD (an
output-only method) is the one that fits. Everything here uses NumPy and SciPy only.

All spectra use a Hann window, 50 % overlap and a linear detrend of each segment; the
frequency resolution is ``rate / nperseg``. Peak frequencies are refined between bins
by a parabola through the logarithm of :math:`s_1` at the three bins around the maximum
(exact for a Gaussian peak, within a few hundredths of a bin for the Hann window).

Example
-------
>>> import numpy as np
>>> rate, t = 200.0, np.arange(600) / 200.0
>>> x = np.linspace(0.0, 1.0, 8)
>>> signals = (np.sin(np.pi * x)[:, None] * np.sin(2 * np.pi * 12.0 * t)
...            + 0.5 * np.sin(2 * np.pi * x)[:, None] * np.sin(2 * np.pi * 31.0 * t))
>>> freqs, s, u = fdd(signals, rate)
>>> [round(m.frequency_hz, 1) for m in pick_modes(freqs, s[:, 0], vectors=u[:, :, 0])]
[12.0, 31.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy import signal as sps

from rtcorr.core.errors import InvalidInputError

__all__ = [
    "Mode",
    "cross_spectral_matrix",
    "default_nperseg",
    "displacement_psd",
    "fdd",
    "mac",
    "pick_modes",
    "real_shape",
]

Float = NDArray[np.float64]
Complex = NDArray[np.complex128]

_WINDOW = "hann"
_DETREND = "linear"
#: Half-power (-3 dB) width of the Hann window's power spectrum, in bins of rate/nperseg.
_HANN_HALF_POWER_BINS = 1.44


@dataclass(frozen=True)
class Mode:
    r"""One identified mode.

    Attributes
    ----------
    frequency_hz : float
        Natural frequency, refined between bins.
    damping : float
        Damping ratio from the half-power bandwidth, :math:`\zeta \approx \Delta f / 2 f`,
        corrected for the window's own bandwidth; NaN when the peak is no wider than the
        resolution allows (a lightly damped mode, a short record) or its half-power
        points cannot be found (a neighbouring peak, the spectrum's edge).
    shape : ndarray, shape (K,)
        Operational deflection shape: the first singular vector at the peak, rotated to be
        as real as possible, its real part scaled to a largest magnitude of 1 (positive).
        Empty when no vectors were given.
    peak : float
        First singular value (or PSD) at the peak.
    collinearity : float
        Modal phase collinearity of the complex vector, in [0, 1]: 1 for a real (normal)
        mode, lower when the points move out of phase (noise, close modes). NaN without
        vectors.
    """

    frequency_hz: float
    damping: float
    shape: Float = field(default_factory=lambda: np.zeros(0))
    peak: float = math.nan
    collinearity: float = math.nan


def _signals(signals: ArrayLike, rate: float) -> tuple[Float, float]:
    data = np.asarray(signals, dtype=np.float64)
    if data.ndim == 1:
        data = data[None, :]
    if data.ndim != 2 or data.shape[0] < 1:
        raise InvalidInputError(
            f"signals must be shaped (points, samples), got an array of shape {data.shape}"
        )
    if data.shape[1] < 8:
        raise InvalidInputError(
            f"signals need at least 8 samples for a spectrum, got {data.shape[1]}"
        )
    if not np.all(np.isfinite(data)):
        bad = np.flatnonzero(~np.all(np.isfinite(data), axis=1)).tolist()
        raise InvalidInputError(
            f"signals must be finite; rows {bad} hold NaN or inf (fill or drop lost points)"
        )
    try:
        fs = float(rate)
    except (TypeError, ValueError):
        raise InvalidInputError(f"rate must be a positive number, got {rate!r}") from None
    if not math.isfinite(fs) or fs <= 0:
        raise InvalidInputError(f"rate must be a positive number in Hz, got {rate!r}")
    return data, fs


def default_nperseg(samples: int) -> int:
    """Return the default segment length for `samples` samples.

    Half the record (three half-overlapping segments), at most 4096, and the whole
    record when that would be shorter than 16 samples.

    >>> default_nperseg(300), default_nperseg(75), default_nperseg(20), default_nperseg(10**5)
    (150, 37, 20, 4096)
    """
    half = min(samples // 2, 4096)
    return samples if half < 16 else half


def _nperseg(nperseg: int | None, samples: int) -> int:
    if nperseg is None:
        return default_nperseg(samples)
    if isinstance(nperseg, bool) or not isinstance(nperseg, int | np.integer):
        raise InvalidInputError(f"nperseg must be an integer, got {nperseg!r}")
    if not 8 <= nperseg <= samples:
        raise InvalidInputError(
            f"nperseg must lie between 8 and the number of samples ({samples}), got {nperseg}"
        )
    return int(nperseg)


def displacement_psd(
    signals: ArrayLike, rate: float, *, nperseg: int | None = None
) -> tuple[Float, Float]:
    """Return Welch's PSD of the displacement histories, averaged over the points.

    Parameters
    ----------
    signals : array_like, shape (K, T) or (T,)
        One displacement history per row (px or mm), finite.
    rate : float
        Sampling rate in Hz (frames per second).
    nperseg : int, optional
        Segment length; :func:`default_nperseg` by default.

    Returns
    -------
    freqs : ndarray, shape (F,)
        Frequencies in Hz, 0 to ``rate / 2``.
    psd : ndarray, shape (F,)
        Mean PSD of the points, in unit²/Hz.
    """
    data, fs = _signals(signals, rate)
    n = _nperseg(nperseg, data.shape[1])
    freqs, psd = sps.welch(data, fs=fs, window=_WINDOW, nperseg=n, detrend=_DETREND, axis=-1)
    return np.asarray(freqs, np.float64), np.asarray(psd.mean(axis=0), np.float64)


def cross_spectral_matrix(
    signals: ArrayLike, rate: float, *, nperseg: int | None = None
) -> tuple[Float, Complex]:
    """Return the cross-spectral density matrices, shape (F, K, K), Hermitian.

    ``G[f, i, j]`` is :func:`scipy.signal.csd` of rows ``i`` and ``j`` (its diagonal is
    Welch's PSD of each row). The cost is K² FFTs of the segments, done a block of rows
    at a time.
    """
    data, fs = _signals(signals, rate)
    n = _nperseg(nperseg, data.shape[1])
    k = data.shape[0]
    block = max(1, 2**22 // (k * data.shape[1]))
    rows: list[Complex] = []
    freqs: Any = None
    for start in range(0, k, block):
        part = data[start : start + block, None, :]
        freqs, g = sps.csd(
            part, data[None, :, :], fs=fs, window=_WINDOW, nperseg=n, detrend=_DETREND, axis=-1
        )
        rows.append(np.asarray(g, np.complex128))
    # csd(x, y) = conj(X) Y: G[i, j] is then Hermitian in (i, j).
    matrix = np.concatenate(rows, axis=0).transpose(2, 0, 1)
    return np.asarray(freqs, np.float64), np.ascontiguousarray(matrix)


def fdd(
    signals: ArrayLike, rate: float, *, nperseg: int | None = None
) -> tuple[Float, Float, Complex]:
    """Frequency domain decomposition of the displacement histories.

    Parameters
    ----------
    signals : array_like, shape (K, T) or (T,)
        One displacement history per row, finite.
    rate : float
        Sampling rate in Hz.
    nperseg : int, optional
        Segment length; :func:`default_nperseg` by default.

    Returns
    -------
    freqs : ndarray, shape (F,)
        Frequencies in Hz.
    singular_values : ndarray, shape (F, K)
        Singular values of the cross-spectral density matrix at each frequency, largest
        first (unit²/Hz). ``singular_values[:, 0]`` is the curve to pick peaks on.
    vectors : ndarray, shape (F, K, K), complex
        Left singular vectors: ``vectors[f, :, r]`` belongs to ``singular_values[f, r]``.
    """
    freqs, matrix = cross_spectral_matrix(signals, rate, nperseg=nperseg)
    # G is Hermitian positive semi-definite: its SVD is its eigendecomposition.
    values, vectors = np.linalg.eigh(matrix)
    order = np.arange(values.shape[1] - 1, -1, -1)
    singular = np.clip(values[:, order], 0.0, None)
    return freqs, np.asarray(singular, np.float64), np.asarray(vectors[:, :, order], np.complex128)


def real_shape(vector: ArrayLike) -> tuple[Float, float]:
    """Return the real shape of a complex mode vector and its phase collinearity.

    The vector is rotated by the angle that makes it as real as possible (maximises the
    energy of its real part), its real part kept and scaled to a largest magnitude of 1,
    that component positive.

    >>> shape, mpc = real_shape(np.array([1j, 2j, -1j]))
    >>> shape.tolist(), round(mpc, 6)
    ([0.5, 1.0, -0.5], 1.0)
    """
    u = np.asarray(vector, dtype=np.complex128).ravel()
    if u.size == 0 or not np.any(u):
        return np.zeros(u.size), math.nan
    square = np.sum(u * u)
    energy = float(np.sum(np.abs(u) ** 2))
    theta = 0.5 * np.angle(square)
    real = np.real(u * np.exp(-1j * theta))
    biggest = int(np.argmax(np.abs(real)))
    scaled = real / real[biggest]
    collinearity = float(abs(square) ** 2 / energy**2)
    return np.asarray(scaled, np.float64), collinearity


def _floor(s: Float, half: int) -> Float:
    """Return the running lower quartile of `s` over ``2 * half + 1`` bins.

    The edges are extended by their last value. The lower quartile, not the median,
    because in a short spectrum the peaks' own bins are a good part of any window.
    """
    return np.asarray(
        ndimage.percentile_filter(s, 25, size=2 * half + 1, mode="nearest"), np.float64
    )


def _refine(freqs: Float, s: Float, i: int) -> float:
    if 0 < i < s.size - 1 and np.all(s[i - 1 : i + 2] > 0):
        a, b, c = np.log(s[i - 1 : i + 2])
        denominator = a - 2 * b + c
        if denominator < 0:
            delta = float(np.clip(0.5 * (a - c) / denominator, -0.5, 0.5))
            return float(freqs[i] + delta * (freqs[1] - freqs[0]))
    return float(freqs[i])


def _half_power(freqs: Float, s: Float, i: int) -> float:
    """Return the half-power bandwidth of the peak at bin `i` in Hz, NaN if not found."""
    level = 0.5 * s[i]
    edges: list[float] = []
    for step in (-1, 1):
        j = i
        while 0 <= j + step < s.size and s[j + step] > level:
            if s[j + step] > s[j]:  # climbing again: another peak before half power
                return math.nan
            j += step
        k = j + step
        if not 0 <= k < s.size:
            return math.nan
        # Linear interpolation between bins j (above) and k (below the level).
        t = (s[j] - level) / (s[j] - s[k])
        edges.append(float(freqs[j] + t * (freqs[k] - freqs[j])))
    return edges[1] - edges[0]


def pick_modes(
    freqs: ArrayLike,
    s1: ArrayLike,
    *,
    vectors: ArrayLike | None = None,
    fmax: float | None = None,
    fmin: float | None = None,
    count: int | None = None,
    prominence: float = 10.0,
    separation: int = 3,
    nperseg: int | None = None,
) -> list[Mode]:
    """Pick the modes: the real peaks of the first singular value (or of a PSD).

    A bin is a mode's peak when it is a local maximum and

    - it stands at least `prominence` dB above the local floor (the running lower quartile
      of `s1` over an eighth of the band, at least 17 bins),
    - it rises at least 3 dB above the higher of the valleys that separate it from any
      higher part of the curve (SciPy's prominence: a bump on the skirt of a stronger
      peak, a side lobe or a leakage copy, does not),
    - it lies at least `separation` bins from any stronger accepted peak.

    Parameters
    ----------
    freqs : array_like, shape (F,)
        Evenly spaced frequencies in Hz (from :func:`fdd` or :func:`displacement_psd`).
    s1 : array_like, shape (F,)
        First singular value (or PSD) at each frequency, non-negative.
    vectors : array_like, shape (F, K), optional
        First singular vector at each frequency; gives each mode its `Mode.shape`.
    fmax, fmin : float, optional
        Band in Hz to search. By default from two resolution bins (a peak closer to 0 Hz
        is not resolved from the drift that the detrend leaves) to the last but one bin.
    count : int, optional
        Keep at most this many modes, the strongest.
    prominence : float
        Height above the local floor in dB, default 10 (a factor of 10 in power).
    separation : int
        Least distance between two peaks, in bins; default 3 (the Hann main lobe is
        ±2 bins wide).
    nperseg : int, optional
        Segment length used for the spectrum; default ``2 * (F - 1)``. It sets the
        window's own half-power bandwidth, which `Mode.damping` is corrected for.

    Returns
    -------
    list of Mode
        Sorted by frequency.
    """
    f = np.asarray(freqs, dtype=np.float64).ravel()
    s = np.asarray(s1, dtype=np.float64).ravel()
    if f.size != s.size or f.size < 5:
        raise InvalidInputError(
            f"freqs and s1 must be 1-D of the same length >= 5, got {f.size} and {s.size}"
        )
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InvalidInputError("s1 must be finite and non-negative")
    if not np.all(np.isfinite(f)) or not np.all(np.diff(f) > 0):
        raise InvalidInputError("freqs must be finite and increasing")
    shapes: Complex | None = None
    if vectors is not None:
        shapes = np.asarray(vectors, dtype=np.complex128)
        if shapes.ndim == 1:
            shapes = shapes[:, None]
        if shapes.ndim != 2 or shapes.shape[0] != f.size:
            raise InvalidInputError(
                f"vectors must be shaped (F, K) with F = {f.size}, got {shapes.shape}"
            )
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
        raise InvalidInputError(f"count must be a positive integer, got {count!r}")
    if separation < 1:
        raise InvalidInputError(f"separation must be at least 1 bin, got {separation}")
    if s.max() <= 0:
        return []

    df = float(f[1] - f[0])
    segment = 2 * (f.size - 1) if nperseg is None else int(nperseg)
    # The resolution bin of the spectrum is rate / nperseg; the grid may be finer (nfft).
    resolution = df * 2 * (f.size - 1) / segment
    window_bandwidth = _HANN_HALF_POWER_BINS * resolution

    tiny = s.max() * 1e-30
    floor = _floor(s, max(8, f.size // 16))
    peaks, properties = sps.find_peaks(s, prominence=0.0)
    proms = properties["prominences"]
    keep = (s[peaks] >= np.maximum(floor[peaks], tiny) * 10 ** (prominence / 10)) & (
        proms >= 0.5 * s[peaks]
    )
    low = f[0] + 2 * resolution if fmin is None else float(fmin)
    high = f[-1] if fmax is None else float(fmax)
    keep &= (f[peaks] >= low) & (f[peaks] <= high)
    candidates = peaks[keep]
    candidates = candidates[np.argsort(-s[candidates], kind="stable")]

    accepted: list[int] = []
    for i in candidates:
        if all(abs(int(i) - j) >= separation for j in accepted):
            accepted.append(int(i))
        if count is not None and len(accepted) == count:
            break

    modes: list[Mode] = []
    for i in sorted(accepted):
        frequency = _refine(f, s, i)
        width = _half_power(f, s, i)
        damping = math.nan
        if math.isfinite(width) and width > 1.5 * window_bandwidth and frequency > 0:
            damping = math.sqrt(width**2 - window_bandwidth**2) / (2 * frequency)
        if shapes is not None:
            shape, mpc = real_shape(shapes[i])
        else:
            shape, mpc = np.zeros(0), math.nan
        modes.append(Mode(frequency, damping, shape, float(s[i]), mpc))
    return modes


def mac(a: ArrayLike, b: ArrayLike) -> float:
    """Return the modal assurance criterion of two shapes, in [0, 1].

    >>> round(mac([1.0, 2.0, 3.0], [-2.0, -4.0, -6.0]), 6)
    1.0
    """
    x = np.asarray(a, dtype=np.complex128).ravel()
    y = np.asarray(b, dtype=np.complex128).ravel()
    if x.size != y.size:
        raise InvalidInputError(f"shapes differ in length: {x.size} and {y.size}")
    denominator = float(np.vdot(x, x).real * np.vdot(y, y).real)
    return float(abs(np.vdot(x, y)) ** 2 / denominator) if denominator > 0 else math.nan
