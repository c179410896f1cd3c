"""Exceptions and warnings raised by rtcorr.

The tree is small on purpose::

    RtcorrError                      base of everything rtcorr raises
    ├── InvalidInputError (ValueError)    an argument is wrong: shape, dtype, colour, name
    └── SubsetOutOfBoundsError (ValueError)  a subset does not fit in the frame
    RtcorrWarning (UserWarning)      base of everything rtcorr warns
    └── DegenerateSubsetWarning      a subset cannot be registered (featureless,
                                     saturated, non-finite): its result is NaN

A degenerate subset in a live stream is not an error: the measurement goes on and the
subset shows as a gap (NaN with a low quality figure), never as a carried value.
"""

from __future__ import annotations

__all__ = [
    "DegenerateSubsetWarning",
    "InvalidInputError",
    "RtcorrError",
    "RtcorrWarning",
    "SubsetOutOfBoundsError",
]


class RtcorrError(Exception):
    """Base class of the errors raised by rtcorr."""


class InvalidInputError(RtcorrError, ValueError):
    """An argument has the wrong shape, dtype, value or name."""


class SubsetOutOfBoundsError(RtcorrError, ValueError):
    """A subset placed at a point does not fit inside the frame."""


class RtcorrWarning(UserWarning):
    """Base class of the warnings issued by rtcorr."""


class DegenerateSubsetWarning(RtcorrWarning):
    """A subset is featureless, saturated or not finite; its result is NaN."""
