"""A simulated outdoor site: a slope creeping past a crack, under changing light, shaken.

The scene of the monitoring tests, benchmark and guide (docs/monitoring.md): a 640 × 480
speckle view (`rtcorr.core.synthetic.Specimen`, rendered analytically, so the truth is
exact) in three parts:

* ``x < 200``: stable rock, where the reference point (``fixed``) sits;
* ``200 ≤ x < 400``: a block creeping downwards, ``v = creep_px_per_day · t``;
* ``x ≥ 400``: a block beyond a crack, creeping with the first and opening the crack to
  the right, ``u = opening_px_per_day · t``.

The blocks meet in bands 20 px wide where the motion passes smoothly from one to the next.

Every image is also moved as a whole by the camera's shake (a few tenths of a px, a new
draw each image, known) and lit anew: ``gain · I + offset`` with the gain in 0.4-1.6 and
the offset in ±30 grey levels, plus a left-to-right gradient of up to ±10 levels: the
sun and the clouds, day and night. `SceneImage.truth` gives the displacement
of each named point relative to the stable rock, the quantity a site measures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from rtcorr.core.synthetic import Specimen

__all__ = ["POINTS", "SITE_CONFIG", "SceneImage", "SiteScene"]

#: The scene's points: (x, y) of the stable rock, the creeping block, the block beyond.
POINTS = {"fixed": (80.0, 80.0), "p1": (320.0, 200.0), "p2": (480.0, 360.0)}
#: A site's measurement of the scene (SITE.toml without its [monitoring] and alerts): the
#: rock's point takes the shake out, the crack is an extensometer across it.
SITE_CONFIG = (
    """subset = 64
upsample = 1000
reference_point = "fixed"
"""
    + "".join(
        f'\n[[points]]\nname = "{name}"\nx = {x:g}\ny = {y:g}\n' for name, (x, y) in POINTS.items()
    )
    + """
[[extensometers]]
name = "crack"
a = "p1"
b = "p2"
"""
)
_DAY_S = 86400.0


@dataclass(frozen=True)
class SceneImage:
    """One image of the scene and what it shows.

    Attributes
    ----------
    pixels : ndarray of uint8, shape (480, 640)
    hours : float
        Hours since the first image.
    shake : tuple of float
        The camera's displacement of the whole view, px (u, v).
    gain, offset, gradient : float
        The light: ``gain · I + offset``, plus ``gradient`` grey levels from the left edge
        to the right.
    truth : dict of str to tuple of float
        Each point's (u, v) relative to the stable rock, px.
    """

    pixels: npt.NDArray[np.uint8]
    hours: float
    shake: tuple[float, float]
    gain: float
    offset: float
    gradient: float
    truth: dict[str, tuple[float, float]]


def _ramp(x: npt.NDArray[np.float64], edge: float, width: float = 20.0) -> Any:
    s = np.clip((x - edge + width / 2) / width, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclass(frozen=True)
class _Creep:
    creep: float
    opening: float
    shake_u: float
    shake_v: float

    def displacement(self, x: Any, y: Any, t: Any) -> tuple[Any, Any]:
        x = np.asarray(x, dtype=np.float64)
        days = np.asarray(t, dtype=np.float64) / _DAY_S
        # Bands 20 px wide, far from every subset, carry each step smoothly: a sharp step
        # would stretch the few speckles on it without bound.
        moving = _ramp(x, 200.0)
        beyond = _ramp(x, 400.0)
        u = beyond * self.opening * days + self.shake_u
        v = moving * self.creep * days + self.shake_v
        return u + 0.0 * np.asarray(y), v + 0.0 * np.asarray(y)


class SiteScene:
    """The simulated site (see the module notes).

    Parameters
    ----------
    creep_px_per_day, opening_px_per_day : float
        The blocks' rates.
    shake_px : float
        Largest camera shake, px, each component.
    light : bool
        Change the light from image to image (gain 0.4-1.6, offset ±30, a gradient).
    noise : float
        Camera noise σ, grey levels.
    background, contrast : float
        The pattern's mean and standard deviation as fractions of 255 under the light of
        the reference. The defaults leave room for the lightest and darkest light of the
        ranges: hardly a pixel clips (a camera's exposure control keeps it so).
    seed : int
        Seed of the pattern, the shake and the light.
    """

    shape = (480, 640)

    def __init__(
        self,
        *,
        creep_px_per_day: float = 0.8,
        opening_px_per_day: float = 0.3,
        shake_px: float = 0.4,
        light: bool = True,
        noise: float = 0.5,
        background: float = 0.41,
        contrast: float = 0.038,
        seed: int = 5,
    ) -> None:
        self.background = background
        self.contrast = contrast
        self.creep = creep_px_per_day
        self.opening = opening_px_per_day
        self.shake_px = shake_px
        self.light = light
        self.noise = noise
        self.seed = seed

    def image(
        self,
        index: int,
        *,
        hours: float | None = None,
        light: tuple[float, float, float] | None = None,
    ) -> SceneImage:
        """Return image `index`, taken `hours` after the first (default: `index` hours).

        Image 0 is the reference state (no creep, no shake, the light of noon). `light`,
        ``(gain, offset, gradient)``, sets the light instead of the random draw.
        """
        hours = float(index) if hours is None else float(hours)
        rng = np.random.default_rng([self.seed, 7, index])
        if index == 0:
            shake = (0.0, 0.0)
        else:
            shake = tuple(float(s) for s in rng.uniform(-self.shake_px, self.shake_px, 2))
        if self.light and index > 0:
            # Day and night, sun and cloud: gain and offset anywhere in their ranges, a
            # gradient of ±10 levels across the view.
            gain = float(rng.uniform(0.4, 1.6))
            offset = float(rng.uniform(-30, 30))
            gradient = float(rng.uniform(-10, 10))
        else:
            gain, offset, gradient = 1.0, 0.0, 0.0
        if light is not None:
            gain, offset, gradient = (float(value) for value in light)
        motion = _Creep(self.creep, self.opening, shake[0], shake[1])
        specimen = Specimen(
            self.shape,
            motions=[motion],
            speckle_size=2.0,
            background=self.background,
            contrast=self.contrast,
            noise=0.0,
            quantize=False,
            seed=self.seed,
            margin=16.0,
        )
        grey = specimen.render(hours * 3600.0, index=index)
        ramp = np.linspace(0.0, 1.0, self.shape[1])[None, :] * gradient
        lit = gain * grey + offset + ramp
        lit = lit + rng.normal(0.0, self.noise, lit.shape)
        pixels = np.clip(np.rint(lit), 0, 255).astype(np.uint8)
        days = hours / 24.0
        truth = {
            "fixed": (0.0, 0.0),
            "p1": (0.0, self.creep * days),
            "p2": (self.opening * days, self.creep * days),
        }
        return SceneImage(pixels, hours, shake, gain, offset, gradient, truth)
