"""rtcorr: real-time optical measurement of displacements and strains.

The curated public API; everything else is reachable through its subpackages.
"""

from rtcorr._version import __version__
from rtcorr.core.errors import (
    DegenerateSubsetWarning,
    InvalidInputError,
    RtcorrError,
    RtcorrWarning,
    SubsetOutOfBoundsError,
)
from rtcorr.core.gauges import Extensometer, Point, Scale
from rtcorr.core.registration import (
    PreparedReferences,
    Registration,
    RegistrationBatch,
    prepare_references,
    register,
    register_many,
)
from rtcorr.core.tracking import Sample, Tracker
from rtcorr.io.recorders import read_results
from rtcorr.io.sources import open_source

__all__ = [
    "DegenerateSubsetWarning",
    "Extensometer",
    "InvalidInputError",
    "Point",
    "PreparedReferences",
    "Registration",
    "RegistrationBatch",
    "RtcorrError",
    "RtcorrWarning",
    "Sample",
    "Scale",
    "SubsetOutOfBoundsError",
    "Tracker",
    "__version__",
    "open_source",
    "prepare_references",
    "read_results",
    "register",
    "register_many",
]
