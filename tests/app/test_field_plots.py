"""Field pictures: colour maps, the movie and the profile plot, from synthetic field files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtcorr.core.errors import InvalidInputError

h5py = pytest.importorskip("h5py", reason="install the field extra: pip install -e .[field]")
pytest.importorskip("matplotlib", reason="install the plot extra: pip install -e .[plot]")
av = pytest.importorskip("av", reason="install the io extra: pip install -e .[io]")
Image = pytest.importorskip("PIL.Image", reason="install the io extra: pip install -e .[io]")

from rtcorr.app.field_plots import make_movie, plot_maps, profile_plot  # noqa: E402

FRAMES = 6
NY, NX = 9, 14
STEP = 16


def _field(path: Path, *, frames: int = FRAMES, units: str = "px") -> Path:
    """A field file by the spec: v grows linearly along y and with the frame."""
    ys, xs = np.mgrid[0:NY, 0:NX]
    x = (40 + STEP * xs).astype(np.float64)
    y = (40 + STEP * ys).astype(np.float64)
    k = np.arange(frames, dtype=np.float64)[:, None, None]
    shape = (frames, NY, NX)
    v = (k * 1e-3 * (y - y.mean())).astype(np.float32)
    u = np.broadcast_to(0.1 * k, shape).astype(np.float32)
    eyy = np.broadcast_to(k * 1e-3, shape).astype(np.float32)
    zero = np.zeros(shape, np.float32)
    quality = np.full(shape, 0.95, np.float32)
    for array in (u, v, quality, eyy, zero):
        array[:, 2, 3] = np.nan  # a point that is never valid
        array[-1, 5, 7:10] = np.nan  # points lost in the last frame
    exx = zero.copy()
    exy = zero.copy()
    with h5py.File(path, "w") as handle:
        handle["x"] = x
        handle["y"] = y
        for name, data in (("u", u), ("v", v), ("quality", quality)):
            handle[name] = data
        for name, data in (("exx", exx), ("eyy", eyy), ("exy", exy)):
            handle[name] = data
        handle["time"] = np.arange(frames) * 0.05
        handle["frame"] = np.arange(frames, dtype=np.int64) + 10
        handle.attrs.update(
            {"subset": 32, "step": STEP, "units": units, "strain_kind": "green-lagrange"}
        )
    return path


def _png(path: Path) -> tuple[int, int]:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        return image.size


def test_maps_of_the_last_frame_by_default(tmp_path: Path) -> None:
    h5 = _field(tmp_path / "field.h5")
    written = plot_maps(h5, tmp_path / "maps")
    assert written == [tmp_path / "maps" / f"map_frame_{10 + FRAMES - 1:06d}.png"]
    width, height = _png(written[0])
    assert 600 <= width <= 1500
    assert 300 <= height <= 3000


def test_maps_of_chosen_frames_over_a_background(tmp_path: Path) -> None:
    h5 = _field(tmp_path / "field.h5", units="mm")
    background = np.random.default_rng(1).integers(0, 255, (200, 300), dtype=np.uint8)
    written = plot_maps(
        h5,
        tmp_path / "maps",
        frames=[0, -1],
        quantities=("v", "quality"),
        background=background,
        dpi=80,
    )
    assert [p.name for p in written] == ["map_frame_000010.png", "map_frame_000015.png"]
    for path in written:
        width, height = _png(path)
        assert width == 800  # 10 in at 80 dpi
        assert height > 100


def test_maps_refuse_unknown_quantities_and_frames(tmp_path: Path) -> None:
    h5 = _field(tmp_path / "field.h5")
    with pytest.raises(InvalidInputError, match="unknown quantity"):
        plot_maps(h5, tmp_path, quantities=("w",))
    with pytest.raises(InvalidInputError, match="holds 6 frames"):
        plot_maps(h5, tmp_path, frames=[FRAMES])


def test_movie_has_every_frame_at_an_even_size(tmp_path: Path) -> None:
    h5 = _field(tmp_path / "field.h5")
    out = make_movie(h5, tmp_path / "v.mp4", quantity="v", fps=5)
    assert out == tmp_path / "v.mp4"
    with av.open(str(out)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name in ("h264", "mpeg4")
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    assert len(frames) == FRAMES
    height, width, _ = frames[0].shape
    assert width % 2 == 0
    assert height % 2 == 0
    assert width >= 400
    assert height >= 200
    # Frames differ (the field grows), and are not blank.
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1
    assert frames[-1].std() > 10


def test_movie_with_a_fixed_scale_of_a_strain(tmp_path: Path) -> None:
    h5 = _field(tmp_path / "field.h5", frames=3)
    out = make_movie(h5, tmp_path / "e.mp4", quantity="eyy", fps=2.5, vmin=-0.01, vmax=0.01)
    with av.open(str(out)) as container:
        assert sum(1 for _ in container.decode(video=0)) == 3
    with pytest.raises(InvalidInputError, match="vmax must exceed vmin"):
        make_movie(h5, tmp_path / "bad.mp4", quantity="eyy", vmin=1.0, vmax=0.0)
    with pytest.raises(InvalidInputError, match="fps"):
        make_movie(h5, tmp_path / "bad.mp4", fps=0)


def test_profile_plot_of_a_band_and_of_a_single_column(tmp_path: Path) -> None:
    y = np.arange(20.0, 980.0, 8.0)
    commanded = np.where(y < 500, -9.57, 0.0)
    band = commanded[:, None] + np.random.default_rng(2).normal(0, 0.01, (y.size, 5))
    band[3, 1] = np.nan
    out = profile_plot(y, band, commanded, tmp_path / "p" / "band.png", title="band")
    assert _png(out) == (800, 600)
    single = profile_plot(y, band[:, 0], commanded, tmp_path / "single.png", title="one")
    assert _png(single) == (800, 600)
    with pytest.raises(InvalidInputError):
        profile_plot(y, band[:-1], commanded, tmp_path / "bad.png", title="bad")
