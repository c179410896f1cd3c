"""Input checks shared by the core: one place for the messages users read."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rtcorr.core.errors import InvalidInputError

__all__ = ["as_image", "as_stack", "compute_dtype", "positive_int"]

_COLOUR_HINT = (
    "convert it to grey first, for example with `image.mean(axis=-1)` or "
    "`skimage.color.rgb2gray(image)`"
)


def compute_dtype(*arrays: NDArray[Any]) -> np.dtype[np.floating[Any]]:
    """Return the float dtype the registration computes in for these inputs.

    float32 and float16 inputs, and integers of up to 16 bits (all camera data), are
    computed in float32: its 24-bit mantissa holds every grey level exactly. Anything
    else is computed in float64.
    """
    for array in arrays:
        dtype = array.dtype
        if dtype.kind == "f" and dtype.itemsize <= 4:
            continue
        if dtype.kind in "ui" and dtype.itemsize <= 2:
            continue
        return np.dtype(np.float64)
    return np.dtype(np.float32)


def _check_dtype(array: NDArray[Any], name: str) -> None:
    if array.dtype.kind not in "uif":
        raise InvalidInputError(
            f"{name} must hold integer or real grey levels, got dtype {array.dtype}"
        )


def as_image(array: Any, name: str) -> NDArray[Any]:
    """Return `array` as a 2-D grey image, refusing colour with a hint."""
    image = np.asarray(array)
    _check_dtype(image, name)
    if image.ndim == 3 and image.shape[-1] in (3, 4):
        raise InvalidInputError(f"{name} is a colour image of shape {image.shape}; {_COLOUR_HINT}")
    if image.ndim != 2:
        raise InvalidInputError(
            f"{name} must be a 2-D grey image indexed [row, col], got shape {image.shape}"
        )
    if min(image.shape) < 4:
        raise InvalidInputError(f"{name} is too small to register: shape {image.shape}")
    return image


def as_stack(array: Any, name: str) -> NDArray[Any]:
    """Return `array` as a stack of K grey subsets shaped (K, rows, cols)."""
    stack = np.asarray(array)
    _check_dtype(stack, name)
    if stack.ndim == 4 and stack.shape[-1] in (3, 4):
        raise InvalidInputError(
            f"{name} is a stack of colour subsets of shape {stack.shape}; {_COLOUR_HINT}"
        )
    if stack.ndim != 3:
        raise InvalidInputError(
            f"{name} must be a stack of subsets shaped (K, N, N), got shape {stack.shape}"
        )
    if min(stack.shape[1:]) < 4:
        raise InvalidInputError(f"{name} holds subsets too small to register: {stack.shape}")
    return stack


def positive_int(value: Any, name: str) -> int:
    """Return `value` as an int >= 1, or say what was wrong."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidInputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
