"""``run_audio``: sound recovered from a synthetic 20 kHz recording (thesis 7.1)."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
import soundfile
import tifffile

from rtcorr.app.audio import run_audio
from rtcorr.core.signals import peak_frequencies
from rtcorr.core.synthetic import Specimen

FPS = 20000
FRAMES = 2000
BIN = FPS / FRAMES  # 10 Hz
TWO_TONES = (
    "synthetic:?motion=harmonic+harmonic&harmonic.amplitude_v=0.3&harmonic.frequency=440"
    f"&harmonic2.amplitude_v=0.15&harmonic2.frequency=1000&fps={FPS}&frames={FRAMES}"
    "&size=64x64&noise=0.5"
)
PNG = b"\x89PNG\r\n\x1a\n"


def _frequencies(text: str) -> list[float]:
    return [float(f) for f in re.findall(r"^\s+([\d.]+) Hz", text, re.M)]


@pytest.fixture(scope="module")
def two_tones(tmp_path_factory):
    folder = tmp_path_factory.mktemp("audio")
    out = io.StringIO()
    code = run_audio(TWO_TONES, points=[(32, 32)], out=folder / "tones", resample=48000, stdout=out)
    return code, out.getvalue(), folder


def test_two_tones_come_out_within_one_bin(two_tones) -> None:
    code, text, folder = two_tones
    assert code == 0, text
    found = _frequencies(text)
    assert found[0] == pytest.approx(440.0, abs=BIN)
    assert found[1] == pytest.approx(1000.0, abs=BIN)
    dx, dy = map(float, re.search(r"largest motion \(([-+.\d]+), ([-+.\d]+)\)", text).groups())
    # Along y, its sign kept; the noise of u (±0.01 px on the 1/κ grid) tilts it a little.
    assert abs(dx) <= 0.005
    assert dy == pytest.approx(1.0, abs=1e-4)
    # The same from the file as written.
    sound, rate = soundfile.read(folder / "tones.wav")
    freqs, _ = peak_frequencies(sound, rate, 2)
    assert freqs == pytest.approx([440.0, 1000.0], abs=BIN)


def test_wav_files_have_the_right_rate_and_length(two_tones) -> None:
    _, _, folder = two_tones
    info = soundfile.info(folder / "tones.wav")
    assert (info.samplerate, info.frames, info.channels) == (FPS, FRAMES, 1)
    assert info.subtype == "PCM_16"
    sound, _ = soundfile.read(folder / "tones.wav")
    assert np.abs(sound).max() == pytest.approx(0.99, abs=1e-3)
    resampled = soundfile.info(folder / "tones_48000.wav")
    assert (resampled.samplerate, resampled.frames) == (48000, FRAMES * 48000 // FPS)
    again, rate = soundfile.read(folder / "tones_48000.wav")
    assert peak_frequencies(again, rate, 1)[0][0] == pytest.approx(440.0, abs=rate / again.size)


def test_plots_are_png(two_tones) -> None:
    _, text, folder = two_tones
    for name in ("tones_spectrogram.png", "tones_spectrum.png"):
        path = folder / name
        assert path.read_bytes()[:8] == PNG
        assert path.stat().st_size > 5000
        assert name in text


def test_diagonal_motion_and_44100(tmp_path) -> None:
    source = (
        "synthetic:?motion=harmonic&amplitude_u=0.2&amplitude_v=-0.2&frequency=800"
        "&fps=20000&frames=400&size=64x64&noise=0.5"
    )
    out = io.StringIO()
    code = run_audio(
        source,
        points=[(28, 30), (36, 34)],
        out=tmp_path / "diag.wav",
        resample=44100,
        plots=False,
        subtype="FLOAT",
        stdout=out,
    )
    text = out.getvalue()
    assert code == 0, text
    dx, dy = map(float, re.search(r"largest motion \(([-+.\d]+), ([-+.\d]+)\)", text).groups())
    assert (dx, dy) == pytest.approx((2**-0.5, -(2**-0.5)), abs=0.01)
    assert _frequencies(text)[0] == pytest.approx(800.0, abs=20000 / 400)
    assert soundfile.info(tmp_path / "diag_44100.wav").frames == 882
    assert soundfile.info(tmp_path / "diag.wav").subtype == "FLOAT"
    assert not list(tmp_path.glob("*.png"))


def test_highpass_removes_a_slow_drift(tmp_path) -> None:
    # A slow swing of 2 px (8 Hz: most of a cycle in 0.1 s) under a 0.2 px 440 Hz tone.
    source = (
        "synthetic:?motion=harmonic+harmonic&harmonic.amplitude_u=2&harmonic.frequency=8"
        f"&harmonic2.amplitude_u=0.2&harmonic2.frequency=440&fps={FPS}&frames={FRAMES}"
        "&size=64x64&noise=0.5"
    )
    inner = slice(FRAMES // 5, -FRAMES // 5)
    wanted = np.sin(2 * np.pi * 440 * np.arange(FRAMES) / FPS)[inner]
    correlation = {}
    for cutoff in (0.0, 20.0):
        out = io.StringIO()
        path = tmp_path / f"hp{cutoff:g}.wav"
        code = run_audio(
            source, points=[(32, 32)], out=path, highpass=cutoff, plots=False, stdout=out
        )
        assert code == 0, out.getvalue()
        sound, _ = soundfile.read(path)
        correlation[cutoff] = np.corrcoef(sound[inner], wanted)[0, 1]
        if cutoff:
            assert "high-pass 20 Hz" in out.getvalue()
            assert _frequencies(out.getvalue())[0] == pytest.approx(440.0, abs=BIN)
    assert correlation[0.0] < 0.3  # the drift dominates (detrending takes only its slope)
    assert correlation[20.0] > 0.99


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"points": [(2, 2)]}, "does not fit"),
        ({"direction": "z"}, "unknown direction 'z'"),
        ({"resample": 22050}, "resample must be one of 44100, 48000"),
        ({"points": []}, "at least one point"),
        ({"out": "sound.mp3"}, "must be a .wav file"),
        ({"highpass": -5.0}, "highpass"),
    ],
)
def test_bad_input(tmp_path, capsys, kwargs, message) -> None:
    args = {"points": [(32, 32)], "out": tmp_path / "x.wav", "plots": False} | kwargs
    source = "synthetic:?motion=none&fps=20000&frames=5&size=64x64"
    assert run_audio(source, **args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.wav").exists()


def test_source_without_frame_rate(tmp_path, capsys) -> None:
    specimen = Specimen((64, 64))
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        tifffile.imwrite(folder / f"f{i:03d}.tif", specimen.frame(i))
    code = run_audio(folder, points=[(32, 32)], out=tmp_path / "x.wav", plots=False)
    assert code == 2
    assert "has no frame rate" in capsys.readouterr().err
    code = run_audio(
        folder,
        points=[(32, 32)],
        out=tmp_path / "x.wav",
        plots=False,
        frame_rate=1000.0,
        highpass=0,
        stdout=io.StringIO(),
    )
    assert code == 0
    assert soundfile.info(tmp_path / "x.wav").samplerate == 1000
