"""The synthetic: URI: the demo default, the grammar, the ground truth, streams."""

from __future__ import annotations

import math
from itertools import islice

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError
from rtcorr.core.synthetic import CameraJitter, Harmonic, Specimen, Translation, Vibration
from rtcorr.io.sources import FrameSequence, SyntheticSequence, SyntheticSource, open_source
from rtcorr.io.sources.synthetic import DEMO_URI, parse_synthetic


def test_default_is_the_demo_specimen() -> None:
    with open_source("synthetic:") as source:
        assert type(source) is SyntheticSource  # an endless stream
        assert not isinstance(source, FrameSequence)
        assert source.shape == (480, 640)
        assert source.frame_rate == 100.0
        assert source.dtype == np.uint8
        assert source.specimen.noise == 1.0
        (motion,) = source.specimen.motions
        assert motion == Harmonic(amplitude_v=3.0, frequency=2.0)
        # 3 px at 2 Hz, sampled at 100 fps: frame 12 is at 0.12 s.
        assert source.truth(12) == pytest.approx((0.0, 3.0 * math.sin(2 * math.pi * 2 * 0.12)))
        frames = list(islice(source, 3))
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[2].time == 0.02
    assert parse_synthetic(DEMO_URI).uri == parse_synthetic("synthetic:").uri


def test_frames_are_the_specimen_s() -> None:
    uri = "synthetic:?motion=translation&u=0.25&velocity_v=-3&size=48x32&fps=20&frames=4&seed=7"
    with open_source(uri) as seq:
        assert isinstance(seq, SyntheticSequence)
        assert len(seq) == 4
        specimen = Specimen(
            (32, 48), motions=[Translation(u=0.25, velocity_v=-3.0)], noise=1.0, seed=7, fps=20.0
        )
        for i in (3, 0):
            np.testing.assert_array_equal(seq[i].image, specimen.frame(i))
        assert seq.truth(2) == pytest.approx((0.25, -0.3))
        u, v = seq.truth(2, x=np.array([0.0, 10.0]), y=np.array([0.0, 5.0]))
        assert u.shape == (2,)
        assert np.allclose(v, -0.3)


def test_several_motions_prefixes_and_labels() -> None:
    uri = (
        "synthetic:?motion=vibration+vibration+jitter&vibration.frequency=8"
        "&vibration2.mode=2&vibration2.frequency=31&jitter.amplitude=0.2&jitter.seed=3"
        "&seed=5&size=64x48&frames=2&noise=0&components=2"
    )
    spec = parse_synthetic(uri)
    labels = [label for label, _ in spec.motions]
    assert labels == ["vibration", "vibration2", "jitter"]
    first, second, jitter = (m for _, m in spec.motions)
    assert first == Vibration(frequency=8.0)
    assert second == Vibration(frequency=31.0, mode=2)
    assert jitter == CameraJitter(amplitude=0.2, seed=3, components=2)
    assert spec.specimen["seed"] == 5  # plain seed is the specimen's
    with open_source(uri) as seq:
        assert len(seq.specimen.motions) == 3
        assert "vibration2.mode=2" in seq.metadata["uri"]


def test_plain_names_go_to_the_one_motion_that_has_them() -> None:
    spec = parse_synthetic("synthetic:?motion=harmonic+jitter&amplitude_v=2&frequency=3")
    assert spec.motions[0][1] == Harmonic(amplitude_v=2.0, frequency=3.0)
    # Without motion=, fields refine the demo's harmonic motion.
    spec = parse_synthetic("synthetic:?amplitude_u=1")
    assert spec.motions[0][1] == Harmonic(amplitude_u=1.0, amplitude_v=3.0, frequency=2.0)
    spec = parse_synthetic("synthetic:?motion=none&size=8x6")
    assert spec.motions == ()


@pytest.mark.parametrize(
    ("uri", "message"),
    [
        ("synthetic:?amplitud_v=3", "unknown parameter 'amplitud_v'"),
        (
            "synthetic:?motion=vibration+harmonic&frequency=3",
            "'frequency' is ambiguous.*vibration.frequency=... or harmonic.frequency=...",
        ),
        ("synthetic:?motion=harmonic&vibration.mode=2", "names the motion 'vibration'"),
        ("synthetic:?motion=harmonic&harmonic.mode=2", "harmonic has no field 'mode'"),
        ("synthetic:?motion=wobble", "unknown motion 'wobble'"),
        ("synthetic:?size=640", "size must be WIDTHxHEIGHT"),
        ("synthetic:?frames=0", "frames must be >= 1"),
        ("synthetic:?fps=fast", "fps must be a number"),
        ("synthetic:?noise=1&noise=2", "given twice"),
        ("synthetic:?motion=vibration&axis=w", "motion vibration: Vibration axis"),
        ("synthetic:frames=3", "follow a '\\?'"),
    ],
)
def test_bad_parameters_are_refused_with_the_grammar(uri: str, message: str) -> None:
    with pytest.raises(InvalidInputError, match=message) as info:
        SyntheticSource(uri)
    assert "Grammar: synthetic:[?PARAM=VALUE&...]" in str(info.value)
    reason = SyntheticSource.probe(uri)
    assert reason is not None
    assert "Grammar:" in reason


def test_bad_specimen_value_names_the_uri() -> None:
    with pytest.raises(InvalidInputError, match="bit_depth must be one of"):
        open_source("synthetic:?bit_depth=9&frames=1")


def test_stream_restarts_and_closes() -> None:
    source = SyntheticSource("synthetic:?size=16x12&noise=0")
    a = next(iter(source))
    b = next(iter(source))
    np.testing.assert_array_equal(a.image, b.image)
    assert source.probe("synthetic:") is None
    assert source.probe("camera:opencv") is not None
    source.close()
    with pytest.raises(Exception, match="closed"):
        next(iter(source))


@pytest.mark.parametrize(
    "uri",
    [
        "synthetic:",
        "synthetic:?motion=strain&exx=0.01&centre=10,12&size=40x30&frames=2",
        "synthetic:?motion=jitter+translation&frequency_range=2,9&u=1&noise=0.5&bit_depth=12",
    ],
)
def test_canonical_uri_reproduces_the_source(uri: str) -> None:
    spec = parse_synthetic(uri)
    again = parse_synthetic(spec.uri)
    assert again.uri == spec.uri
    assert again.motions == spec.motions
    assert again.specimen == spec.specimen
    assert again.frames == spec.frames


def test_a_sequence_needs_frames() -> None:
    with pytest.raises(InvalidInputError, match="needs frames=N"):
        SyntheticSequence("synthetic:")
