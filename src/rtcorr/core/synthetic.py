"""Synthetic speckle specimen: images with exactly known motion at any subpixel offset.

The specimen is the built-in source of the demo, the tests and the benchmarks. Its pattern
is a sum of Gaussian speckles, and every image is rendered *analytically*: each speckle's
centre is moved by the prescribed displacement and the moved Gaussians are evaluated at the
pixel centres (or integrated exactly over the pixel areas). There is no resampling and no
Fourier shift, so a displacement of 0.37 px is exactly 0.37 px, not a periodic wrap-around.

Conventions follow the rest of rtcorr: images are indexed ``[row, col]``; a point is
``(x, y)`` with ``x`` the column and ``y`` the row, pixel centres at integer coordinates; a
displacement ``(u, v)`` is the motion of the material, ``current(x + u, y + v) ==
reference(x, y)``, ``u`` to the right and ``v`` downwards.

Motion models
-------------
A motion is any object with ``displacement(x, y, t) -> (u, v)`` (the `Motion` protocol):
the displacement in px of the material points at reference coordinates ``x, y`` at time
``t`` in s. The built-in models are frozen dataclasses: `Translation`, `Harmonic`,
`UniformStrain`, `Vibration` and `CameraJitter`. Every one of them is at rest at
``t = 0``: frame 0 shows the reference state, as a recording does to ``rtcorr measure``,
which measures every frame against its first. So the truth of a frame is also what a
measurement relative to frame 0 gives. A constant offset (`Translation`'s ``u, v``,
`UniformStrain`'s ``exx, eyy``) is a step: it holds at every ``t > 0``, from frame 1 on;
an oscillation (`Harmonic`, `Vibration`, `CameraJitter`) is counted from its state at
``t = 0``. Models whose defaults depend on the frame
(the centre of a strain, the length of a vibrating beam) leave them as ``None`` and offer
``resolve(shape)``, which returns a copy with the defaults filled in; a `Specimen` calls it
for every motion it is given, so ``Specimen(motions=[UniformStrain(exx=0.01)])`` strains
about the frame centre.

References
----------
.. [1] Antoš, J. "Optical measurement of displacements using subpixel image registration",
   PhD thesis, 2020; eq. (6.6) for the harmonic motion.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from scipy import special

from rtcorr.core.errors import InvalidInputError

__all__ = [
    "CameraJitter",
    "Harmonic",
    "Motion",
    "Specimen",
    "SpecklePattern",
    "Translation",
    "UniformStrain",
    "Vibration",
    "render_speckles",
]

FloatArray = npt.NDArray[np.float64]

BIT_DEPTHS = (8, 10, 12, 14, 16)

# Keys of the independent random streams of a specimen: np.random.default_rng([seed, key, ...]).
# Tags keep the streams apart (a SeedSequence pads short entropy with zeros, so [seed] and
# [seed, 0] would otherwise be the same stream).
_PATTERN_STREAM = 0
_FRAME_NOISE_STREAM = 1
_REFERENCE_NOISE_STREAM = 2
_TIME_NOISE_STREAM = 3

# Step (px) of the central differences that give the local stretch of each speckle.
_JACOBIAN_STEP = 0.01


# --------------------------------------------------------------------------------------
# Motion models
# --------------------------------------------------------------------------------------


@runtime_checkable
class Motion(Protocol):
    """What a `Specimen` needs of a motion model.

    A motion maps material points at reference coordinates ``x, y`` (px) and a time ``t``
    (s) to their displacement ``(u, v)`` in px. It should be zero at ``t = 0``, so that
    frame 0 is the reference state (the built-in models are). Models whose parameters
    default to values that depend on the frame may also define
    ``resolve(shape) -> Motion``; a `Specimen` calls it with its ``(rows, cols)`` before
    using the model.
    """

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: float
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement ``(u, v)`` in px of the points ``x, y`` at time ``t``."""
        ...


@runtime_checkable
class _Resolvable(Protocol):
    def resolve(self, shape: tuple[int, int]) -> Motion: ...


