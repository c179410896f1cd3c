"""Both FFT libraries give the same registrations."""

from __future__ import annotations

import numpy as np
import pytest

from rtcorr import Point, Tracker, register_many
from rtcorr.core import _fft
from rtcorr.core.synthetic import Specimen, Translation


@pytest.fixture
def restore_backend():
    before = _fft.backend()
    yield
    _fft.use(before)


def _measure(backend: str) -> tuple[np.ndarray, np.ndarray]:
    _fft.use(backend)
    reference = Specimen((200, 300), seed=4).reference()
    frame = Specimen((200, 300), seed=4, motions=[Translation(u=1.37, v=-0.61)]).frame(1)
    points = [Point("a", 80.0, 90.0), Point("b", 200.0, 110.0)]
    sample = Tracker(reference, points, upsample=1000).update(frame)
    refs = np.stack([reference[60:124, 50:114], reference[80:144, 170:234]])
    curs = np.stack([frame[60:124, 50:114], frame[80:144, 170:234]])
    batch = register_many(refs, curs, upsample=1000)
    return np.concatenate([sample.u, sample.v]), np.concatenate([batch.u, batch.v])


@pytest.mark.usefixtures("restore_backend")
def test_pyfftw_and_scipy_agree() -> None:
    pytest.importorskip("pyfftw", reason="install the 'fftw' extra to test pyFFTW")
    tracked_fftw, pairs_fftw = _measure("pyfftw")
    tracked_scipy, pairs_scipy = _measure("scipy")
    np.testing.assert_allclose(tracked_fftw, tracked_scipy, atol=1.001e-3)
    np.testing.assert_allclose(pairs_fftw, pairs_scipy, atol=1.001e-3)
    np.testing.assert_allclose(tracked_scipy, np.repeat([1.37, -0.61], 2), atol=0.003)


@pytest.mark.usefixtures("restore_backend")
def test_backend_choice_is_checked() -> None:
    assert _fft.use("scipy") == "scipy"
    assert _fft.backend() == "scipy"
    with pytest.raises(ValueError, match="must be 'auto', 'pyfftw' or 'scipy', got 'mkl'"):
        _fft.use("mkl")  # type: ignore[arg-type]
