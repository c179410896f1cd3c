"""The curated public surface of `rtcorr` (DESIGN.md): nothing more, nothing less."""

from __future__ import annotations

import rtcorr

EXPECTED = {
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
}


def test_exported_members() -> None:
    assert set(rtcorr.__all__) == EXPECTED
    for name in rtcorr.__all__:
        assert getattr(rtcorr, name) is not None
    public = {name for name in dir(rtcorr) if not name.startswith("_")}
    assert public - {"app", "core", "io"} <= EXPECTED


def test_errors_form_one_tree() -> None:
    assert issubclass(rtcorr.InvalidInputError, rtcorr.RtcorrError)
    assert issubclass(rtcorr.InvalidInputError, ValueError)
    assert issubclass(rtcorr.SubsetOutOfBoundsError, ValueError)
    assert issubclass(rtcorr.DegenerateSubsetWarning, rtcorr.RtcorrWarning)
    assert issubclass(rtcorr.RtcorrWarning, UserWarning)