def _broadcast(
    x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    xa, ya, ta = np.broadcast_arrays(
        np.asarray(x, dtype=np.float64),
        np.asarray(y, dtype=np.float64),
        np.asarray(t, dtype=np.float64),
    )
    return xa, ya, ta


def _rigid(
    x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
) -> tuple[FloatArray, tuple[int, ...]]:
    # A rigid motion depends on t only: compute it once per time, then spread it.
    shape = np.broadcast_shapes(np.shape(x), np.shape(y), np.shape(t))
    return np.asarray(t, dtype=np.float64), shape


def _spread(value: Any, shape: tuple[int, ...]) -> FloatArray:
    return np.array(np.broadcast_to(value, shape), dtype=np.float64)


def _step(t: FloatArray) -> FloatArray:
    # The constant offsets hold after t = 0 only: frame 0 is the reference, at rest.
    return np.asarray(t > 0, dtype=np.float64)


def _array(value: Any) -> FloatArray:
    # Arithmetic on 0-d arrays gives NumPy scalars; callers are promised arrays.
    return np.array(value, dtype=np.float64)


@dataclass(frozen=True)
class Translation:
    """Rigid translation: a step from rest, a constant velocity, or both.

    Parameters
    ----------
    u, v : float
        Offset in px at every ``t > 0`` (from frame 1 on), ``u`` to the right, ``v``
        downwards; at ``t = 0`` (frame 0) the material is at rest.
    velocity_u, velocity_v : float
        Velocity in px/s.

    Notes
    -----
    ``u(t) = u H(t) + velocity_u * t`` and ``v(t) = v H(t) + velocity_v * t`` for every
    point, with ``H(t) = 1`` for ``t > 0`` and 0 otherwise: zero at ``t = 0``.
    """

    u: float = 0.0
    v: float = 0.0
    velocity_u: float = 0.0
    velocity_v: float = 0.0

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement of the points ``x, y`` at time ``t``.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates of the material points in px (column, row).
        t : float or array_like
            Time in s; broadcast together with `x` and `y`.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x`, `y` and `t`.
        """
        ta, shape = _rigid(x, y, t)
        step = _step(ta)
        return (
            _spread(self.u * step + self.velocity_u * ta, shape),
            _spread(self.v * step + self.velocity_v * ta, shape),
        )


@dataclass(frozen=True)
class Harmonic:
    """Rigid harmonic motion, as in the experimental verification of the thesis.

    Parameters
    ----------
    amplitude_u, amplitude_v : float
        Amplitudes in px.
    frequency : float
        Frequency in Hz.
    phase : float
        Phase in rad at ``t = 0``.

    Notes
    -----
    ``u(t) = amplitude_u * (sin(2π frequency t + phase) - sin(phase))``, likewise ``v``,
    the same for every point: eq. 6.6 of [1]_ counted from its state at ``t = 0``, so that
    it starts at rest (with the default phase 0, exactly eq. 6.6).

    References
    ----------
    .. [1] Antoš, J. "Optical measurement of displacements using subpixel image
       registration", PhD thesis, 2020, eq. (6.6).
    """

    amplitude_u: float = 0.0
    amplitude_v: float = 0.0
    frequency: float = 1.0
    phase: float = 0.0

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement of the points ``x, y`` at time ``t``.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates of the material points in px (column, row).
        t : float or array_like
            Time in s; broadcast together with `x` and `y`.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x`, `y` and `t`.
        """
        ta, shape = _rigid(x, y, t)
        s = np.sin(2.0 * np.pi * self.frequency * ta + self.phase) - math.sin(self.phase)
        return _spread(self.amplitude_u * s, shape), _spread(self.amplitude_v * s, shape)


@dataclass(frozen=True)
class UniformStrain:
    """Homogeneous normal strain about a centre, constant or growing at a constant rate.

    Parameters
    ----------
    exx, eyy : float
        Engineering normal strains along x (columns) and y (rows) at every ``t > 0``
        (from frame 1 on); at ``t = 0`` (frame 0) the material is unstrained.
    exx_rate, eyy_rate : float
        Strain rates in 1/s.
    centre : tuple of float or None
        The fixed point ``(cx, cy)`` in px. ``None`` means the frame centre,
        ``((cols - 1) / 2, (rows - 1) / 2)``, filled in by `resolve` (a `Specimen` does
        this); `displacement` refuses an unresolved centre.

    Notes
    -----
    ``u = (exx H(t) + exx_rate t) (x - cx)`` and ``v = (eyy H(t) + eyy_rate t) (y - cy)``
    with ``H(t) = 1`` for ``t > 0`` and 0 otherwise (zero at ``t = 0``); there is no
    shear. A `Specimen` renders this motion exactly: the speckle centres move with the
    field and the speckle widths stretch by ``1 + exx`` and ``1 + eyy``.
    """

    exx: float = 0.0
    eyy: float = 0.0
    exx_rate: float = 0.0
    eyy_rate: float = 0.0
    centre: tuple[float, float] | None = None

    def resolve(self, shape: tuple[int, int]) -> UniformStrain:
        """Return a copy whose centre is the centre of a frame of `shape` if it was None.

        Parameters
        ----------
        shape : tuple of int
            ``(rows, cols)`` of the frame.

        Returns
        -------
        UniformStrain
            `self` when the centre is set, else a copy with
            ``centre = ((cols - 1) / 2, (rows - 1) / 2)``.
        """
        if self.centre is not None:
            return self
        rows, cols = shape
        return replace(self, centre=((cols - 1) / 2.0, (rows - 1) / 2.0))

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement of the points ``x, y`` at time ``t``.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates of the material points in px (column, row).
        t : float or array_like
            Time in s; broadcast together with `x` and `y`.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x`, `y` and `t`.

        Raises
        ------
        InvalidInputError
            If the centre is None: give ``centre=(cx, cy)`` or call `resolve` first.
        """
        if self.centre is None:
            raise InvalidInputError(
                "UniformStrain.centre is None, which means the frame centre: give "
                "centre=(cx, cy) or call .resolve((rows, cols)) first (a Specimen does this)"
            )
        cx, cy = self.centre
        xa, ya, ta = _broadcast(x, y, t)
        step = _step(ta)
        u = (self.exx * step + self.exx_rate * ta) * (xa - cx)
        v = (self.eyy * step + self.eyy_rate * ta) * (ya - cy)
        return _array(u), _array(v)


@dataclass(frozen=True)
class Vibration:
    """Standing wave of a beam spanning the frame along x: one mode of vibration.

    Parameters
    ----------
    amplitude : float
        Amplitude in px at the antinodes.
    frequency : float
        Natural frequency in Hz.
    mode : int
        Mode number ``n >= 1``: the mode shape ``sin(n π x / length)`` has ``n - 1``
        interior nodes.
    axis : {"v", "u"}
        Direction of the displacement: ``"v"`` (vertical, bending of a horizontal beam) or
        ``"u"`` (horizontal, axial vibration).
    length : float or None
        Span in px between the supports at ``x = 0`` and ``x = length``. ``None`` means the
        frame width between the first and last pixel centres, ``cols - 1``, so that both
        edge columns are nodes; it is filled in by `resolve` (a `Specimen` does this).
    phase : float
        Phase in rad at ``t = 0``.

    Notes
    -----
    The displacement along `axis` is
    ``amplitude * sin(mode π x / length) * (sin(2π frequency t + phase) - sin(phase))``,
    counted from its state at ``t = 0`` so that the beam starts straight; the other
    component is zero. Superpose several instances for several modes. A `Specimen` moves
    each speckle with the field and stretches it by the local ``1 + ∂u/∂x``; the shear
    ``∂v/∂x`` of the bending mode does not deform the speckles (see `Specimen`).
    """

    amplitude: float = 1.0
    frequency: float = 10.0
    mode: int = 1
    axis: Literal["u", "v"] = "v"
    length: float | None = None
    phase: float = 0.0

    def __post_init__(self) -> None:
        if self.axis not in ("u", "v"):
            raise InvalidInputError(f"Vibration axis must be 'u' or 'v', got {self.axis!r}")
        if isinstance(self.mode, bool) or not isinstance(self.mode, int | np.integer):
            raise InvalidInputError(f"Vibration mode must be an integer >= 1, got {self.mode!r}")
        if self.mode < 1:
            raise InvalidInputError(f"Vibration mode must be an integer >= 1, got {self.mode!r}")
        if self.length is not None and not self.length > 0:
            raise InvalidInputError(f"Vibration length must be > 0 px, got {self.length!r}")

    def resolve(self, shape: tuple[int, int]) -> Vibration:
        """Return a copy whose length is the frame width if it was None.

        Parameters
        ----------
        shape : tuple of int
            ``(rows, cols)`` of the frame.

        Returns
        -------
        Vibration
            `self` when the length is set, else a copy with ``length = cols - 1`` (at
            least 1).
        """
        if self.length is not None:
            return self
        return replace(self, length=float(max(shape[1] - 1, 1)))

    def mode_shape(self, x: npt.ArrayLike) -> FloatArray:
        """Return the normalised mode shape ``sin(mode π x / length)`` at columns `x`.

        Parameters
        ----------
        x : array_like
            Reference x coordinates (columns) in px.

        Returns
        -------
        ndarray
            The mode shape, between -1 and 1, float64.

        Raises
        ------
        InvalidInputError
            If the length is None: give ``length`` or call `resolve` first.
        """
        if self.length is None:
            raise InvalidInputError(
                "Vibration.length is None, which means the frame width: give length=... "
                "or call .resolve((rows, cols)) first (a Specimen does this)"
            )
        return _array(np.sin(self.mode * np.pi * np.asarray(x, dtype=np.float64) / self.length))

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement of the points ``x, y`` at time ``t``.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates of the material points in px (column, row).
        t : float or array_like
            Time in s; broadcast together with `x` and `y`.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x`, `y` and `t`.

        Raises
        ------
        InvalidInputError
            If the length is None: give ``length`` or call `resolve` first.
        """
        xa, _, ta = _broadcast(x, y, t)
        w = (
            self.amplitude
            * self.mode_shape(xa)
            * (np.sin(2.0 * np.pi * self.frequency * ta + self.phase) - math.sin(self.phase))
        )
        zero = np.zeros_like(w)
        return (_array(w), zero) if self.axis == "u" else (zero, _array(w))


@dataclass(frozen=True)
class CameraJitter:
    """Rigid, random-looking but deterministic shake of the whole image (camera motion).

    Parameters
    ----------
    amplitude : float
        Root mean square of each of ``u`` and ``v`` over a long time, in px.
    seed : int
        Seed of the frequencies and weights.
    components : int
        Number of sinusoids per axis.
    frequency_range : tuple of float
        The frequencies are drawn uniformly from this range, in Hz.

    Notes
    -----
    ``u(t) = Σ_i a_i sin(2π f_i t)``, likewise ``v`` with its own draws, from
    ``np.random.default_rng(seed)``: the weights ``a_i`` of either sign. They are scaled so
    that ``sqrt(Σ_i a_i² / 2) = amplitude``, the long-run RMS of a sum of sinusoids of
    distinct frequencies. The motion is smooth in ``t``, zero at ``t = 0`` (the camera
    starts at rest), has zero mean and is the same for every point.
    """

    amplitude: float = 0.5
    seed: int = 0
    components: int = 5
    frequency_range: tuple[float, float] = (1.0, 30.0)
    _frequencies: FloatArray = field(init=False, repr=False, compare=False)
    _weights: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.amplitude >= 0:
            raise InvalidInputError(
                f"CameraJitter amplitude must be >= 0 px, got {self.amplitude!r}"
            )
        if isinstance(self.components, bool) or not isinstance(self.components, int):
            raise InvalidInputError(
                f"CameraJitter components must be an integer >= 1, got {self.components!r}"
            )
        if self.components < 1:
            raise InvalidInputError(
                f"CameraJitter components must be an integer >= 1, got {self.components!r}"
            )
        low, high = self.frequency_range
        if not 0 < low <= high:
            raise InvalidInputError(
                f"CameraJitter frequency_range must be (low, high) with 0 < low <= high Hz, "
                f"got {self.frequency_range!r}"
            )
        rng = np.random.default_rng(self.seed)
        size = (2, self.components)
        frequencies = rng.uniform(low, high, size)
        signs = rng.choice([-1.0, 1.0], size)
        weights = rng.uniform(0.5, 1.0, size)
        weights *= self.amplitude / np.sqrt(0.5 * np.sum(weights**2, axis=1, keepdims=True))
        weights *= signs
        # A frozen dataclass: derived fields are set once, here.
        object.__setattr__(self, "_frequencies", frequencies)
        object.__setattr__(self, "_weights", weights)

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Return the displacement of the points ``x, y`` at time ``t``.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates of the material points in px (column, row).
        t : float or array_like
            Time in s; broadcast together with `x` and `y`.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x`, `y` and `t`.
        """
        ta, shape = _rigid(x, y, t)
        # Phases shaped (axis, time, component), summed over the components.
        flat = ta.reshape(-1)
        arg = 2.0 * np.pi * flat[None, :, None] * self._frequencies[:, None, :]
        uv = np.sum(self._weights[:, None, :] * np.sin(arg), axis=-1)
        return _spread(uv[0].reshape(ta.shape), shape), _spread(uv[1].reshape(ta.shape), shape)


_RIGID_MOTIONS = (Translation, Harmonic, CameraJitter)


# --------------------------------------------------------------------------------------
# Analytic rendering of Gaussian speckles
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpecklePattern:
    """The speckles of a `Specimen` in the reference state (read-only arrays).

    Parameters
    ----------
    x, y : ndarray
        Centres in px (column, row), shape ``(K,)``.
    sigma : ndarray
        Gaussian standard deviations in px, shape ``(K,)``.
    amplitude : ndarray
        Peak intensities in grey levels of the output bit depth, of either sign,
        shape ``(K,)``.

    Notes
    -----
    The noise-free reference image is ``background + render_speckles(shape, x, y, sigma,
    sigma, amplitude, truncate=..., sampling=...)``.
    """

    x: FloatArray
    y: FloatArray
    sigma: FloatArray
    amplitude: FloatArray


def _profiles(
    frac: FloatArray, sigma: FloatArray, w: int, truncate: float, sampling: str
) -> FloatArray:
    """Return the 1-D profiles of speckles over their windows, shaped (2w, K).

    A speckle whose centre is at ``floor + frac`` covers the window of pixels
    ``floor - w + 1 .. floor + w``; pixels whose centre is farther than ``truncate * sigma``
    from the speckle's (``truncate * sigma + 1/2`` for area sampling) get zero. The
    speckle axis is last so that the arithmetic runs over long contiguous rows.
    """
    offsets = np.arange(-w + 1, w + 1, dtype=np.float64)
    d = offsets[:, None] - frac[None, :]  # pixel centre minus speckle centre
    if sampling == "area":
        # Keep every pixel that overlaps the cut-off interval, so the tail lost is the
        # same as for point sampling.
        inside = np.abs(d) <= truncate * sigma + 0.5
        # Exact mean over the pixel of exp(-s²/2σ²): σ√(π/2) [erf((d+½)/σ√2) - erf((d-½)/σ√2)].
        edges = np.empty((2 * w + 1, frac.size), dtype=np.float64)
        np.subtract(d, 0.5, out=edges[:-1])
        np.add(d[-1], 0.5, out=edges[-1])
        edges *= 1.0 / (math.sqrt(2.0) * sigma)
        e = np.asarray(special.erf(edges), dtype=np.float64)
        g = e[1:] - e[:-1]
        g *= math.sqrt(math.pi / 2.0) * sigma
        g *= inside
        return g
    np.square(d, out=d)
    d *= -0.5 / (sigma * sigma)
    inside = d >= -0.5 * truncate * truncate  # the same as |pixel - centre| <= truncate σ
    np.exp(d, out=d)
    d *= inside
    return d


def _per_speckle(value: npt.ArrayLike, name: str, count: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(count, float(arr))
    if arr.shape != (count,):
        raise InvalidInputError(
            f"{name} must be a scalar or hold one value per speckle ({count}), got shape "
            f"{arr.shape}"
        )
    return arr


def render_speckles(
    shape: tuple[int, int],
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    sigma_x: npt.ArrayLike,
    sigma_y: npt.ArrayLike,
    amplitude: npt.ArrayLike,
    *,
    truncate: float = 4.0,
    sampling: Literal["point", "area"] = "point",
) -> FloatArray:
    """Render a sum of axis-aligned Gaussian speckles, analytically, on a pixel grid.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)`` of the image.
    x, y : array_like
        Speckle centres in px (column, row), shape ``(K,)``; any real values, speckles
        outside the image contribute only their part that falls inside.
    sigma_x, sigma_y : array_like
        Standard deviations in px along x and y, broadcast to ``(K,)``, > 0.
    amplitude : array_like
        Peak values, broadcast to ``(K,)``.
    truncate : float
        Each speckle is cut off at ``truncate`` standard deviations from its centre, along
        each axis, like `scipy.ndimage.gaussian_filter`: a pixel whose centre is farther
        (for ``"area"``, a pixel that does not overlap the interval) gets nothing from it.
    sampling : {"point", "area"}
        ``"point"`` evaluates the Gaussians at the pixel centres; ``"area"`` gives the
        exact mean of each Gaussian over the pixel square (with ``erf``), as a camera pixel
        integrates light. ``"area"`` is a few times slower.

    Returns
    -------
    ndarray
        float64 image of `shape`:
        ``I[r, c] = Σ_k amplitude_k g((c - x_k) / sigma_x_k) g((r - y_k) / sigma_y_k)`` with
        ``g(s) = exp(-s² / 2)`` (or its pixel mean), over the speckles within the cut-off.

    Raises
    ------
    InvalidInputError
        If the arrays do not have one value per speckle, a width is not > 0, a centre is
        not finite, or an option is out of range.

    Notes
    -----
    Each speckle is separable, ``g_x ⊗ g_y``, and contributes only to a window of ``2w x
    2w`` pixels around its centre (``w > truncate * max(sigma)``). The speckles are
    grouped into tiles of ``2w x 2w`` pixels by the position of their centre, and each
    tile's contribution is one small matrix product ``G_y^T diag(a) G_x`` of the stacked
    1-D profiles; the tiles, which overlap their neighbours by their halo, are then added
    together. This is exact (no approximation beyond the cut-off) and vectorised: there is
    no Python loop over speckles. Pixels whose centre is beyond the cut-off of a speckle
    get nothing from it, whatever the window, so a translation by whole pixels shifts the
    image exactly.
    """
    rows, cols = _check_shape(shape)
    if not truncate > 0:
        raise InvalidInputError(f"truncate must be > 0 standard deviations, got {truncate!r}")
    if sampling not in ("point", "area"):
        raise InvalidInputError(f"sampling must be 'point' or 'area', got {sampling!r}")
    xs = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if xs.ndim != 1:
        raise InvalidInputError(f"x must be one-dimensional, one value per speckle, got {xs.shape}")
    count = xs.size
    ys = _per_speckle(y, "y", count)
    sx = _per_speckle(sigma_x, "sigma_x", count)
    sy = _per_speckle(sigma_y, "sigma_y", count)
    amp = _per_speckle(amplitude, "amplitude", count)
    if count and not (np.all((sx > 0) & (sx < np.inf)) and np.all((sy > 0) & (sy < np.inf))):
        raise InvalidInputError("speckle widths sigma_x and sigma_y must all be finite and > 0 px")
    if count and not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise InvalidInputError("speckle centres x and y must all be finite")
    image = np.zeros((rows, cols), dtype=np.float64)
    if count == 0:
        return image

    reach = truncate * max(float(sx.max()), float(sy.max())) + (0.5 if sampling == "area" else 0.0)
    w = math.floor(reach) + 1
    fx = np.floor(xs)
    fy = np.floor(ys)
    keep = (fx >= -w) & (fx <= cols + w - 2) & (fy >= -w) & (fy <= rows + w - 2)
    if not np.any(keep):
        return image

    # Tiles of T = 2w pixels, indexed by the floor of the centre shifted by w (>= 0). A
    # speckle whose shifted floor is tile * T + l puts its window at local indices
    # l .. l + 2w - 1 < 2T of its tile, so each tile spans P = 2T local pixels; local index
    # j of tile t is the canvas index t * T + j, and canvas index 2w - 1 is pixel 0.
    size = 2 * w
    period = 2 * size
    ntx = (cols + 2 * w - 2) // size + 1
    nty = (rows + 2 * w - 2) // size + 1
    ntiles = ntx * nty
    ux = fx[keep].astype(np.intp) + w
    uy = fy[keep].astype(np.intp) + w
    tx = ux // size
    ty = uy // size
    tile = ty * ntx + tx
    # Radix sort for small integer types is an order of magnitude faster.
    order = np.argsort(tile.astype(np.uint16) if ntiles < 2**16 else tile, kind="stable")
    chosen = np.flatnonzero(keep)[order]
    tile, ux, uy, tx, ty = tile[order], ux[order], uy[order], tx[order], ty[order]
    counts = np.bincount(tile, minlength=ntiles)
    kmax = int(counts.max())
    slot = np.arange(tile.size) - (np.cumsum(counts) - counts)[tile]
    base = (tile * kmax + slot) * period

    gx = _profiles(xs[chosen] - fx[chosen], sx[chosen], w, truncate, sampling)
    gy = _profiles(ys[chosen] - fy[chosen], sy[chosen], w, truncate, sampling)
    gy *= amp[chosen]
    window = np.arange(size)[:, None]
    gx_tiles = np.zeros((ntiles, kmax, period), dtype=np.float64)
    gy_tiles = np.zeros((ntiles, kmax, period), dtype=np.float64)
    gx_tiles.reshape(-1)[base + (ux - tx * size) + window] = gx
    gy_tiles.reshape(-1)[base + (uy - ty * size) + window] = gy
    tiles = np.matmul(gy_tiles.transpose(0, 2, 1), gx_tiles)

    # Overlap-add: split every tile into 2 x 2 blocks of T x T and add each block to the
    # block grid of the canvas, four vectorised additions.
    blocks = tiles.reshape(nty, ntx, 2, size, 2, size)
    canvas = np.zeros(((nty + 1) * size, (ntx + 1) * size), dtype=np.float64)
    grid = canvas.reshape(nty + 1, size, ntx + 1, size)
    for p in range(2):
        for q in range(2):
            grid[p : p + nty, :, q : q + ntx, :] += blocks[:, :, p, :, q, :].transpose(0, 2, 1, 3)
    o = 2 * w - 1
    image[...] = canvas[o : o + rows, o : o + cols]
    return image


# --------------------------------------------------------------------------------------
# The specimen
# --------------------------------------------------------------------------------------


def _check_shape(shape: Any) -> tuple[int, int]:
    try:
        rows, cols = (int(n) for n in shape)
    except (TypeError, ValueError):
        raise InvalidInputError(f"shape must be (rows, cols), got {shape!r}") from None
    if rows < 1 or cols < 1 or (rows, cols) != tuple(shape):
        raise InvalidInputError(f"shape must be two positive integers (rows, cols), got {shape!r}")
    return rows, cols


def _positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from None
    ok = number >= 0 if allow_zero else number > 0
    if not (ok and math.isfinite(number)):
        bound = ">= 0" if allow_zero else "> 0"
        raise InvalidInputError(f"{name} must be a finite number {bound}, got {value!r}")
    return number


class Specimen:
    """A simulated speckled specimen under prescribed motion, with exact ground truth.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)`` of the images; non-square by default so that swapped axes show.
    motions : Motion or iterable of Motion
        The motions, superposed: the displacement is the sum of theirs. Each motion with a
        ``resolve(shape)`` method (`UniformStrain`, `Vibration`) is resolved against
        `shape` first; the resolved models are in `motions`.
    speckle_size : float
        Mean Gaussian standard deviation of the speckles in px; individual speckles vary by
        the factor ``1 ± size_spread`` (uniformly).
    density : float
        Mean number of speckle centres per ``speckle_size²`` of area, so that the look of
        the pattern does not depend on its scale. 0.2 gives a fully covered pattern.
    contrast : float
        Standard deviation of the noise-free intensity as a fraction of the full scale
        ``2**bit_depth - 1``. With the default 0.15 and mid-grey background, about 0.3 %
        of the pixels clip at 8 bits.
    background : float
        Mean intensity as a fraction of the full scale.
    noise : float
        Standard deviation of the additive Gaussian noise, in grey levels of the output
        bit depth (so 2.0 means 2 levels of 0-255 at 8 bits and 2 levels of 0-4095 at 12).
    bit_depth : {8, 10, 12, 14, 16}
        Output range ``0 .. 2**bit_depth - 1``; uint8 for 8 bits, uint16 otherwise.
    quantize : bool
        Round and clip to the bit depth (the default). ``False`` returns float64 images in
        grey levels of the bit depth, neither rounded nor clipped: the exact analytic
        values, for tests.
    seed : int
        Seed of the pattern and of the noise (``>= 0``).
    fps : float
        Frame rate in Hz: ``frame(i)`` is the image at ``t = i / fps``.
    margin : float
        The pattern extends this far (px) beyond every edge of the frame, so that motion
        brings new pattern into view instead of an empty border. Displacements up to about
        ``margin - 3 * speckle_size`` show no edge.
    size_spread : float
        Relative spread of the speckle sizes, ``0 <= size_spread < 1``.
    truncate : float
        Cut-off of each speckle in standard deviations (see `render_speckles`); the
        discarded tail is below ``exp(-truncate² / 2)`` of a speckle's peak
        (3e-4 at 4).
    sampling : {"point", "area"}
        ``"point"`` samples the pattern at the pixel centres; ``"area"`` averages it over
        each pixel, exactly (see `render_speckles`).

    Notes
    -----
    *Pattern.* Speckle centres are uniformly random over the frame plus the margin.
    Speckles are bright or dark with equal probability (peak ``±a``, ``a`` uniform in
    ``[0.5, 1]`` times a scale) on a mid-grey background; the scale is set so that the
    intensity has the standard deviation `contrast`. The overlapping speckles of random
    sign give a near-Gaussian histogram spread well over the range, little clipping, a
    high mean intensity gradient and no preferred direction.

    *Motion.* A speckle centred at ``c`` in the reference is drawn at ``c + d(c, t)``,
    where ``d`` is `displacement`, and its widths are multiplied by the local stretches
    ``1 + ∂u/∂x`` and ``1 + ∂v/∂y``, computed by central differences of `displacement`
    (exactly 1 for the rigid `Translation`, `Harmonic` and `CameraJitter`).
    For translations and uniform strains the rendered image is therefore exactly the
    reference pattern mapped by the motion; for non-uniform motions each speckle follows
    the field to first order. Shear (``∂u/∂y``, ``∂v/∂x``) does not deform the speckles,
    and the peak intensity of a speckle is kept (a painted dot that is stretched stays as
    dark). The pattern exists only within the margin; beyond it the background shows.

    *Rendering.* `render_speckles`: the moved Gaussians are evaluated at the pixel
    centres (``sampling="point"``, the default) or averaged exactly over the pixels
    (``"area"``); noise is then added, and the result rounded and clipped to the bit
    depth unless `quantize` is False. A 640 x 480 frame takes about 20-30 ms on two
    cores.

    *Noise.* Each image gets its own noise stream, so noise is reproducible and
    independent between images: ``frame(i)`` and ``render(t, index=i)`` draw from
    ``np.random.default_rng([seed, 1, i])``; `reference` from
    ``np.random.default_rng([seed, 2])``, independent of every frame; ``render(t)``
    without an index from a stream keyed by the bits of ``t``. The pattern itself comes
    from ``np.random.default_rng([seed, 0])`` and does not depend on the noise settings,
    so two specimens that differ only in `noise` have the same pattern.

    Examples
    --------
    >>> specimen = Specimen((240, 320), motions=[Translation(u=0.25)], noise=1.0)
    >>> specimen.frame(0).shape, specimen.dtype
    ((240, 320), dtype('uint8'))
    >>> [float(a) for a in specimen.displacement(10.0, 20.0, 0.0)]  # frame 0: at rest
    [0.0, 0.0]
    >>> [float(a) for a in specimen.displacement(10.0, 20.0, 0.01)]  # frame 1 on
    [0.25, 0.0]
    """

    def __init__(
        self,
        shape: tuple[int, int] = (480, 640),
        *,
        motions: Motion | Iterable[Motion] = (),
        speckle_size: float = 2.0,
        density: float = 0.2,
        contrast: float = 0.15,
        background: float = 0.5,
        noise: float = 0.0,
        bit_depth: int = 8,
        quantize: bool = True,
        seed: int = 0,
        fps: float = 100.0,
        margin: float = 64.0,
        size_spread: float = 0.3,
        truncate: float = 4.0,
        sampling: Literal["point", "area"] = "point",
    ) -> None:
        self._shape = _check_shape(shape)
        rows, cols = self._shape
        if isinstance(bit_depth, bool) or bit_depth not in BIT_DEPTHS:
            raise InvalidInputError(f"bit_depth must be one of {BIT_DEPTHS}, got {bit_depth!r}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InvalidInputError(f"seed must be an integer >= 0, got {seed!r}")
        if sampling not in ("point", "area"):
            raise InvalidInputError(f"sampling must be 'point' or 'area', got {sampling!r}")
        if not 0 <= float(size_spread) < 1:
            raise InvalidInputError(f"size_spread must be in [0, 1), got {size_spread!r}")
        speckle_size = _positive(speckle_size, "speckle_size")
        density = _positive(density, "density", allow_zero=True)
        contrast = _positive(contrast, "contrast", allow_zero=True)
        self._noise = _positive(noise, "noise", allow_zero=True)
        self._fps = _positive(fps, "fps")
        self._margin = _positive(margin, "margin", allow_zero=True)
        self._truncate = _positive(truncate, "truncate")
        if not math.isfinite(float(background)):
            raise InvalidInputError(f"background must be finite, got {background!r}")
        self._bit_depth = int(bit_depth)
        self._quantize = bool(quantize)
        self._seed = int(seed)
        self._sampling: Literal["point", "area"] = sampling
        self._max_value = float(2**self._bit_depth - 1)
        self._background = float(background) * self._max_value

        if isinstance(motions, Motion):
            motions = (motions,)
        resolved: list[Motion] = []
        for motion in motions:
            if not isinstance(motion, Motion):
                raise InvalidInputError(
                    f"motions must have a displacement(x, y, t) method, got {motion!r}"
                )
            resolved.append(
                motion.resolve(self._shape) if isinstance(motion, _Resolvable) else motion
            )
        self._motions = tuple(resolved)
        # Rigid motions do not deform the speckles: no need to differentiate them.
        self._rigid = all(type(m) in _RIGID_MOTIONS for m in self._motions)

        # The pattern: uniform centres over the frame and the margin, in pixel-edge bounds.
        rng = np.random.default_rng([self._seed, _PATTERN_STREAM])
        x0, x1 = -0.5 - self._margin, cols - 0.5 + self._margin
        y0, y1 = -0.5 - self._margin, rows - 0.5 + self._margin
        area = (x1 - x0) * (y1 - y0)
        count = round(density * area / speckle_size**2)
        xs = rng.uniform(x0, x1, count)
        ys = rng.uniform(y0, y1, count)
        sigma = speckle_size * rng.uniform(1.0 - size_spread, 1.0 + size_spread, count)
        amp = rng.choice([-1.0, 1.0], count) * rng.uniform(0.5, 1.0, count)
        # Variance of a Poisson sum of Gaussians of peak a and width σ: n E[a² π σ²].
        variance = count / area * float(np.mean(amp**2 * np.pi * sigma**2)) if count else 0.0
        if variance > 0:
            amp *= contrast * self._max_value / math.sqrt(variance)
        for arr in (xs, ys, sigma, amp):
            arr.flags.writeable = False
        self._pattern = SpecklePattern(x=xs, y=ys, sigma=sigma, amplitude=amp)

    # -- properties --------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the images."""
        return self._shape

    @property
    def fps(self) -> float:
        """Frame rate in Hz."""
        return self._fps

    @property
    def bit_depth(self) -> int:
        """Bits per pixel of the output."""
        return self._bit_depth

    @property
    def dtype(self) -> np.dtype[Any]:
        """The dtype of the images: uint8 (8 bits), uint16 (more), float64 (unquantized)."""
        if not self._quantize:
            return np.dtype(np.float64)
        return np.dtype(np.uint8) if self._bit_depth == 8 else np.dtype(np.uint16)

    @property
    def max_value(self) -> int:
        """The full scale, ``2**bit_depth - 1``."""
        return int(self._max_value)

    @property
    def noise(self) -> float:
        """Standard deviation of the noise in grey levels of the output bit depth."""
        return self._noise

    @property
    def margin(self) -> float:
        """Width in px of the pattern beyond each edge of the frame."""
        return self._margin

    @property
    def motions(self) -> tuple[Motion, ...]:
        """The motions, resolved against the frame shape."""
        return self._motions

    @property
    def speckles(self) -> SpecklePattern:
        """The reference speckles (read-only arrays), for brute-force checks."""
        return self._pattern

    def __repr__(self) -> str:
        rows, cols = self._shape
        return (
            f"Specimen(shape=({rows}, {cols}), motions={list(self._motions)!r}, "
            f"speckles={self._pattern.x.size}, noise={self._noise}, "
            f"bit_depth={self._bit_depth}, fps={self._fps})"
        )

    # -- ground truth ------------------------------------------------------------------

    def displacement(
        self, x: npt.ArrayLike, y: npt.ArrayLike, t: float
    ) -> tuple[FloatArray, FloatArray]:
        """Return the true displacement of material points: the sum of all motions.

        Parameters
        ----------
        x, y : array_like
            Reference coordinates in px (column, row), broadcast together.
        t : float
            Time in s.

        Returns
        -------
        u, v : ndarray
            Displacements in px, float64, of the broadcast shape of `x` and `y`: the
            point at ``(x, y)`` in the reference is at ``(x + u, y + v)`` at time `t`.
        """
        xa, ya = np.broadcast_arrays(
            np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        )
        u = np.zeros(xa.shape, dtype=np.float64)
        v = np.zeros(xa.shape, dtype=np.float64)
        for motion in self._motions:
            du, dv = motion.displacement(xa, ya, t)
            u += du
            v += dv
        return u, v

    # -- images ------------------------------------------------------------------------

    def render(self, t: float, *, index: int | None = None) -> npt.NDArray[Any]:
        """Return the image at time `t`.

        Parameters
        ----------
        t : float
            Time in s.
        index : int, optional
            Frame index ``>= 0`` that keys the noise stream (see Notes of `Specimen`);
            without it the noise is keyed by `t`.

        Returns
        -------
        ndarray
            Image of `shape` and `dtype`.

        Raises
        ------
        InvalidInputError
            If the motion folds the material (a stretch ``<= 0``) or is not finite.
        """
        if index is not None and (
            isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0
        ):
            raise InvalidInputError(f"index must be an integer >= 0, got {index!r}")
        t = float(t)
        if index is not None:
            key = [self._seed, _FRAME_NOISE_STREAM, int(index)]
        else:
            bits = int(np.float64(t).view(np.uint64))
            key = [self._seed, _TIME_NOISE_STREAM, bits >> 32, bits & 0xFFFFFFFF]
        return self._render(t, key, moved=True)

    def frame(self, index: int) -> npt.NDArray[Any]:
        """Return frame `index`, the image at ``t = index / fps``.

        Parameters
        ----------
        index : int
            Frame index ``>= 0``.

        Returns
        -------
        ndarray
            Image of `shape` and `dtype`.
        """
        return self.render(index / self._fps, index=index)

    def reference(self) -> npt.NDArray[Any]:
        """Return the undeformed pattern (zero displacement) with its own noise.

        Returns
        -------
        ndarray
            Image of `shape` and `dtype`.

        Notes
        -----
        The noise of the reference is drawn from a stream of its own, independent of the
        noise of every frame. Every built-in motion is at rest at ``t = 0``, so
        ``frame(0)`` shows the same pattern but with other noise.
        """
        return self._render(0.0, [self._seed, _REFERENCE_NOISE_STREAM], moved=False)

    def frames(self, count: int | None = None, *, start: int = 0) -> Iterator[npt.NDArray[Any]]:
        """Yield frames ``start, start + 1, ...``: `count` of them, or endlessly.

        Parameters
        ----------
        count : int, optional
            Number of frames; ``None`` for an endless stream.
        start : int
            Index of the first frame.

        Yields
        ------
        ndarray
            ``frame(start)``, ``frame(start + 1)``, ...
        """
        if count is not None and (isinstance(count, bool) or count < 0):
            raise InvalidInputError(f"count must be None or an integer >= 0, got {count!r}")
        index = start
        while count is None or index < start + count:
            yield self.frame(index)
            index += 1

    def _stretches(self, x: FloatArray, y: FloatArray, t: float) -> tuple[FloatArray, FloatArray]:
        # 1 + du/dx and 1 + dv/dy by central differences (exact for linear fields).
        h = _JACOBIAN_STEP
        u_right, _ = self.displacement(x + h, y, t)
        u_left, _ = self.displacement(x - h, y, t)
        _, v_down = self.displacement(x, y + h, t)
        _, v_up = self.displacement(x, y - h, t)
        return 1.0 + (u_right - u_left) / (2.0 * h), 1.0 + (v_down - v_up) / (2.0 * h)

    def _render(self, t: float, key: list[int], *, moved: bool) -> npt.NDArray[Any]:
        pattern = self._pattern
        xs, ys = pattern.x, pattern.y
        sx: FloatArray = pattern.sigma
        sy: FloatArray = pattern.sigma
        if moved and self._motions:
            u, v = self.displacement(xs, ys, t)
            if self._rigid:
                stretch_x = stretch_y = np.ones_like(u)
            else:
                stretch_x, stretch_y = self._stretches(xs, ys, t)
            if not (np.all(stretch_x > 0) and np.all(stretch_y > 0)):
                raise InvalidInputError(
                    f"the motion at t={t} folds the material (a stretch 1 + du/dx or "
                    f"1 + dv/dy is <= 0, or not finite); reduce the strain or amplitude"
                )
            xs = xs + u
            ys = ys + v
            sx = pattern.sigma * stretch_x
            sy = pattern.sigma * stretch_y
            if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
                raise InvalidInputError(f"the displacement at t={t} is not finite")
        image = render_speckles(
            self._shape,
            xs,
            ys,
            sx,
            sy,
            pattern.amplitude,
            truncate=self._truncate,
            sampling=self._sampling,
        )
        image += self._background
        if self._noise > 0:
            rng = np.random.default_rng(key)
            # float32 draws are twice as fast and as good for noise.
            noise = rng.standard_normal(self._shape, dtype=np.float32)
            noise *= np.float32(self._noise)
            image += noise
        if not self._quantize:
            return image
        np.rint(image, out=image)
        np.clip(image, 0.0, self._max_value, out=image)
        return image.astype(self.dtype)
