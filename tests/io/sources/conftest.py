"""Fixtures of the frame-source tests: small recordings written in every format.

Every recording shows the same simulated specimen (rtcorr.core.synthetic.Specimen) moving
by a known translation, 0.3 px right and 0.2 px up per frame, at 50 fps, on 40 x 56 px
(rows x cols, not square, so that swapped axes show). Writers use the formats' own
libraries (Pillow, tifffile, PyAV, pyMRAW) and, for the Phantom .cine that no library
writes, the field layout of pims' reader.
"""

from __future__ import annotations

import os
import struct
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from rtcorr.core.synthetic import Specimen, Translation
from rtcorr.io.sources import LossyFormatWarning, open_source
from rtcorr.io.sources._base import LUMA_WEIGHTS

ROWS, COLS = 40, 56
FPS = 50.0
COUNT = 6
VELOCITY_U, VELOCITY_V = 15.0, -10.0  # px/s: 0.3 and -0.2 px per frame
PHOTRON_PATH = ("photron_showcase", "data_showcase.cih")
CINE_PATH = ("phantom_cine", "data_small_cine.cine")


def specimen(bit_depth: int = 8, **kwargs: Any) -> Specimen:
    """The specimen of every recording."""
    return Specimen(
        (ROWS, COLS),
        motions=[Translation(velocity_u=VELOCITY_U, velocity_v=VELOCITY_V)],
        noise=1.0,
        bit_depth=bit_depth,
        fps=FPS,
        **kwargs,
    )


def grey_frames(bit_depth: int = 8, count: int = COUNT) -> list[np.ndarray]:
    spec = specimen(bit_depth)
    return [spec.frame(i) for i in range(count)]


def colourise(grey: np.ndarray) -> np.ndarray:
    """An RGB image whose luminance keeps the pattern: R = g, G = 0.8 g, B = max - g."""
    top = np.iinfo(grey.dtype).max
    g = grey.astype(np.float64)
    rgb = np.stack([g, np.rint(0.8 * g), top - g], axis=-1)
    return rgb.astype(grey.dtype)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """BT.601 luminance, computed independently of the library (same float64 order)."""
    r, g, b = (rgb[..., k].astype(np.float64) for k in range(3))
    grey = np.zeros(rgb.shape[:2])
    grey += r * LUMA_WEIGHTS[0]
    grey += g * LUMA_WEIGHTS[1]
    grey += b * LUMA_WEIGHTS[2]
    info = np.iinfo(rgb.dtype)
    return np.clip(np.rint(grey), info.min, info.max).astype(rgb.dtype)


@dataclass
class Written:
    """A recording on disk and what reading it must give."""

    name: str
    source: str
    format_name: str
    frames: list[np.ndarray]
    dtype: np.dtype[Any]
    frame_rate: float | None
    times: list[float]
    options: dict[str, Any] = field(default_factory=dict)
    exact: bool = True
    tolerance: float = 0.0  # mean absolute difference allowed when not exact
    sequence: bool = True
    warns: type[Warning] | None = None
    colour: bool = False
    bit_depth: int | None = None
    shape: tuple[int, int] = (ROWS, COLS)
    count: int = COUNT
    shift_per_frame: tuple[float, float] = (VELOCITY_U / FPS, VELOCITY_V / FPS)

    def open(self) -> Any:
        if self.warns is None:
            return open_source(self.source, **self.options)
        with pytest.warns(self.warns):
            return open_source(self.source, **self.options)


def _times(count: int = COUNT, rate: float = FPS) -> list[float]:
    return [i / rate for i in range(count)]


# -- writers ---------------------------------------------------------------------------


def write_images(folder: Path, frames: list[np.ndarray], ext: str, **save: Any) -> None:
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        path = folder / f"frame{i}{ext}"  # frame2 sorts before frame10 only naturally
        if ext in (".tif", ".tiff"):
            import tifffile

            tifffile.imwrite(path, frame)
        else:
            Image.fromarray(frame).save(path, **save)


def write_video(
    path: Path,
    frames: list[np.ndarray],
    codec: str,
    pix_fmt: str,
    in_format: str,
    rate: int = int(FPS),
    options: dict[str, str] | None = None,
) -> Path:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=rate)
        stream.width = frames[0].shape[1]
        stream.height = frames[0].shape[0]
        stream.pix_fmt = pix_fmt
        if options:
            stream.options = options
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format=in_format)):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def write_cih(path: Path, entries: dict[str, Any]) -> None:
    lines = ["#Camera Information Header", *(f"{k} : {v}" for k, v in entries.items()), ""]
    path.write_text("\n".join(lines) + "\n")


def pack12(frames: np.ndarray) -> bytes:
    """Pack 12-bit values two by two into three bytes, as Photron MRAW stores them."""
    flat = frames.astype(np.uint16).reshape(-1, 2)
    a, b = flat[:, 0], flat[:, 1]
    out = np.empty((flat.shape[0], 3), dtype=np.uint8)
    out[:, 0] = a >> 4
    out[:, 1] = ((a & 0xF) << 4) | (b >> 8)
    out[:, 2] = b & 0xFF
    return out.tobytes()


def write_mraw(
    path: Path, frames: list[np.ndarray], bits: int, record_rate: float, save_step: int
) -> Path:
    """Write a .cih + .mraw: pyMRAW's writer for 8 and 16 bits, packed by hand for 12."""
    stack = np.stack(frames)
    cih = path.with_suffix(".cih")
    if bits in (8, 16):
        import pyMRAW

        pyMRAW.save_mraw(
            stack,
            str(cih),
            bit_depth=bits,
            ext="mraw",
            info_dict={"Record Rate(fps)": int(record_rate), "Save Step": save_step},
        )
    else:
        write_cih(
            cih,
            {
                "Record Rate(fps)": int(record_rate),
                "Save Step": save_step,
                "Total Frame": len(frames),
                "Original Total Frame": len(frames) * save_step,
                "Start Frame": 0,
                "Image Width": stack.shape[2],
                "Image Height": stack.shape[1],
                "Color Type": "Mono",
                "Color Bit": 12,
                "File Format": "MRaw",
                "EffectiveBit Depth": 12,
                "EffectiveBit Side": "Lower",
            },
        )
        path.with_suffix(".mraw").write_bytes(pack12(stack))
    return cih


def _field_bytes(fmt: str, value: Any) -> bytes:
    s = struct.Struct("<" + fmt)
    if value is None:
        return bytes(s.size)
    return s.pack(*(value if isinstance(value, tuple) else (value,)))


def write_cine(
    path: Path,
    frames: list[np.ndarray],
    rate: float,
    *,
    colour: bool = False,
    real_bpp: int | None = None,
    stamps: list[float] | None = None,
    time_block: bool = True,
) -> Path:
    """Write an uncompressed Phantom .cine in the layout pims' reader parses."""
    from pims import cine as layout

    n = len(frames)
    rows, cols = frames[0].shape[:2]
    itemsize = frames[0].dtype.itemsize
    bit_count = 8 * itemsize * (3 if colour else 1)
    setup_size = sum(struct.calcsize("<" + f) for _, f in layout.SETUP_FIELDS)
    setup_values = {
        "frame_rate": int(rate),
        "im_width": cols,
        "im_height": rows,
        "software_version": 800,  # newer than every cut-off pims knows: keep all fields
        "real_bpp": real_bpp or 8 * itemsize,
        "cfa": 1 if colour else 0,
        "b_enable_color": 1 if colour else 0,
        "length": setup_size,
        "serial": 4242,
        "shutter_ns": 100_000,
        "description": b"rtcorr test cine",
    }
    setup = b"".join(_field_bytes(f, setup_values.get(name)) for name, f in layout.SETUP_FIELDS)
    assert len(setup) == setup_size

    base = 1_700_000_000.0
    stamps = stamps if stamps is not None else [i / rate for i in range(n)]
    tagged = b""
    if time_block:
        words = []
        for t in stamps:
            whole = int(base + t)
            frac = round((base + t - whole) * 2**32) & 0xFFFFFFFF
            words.append((whole << 32) | frac)
        tagged += struct.pack("<IHH", 8 + 8 * n, 1002, 1) + struct.pack(f"<{n}Q", *words)
        exposure = [int(0.001 * 2**32)] * n
        tagged += struct.pack("<IHH", 8 + 4 * n, 1003, 0) + struct.pack(f"<{n}I", *exposure)

    off_image_header = 44
    off_setup = off_image_header + 40
    off_image_offsets = off_setup + setup_size + len(tagged)
    first_image = off_image_offsets + 8 * n
    image_size = rows * cols * itemsize * (3 if colour else 1)
    locations = [first_image + i * (8 + image_size) for i in range(n)]
    trigger = int(base) << 32
    header = struct.pack(
        "<2sHHHiIiIIIIQ",
        b"CI",
        44,
        0,
        1,
        0,
        n,
        0,
        n,
        off_image_header,
        off_setup,
        off_image_offsets,
        trigger,
    )
    bitmap = struct.pack("<IiiHHIIiiII", 40, cols, rows, 1, bit_count, 0, image_size, 0, 0, 0, 0)
    images = b""
    for frame in frames:
        # Rows are stored bottom-up, colour as BGR.
        data = frame[::-1, :, ::-1] if colour else frame[::-1]
        images += struct.pack("<II", 8, image_size) + np.ascontiguousarray(data).tobytes()
    path.write_bytes(header + bitmap + setup + tagged + struct.pack(f"<{n}Q", *locations) + images)
    return path


# -- the recordings of the contract suite ----------------------------------------------


def _case_png8(folder: Path) -> Written:
    frames = grey_frames(8)
    write_images(folder, frames, ".png")
    return Written(
        "png8",
        str(folder),
        "images",
        frames,
        np.dtype(np.uint8),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=8,
    )


def _case_png16(folder: Path) -> Written:
    frames = grey_frames(16)
    write_images(folder, frames, ".png")
    return Written(
        "png16",
        str(folder),
        "images",
        frames,
        np.dtype(np.uint16),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=16,
    )


def _case_png_rgb(folder: Path) -> Written:
    grey = grey_frames(8)
    rgb = [colourise(g) for g in grey]
    write_images(folder, rgb, ".png")
    return Written(
        "png_rgb",
        str(folder / "*.png"),
        "images",
        [luminance(c) for c in rgb],
        np.dtype(np.uint8),
        FPS,
        _times(),
        options={"fps": FPS},
        colour=True,
        bit_depth=8,
    )


def _case_png_rgb16(folder: Path) -> Written:
    import cv2

    grey = grey_frames(16)
    rgb = [colourise(g) for g in grey]
    folder.mkdir(parents=True, exist_ok=True)
    for i, c in enumerate(rgb):
        cv2.imwrite(str(folder / f"f{i}.png"), np.ascontiguousarray(c[..., ::-1]))
    return Written(
        "png_rgb16",
        str(folder),
        "images",
        [luminance(c) for c in rgb],
        np.dtype(np.uint16),
        FPS,
        _times(),
        options={"fps": FPS},
        colour=True,
        bit_depth=16,
    )


def _case_bmp8(folder: Path) -> Written:
    frames = grey_frames(8)
    write_images(folder, frames, ".bmp")
    return Written(
        "bmp8",
        str(folder),
        "images",
        frames,
        np.dtype(np.uint8),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=8,
    )


def _case_tiff_folder16(folder: Path) -> Written:
    frames = grey_frames(16)
    write_images(folder, frames, ".tif")
    return Written(
        "tiff_folder16",
        str(folder),
        "images",
        frames,
        np.dtype(np.uint16),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=16,
    )


def _case_jpeg8(folder: Path) -> Written:
    frames = grey_frames(8)
    write_images(folder, frames, ".jpg", quality=95)
    return Written(
        "jpeg8",
        str(folder),
        "images",
        frames,
        np.dtype(np.uint8),
        FPS,
        _times(),
        options={"fps": FPS},
        exact=False,
        tolerance=3.0,
        warns=LossyFormatWarning,
        bit_depth=8,
    )


def _case_stack8(folder: Path) -> Written:
    import tifffile

    frames = grey_frames(8)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "stack.tif"
    tifffile.imwrite(
        path, np.stack(frames), imagej=True, metadata={"axes": "TYX", "finterval": 1 / FPS}
    )
    return Written(
        "stack8", str(path), "tiff", frames, np.dtype(np.uint8), FPS, _times(), bit_depth=8
    )


def _case_stack16(folder: Path) -> Written:
    import tifffile

    frames = grey_frames(16)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "stack.tiff"
    tifffile.imwrite(path, np.stack(frames))
    return Written(
        "stack16",
        str(path),
        "tiff",
        frames,
        np.dtype(np.uint16),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=16,
    )


def _case_stack16_zlib(folder: Path) -> Written:
    import tifffile

    frames = grey_frames(16)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "stack.tif"
    tifffile.imwrite(path, np.stack(frames), compression="zlib")
    return Written(
        "stack16_zlib",
        str(path),
        "tiff",
        frames,
        np.dtype(np.uint16),
        FPS,
        _times(),
        options={"fps": FPS},
        bit_depth=16,
    )


def _case_stack_rgb(folder: Path) -> Written:
    import tifffile

    rgb = [colourise(g) for g in grey_frames(8)]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "rgb.tif"
    tifffile.imwrite(path, np.stack(rgb), photometric="rgb")
    return Written(
        "stack_rgb",
        str(path),
        "tiff",
        [luminance(c) for c in rgb],
        np.dtype(np.uint8),
        FPS,
        _times(),
        options={"fps": FPS},
        colour=True,
        bit_depth=8,
    )


def _case_ffv1_8(folder: Path) -> Written:
    frames = grey_frames(8)
    folder.mkdir(parents=True, exist_ok=True)
    path = write_video(folder / "gray8.mkv", frames, "ffv1", "gray", "gray")
    return Written(
        "ffv1_8", str(path), "video", frames, np.dtype(np.uint8), FPS, _times(), bit_depth=8
    )


def _case_ffv1_16(folder: Path) -> Written:
    frames = grey_frames(16)
    folder.mkdir(parents=True, exist_ok=True)
    path = write_video(folder / "gray16.mkv", frames, "ffv1", "gray16le", "gray16le")
    return Written(
        "ffv1_16", str(path), "video", frames, np.dtype(np.uint16), FPS, _times(), bit_depth=16
    )


def _case_ffv1_rgb(folder: Path) -> Written:
    rgb = [colourise(g) for g in grey_frames(8)]
    folder.mkdir(parents=True, exist_ok=True)
    path = write_video(folder / "rgb.mkv", rgb, "ffv1", "bgr0", "rgb24")
    return Written(
        "ffv1_rgb",
        str(path),
        "video",
        [luminance(c) for c in rgb],
        np.dtype(np.uint8),
        FPS,
        _times(),
        colour=True,
        bit_depth=8,
    )


def _case_mjpeg(folder: Path) -> Written:
    rgb = [colourise(g) for g in grey_frames(8)]
    folder.mkdir(parents=True, exist_ok=True)
    path = write_video(
        folder / "colour.avi", rgb, "mjpeg", "yuvj420p", "rgb24", options={"qmin": "1", "qmax": "2"}
    )
    return Written(
        "mjpeg",
        str(path),
        "video",
        [luminance(c) for c in rgb],
        np.dtype(np.uint8),
        FPS,
        _times(),
        exact=False,
        tolerance=3.0,
        warns=LossyFormatWarning,
        colour=True,
        bit_depth=8,
    )


def _case_h264(folder: Path) -> Written:
    import av

    if "libx264" not in av.codecs_available:
        pytest.skip("PyAV has no libx264 encoder here")
    frames = grey_frames(8)
    folder.mkdir(parents=True, exist_ok=True)
    path = write_video(
        folder / "gray.mp4", frames, "libx264", "yuv420p", "gray", options={"crf": "8"}
    )
    return Written(
        "h264",
        str(path),
        "video",
        frames,
        np.dtype(np.uint8),
        FPS,
        _times(),
        exact=False,
        tolerance=3.0,
        warns=LossyFormatWarning,
        bit_depth=8,
    )


def _case_mraw(bits: int) -> Callable[[Path], Written]:
    def write(folder: Path) -> Written:
        frames = grey_frames(bits)
        folder.mkdir(parents=True, exist_ok=True)
        # Recorded at 500 fps, every 10th frame saved: 50 fps, 20 ms apart.
        cih = write_mraw(folder / f"rec{bits}.cih", frames, bits, 500.0, 10)
        dtype = np.dtype(np.uint8 if bits == 8 else np.uint16)
        return Written(
            f"mraw{bits}", str(cih), "photron", frames, dtype, FPS, _times(), bit_depth=bits
        )

    return write


def _case_cine(bits: int, colour: bool = False) -> Callable[[Path], Written]:
    def write(folder: Path) -> Written:
        grey = grey_frames(bits)
        written = [colourise(g) for g in grey] if colour else grey
        expected = [luminance(c) for c in written] if colour else grey
        folder.mkdir(parents=True, exist_ok=True)
        path = write_cine(
            folder / "rec.cine", written, FPS, colour=colour, real_bpp=12 if bits == 16 else None
        )
        dtype = np.dtype(np.uint8 if bits == 8 else np.uint16)
        name = f"cine{bits}" + ("_rgb" if colour else "")
        return Written(
            name,
            str(path),
            "cine",
            expected,
            dtype,
            FPS,
            _times(),
            colour=colour,
            bit_depth=12 if bits == 16 else 8,
        )

    return write


SYNTHETIC = (
    "synthetic:?motion=translation&velocity_u={u}&velocity_v={v}&size={c}x{r}&fps={f}"
    "&noise=1&bit_depth={b}"
)


def _case_synthetic(bits: int, sequence: bool = True) -> Callable[[Path], Written]:
    def write(folder: Path) -> Written:
        uri = SYNTHETIC.format(u=VELOCITY_U, v=VELOCITY_V, c=COLS, r=ROWS, f=FPS, b=bits)
        if sequence:
            uri += f"&frames={COUNT}"
        dtype = np.dtype(np.uint8 if bits == 8 else np.uint16)
        name = f"synthetic{bits}" + ("" if sequence else "_stream")
        return Written(
            name,
            uri,
            "synthetic",
            grey_frames(bits),
            dtype,
            FPS,
            _times(),
            sequence=sequence,
            bit_depth=bits,
        )

    return write


def _case_opencv(kind: str) -> Callable[[Path], Written]:
    def write(folder: Path) -> Written:
        folder.mkdir(parents=True, exist_ok=True)
        if kind == "ffv1":
            frames = grey_frames(8)
            path = write_video(folder / "camera.mkv", frames, "ffv1", "gray", "gray")
            expected, exact, tol = frames, True, 0.0
        else:
            rgb = [colourise(g) for g in grey_frames(8)]
            path = write_video(
                folder / "camera.avi",
                rgb,
                "mjpeg",
                "yuvj420p",
                "rgb24",
                options={"qmin": "1", "qmax": "2"},
            )
            expected, exact, tol = [luminance(c) for c in rgb], False, 3.0
        return Written(
            f"opencv_{kind}",
            f"camera:opencv:{path}",
            "opencv",
            expected,
            np.dtype(np.uint8),
            FPS,
            _times(),
            exact=exact,
            tolerance=tol,
            sequence=False,
            colour=kind != "ffv1",
            bit_depth=8,
        )

    return write


CASES: dict[str, Callable[[Path], Written]] = {
    "png8": _case_png8,
    "png16": _case_png16,
    "png_rgb": _case_png_rgb,
    "png_rgb16": _case_png_rgb16,
    "bmp8": _case_bmp8,
    "tiff_folder16": _case_tiff_folder16,
    "jpeg8": _case_jpeg8,
    "stack8": _case_stack8,
    "stack16": _case_stack16,
    "stack16_zlib": _case_stack16_zlib,
    "stack_rgb": _case_stack_rgb,
    "ffv1_8": _case_ffv1_8,
    "ffv1_16": _case_ffv1_16,
    "ffv1_rgb": _case_ffv1_rgb,
    "mjpeg": _case_mjpeg,
    "h264": _case_h264,
    "mraw8": _case_mraw(8),
    "mraw12": _case_mraw(12),
    "mraw16": _case_mraw(16),
    "cine8": _case_cine(8),
    "cine16": _case_cine(16),
    "cine_rgb": _case_cine(8, colour=True),
    "synthetic8": _case_synthetic(8),
    "synthetic16": _case_synthetic(16),
    "synthetic_stream": _case_synthetic(8, sequence=False),
    "opencv_ffv1": _case_opencv("ffv1"),
    "opencv_mjpeg": _case_opencv("mjpeg"),
}


@pytest.fixture(scope="session", params=sorted(CASES))
def written(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Written:
    """One recording of the contract suite, written once per session."""
    name = request.param
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return CASES[name](tmp_path_factory.mktemp(name))


@pytest.fixture
def opened(written: Written) -> Iterator[Any]:
    """The recording, opened with open_source; closed after the test."""
    source = written.open()
    try:
        yield source
    finally:
        source.close()


@pytest.fixture
def make_case(tmp_path: Path) -> Callable[[str], Written]:
    """Write one named recording into the test's own folder."""

    def make(name: str) -> Written:
        return CASES[name](tmp_path / name)

    return make


def _recording(shared_data: Path, parts: tuple[str, str], what: str) -> Path:
    path = shared_data.joinpath(*parts)
    if not path.exists():
        message = f"{what} not found at {path} (see ../shared/data/README.md)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def photron_showcase(shared_data: Path) -> Path:
    """The real Photron recording: 75 frames of 640 x 40 px, 15,000 fps, save step 100."""
    return _recording(shared_data, PHOTRON_PATH, "the Photron showcase recording")


@pytest.fixture(scope="session")
def phantom_cine(shared_data: Path) -> Path:
    """The real Phantom .cine recording."""
    return _recording(shared_data, CINE_PATH, "the Phantom cine recording")


@pytest.fixture(scope="session")
def writers() -> SimpleNamespace:
    """The writers of this file, for tests that write their own recordings."""
    return SimpleNamespace(
        write_cih=write_cih,
        write_cine=write_cine,
        write_images=write_images,
        write_mraw=write_mraw,
        write_video=write_video,
        pack12=pack12,
        grey_frames=grey_frames,
        colourise=colourise,
        luminance=luminance,
    )
