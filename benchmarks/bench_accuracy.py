"""Accuracy of subset registration against the true shift, beside scikit-image.

Run: ``.venv/bin/python benchmarks/bench_accuracy.py`` (part of ``make bench``).

The simulated specimen is moved by rigid shifts drawn uniformly in [-2, 2] px; N = 64
subsets are measured

- on isolated pairs cut at the same window from both images (scikit-image plain,
  scikit-image on zero-mean Hann-windowed subsets, ``rtcorr.register_many``), and
- on whole frames by ``rtcorr.Tracker``, which re-centres the current subset.

For each method it prints the mean error (bias, length of the mean error vector) and the
RMS error per axis (over ``u`` and ``v`` together: a 1/κ step alone gives 0.29/κ), and
the Cramér–Rao bound of the same subsets, also per axis:
``σ / sqrt(Σ I_x²)`` for ``u`` (``I_y`` for ``v``) with σ the noise of one image (σ² +
1/12 with 8-bit quantisation), times √2 when the reference frame is as noisy as the
current one. Then the large-displacement drift and, when ../shared/data is present, the
DIC Challenge sample 15.
"""

from __future__ import annotations

import csv
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from skimage.registration import phase_cross_correlation

from rtcorr import Point, Tracker, register_many
from rtcorr.core.synthetic import Specimen, Translation

SHAPE = (480, 640)
N = 64
GRID = [
    Point(f"p{i}", float(x), float(y))
    for i, (x, y) in enumerate((x, y) for x in range(80, 600, 96) for y in range(80, 420, 96))
]
FRAMES = 8
SEED = 21


def _crb(image: np.ndarray, sigma: float, both_noisy: bool) -> float:
    """Cramér–Rao bound of the grid subsets of `image`, RMS over u and v (per axis)."""
    gy, gx = np.gradient(image)
    bounds = []
    for p in GRID:
        rows = slice(int(p.y) - N // 2, int(p.y) + N // 2)
        cols = slice(int(p.x) - N // 2, int(p.x) + N // 2)
        bounds.append(sigma**2 / np.sum(gx[rows, cols] ** 2))
        bounds.append(sigma**2 / np.sum(gy[rows, cols] ** 2))
    factor = 2.0 if both_noisy else 1.0
    return float(np.sqrt(factor * np.mean(bounds)))


def _cut(image: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            image[int(p.y) - N // 2 : int(p.y) + N // 2, int(p.x) - N // 2 : int(p.x) + N // 2]
            for p in GRID
        ]
    )


def _skimage(refs: np.ndarray, curs: np.ndarray, upsample: int, hann: bool) -> np.ndarray:
    window = np.outer(np.hanning(N), np.hanning(N))
    out = []
    for a, b in zip(refs.astype(float), curs.astype(float), strict=True):
        if hann:
            a, b = (a - a.mean()) * window, (b - b.mean()) * window
        shift, _, _ = phase_cross_correlation(a, b, upsample_factor=upsample, normalization=None)
        out.append((-shift[1], -shift[0]))
    return np.array(out)


def accuracy_table() -> None:
    print(f"Rigid shifts uniform in [-2, 2] px, N = {N}, {len(GRID)} subsets x {FRAMES} frames")
    print(
        f"{'noise σ':>7} {'reference':>9} {'κ':>5}  {'method':<34} {'bias px':>9} "
        f"{'RMS px':>9} {'CRB px':>8} {'RMS/CRB':>7}"
    )
    rng = np.random.default_rng(SEED)
    shifts = rng.uniform(-2, 2, (FRAMES, 2))
    for sigma in (0.0, 2.0):
        clean = Specimen(SHAPE, seed=SEED, quantize=False).reference()
        for noisy_reference in (False, True):
            if sigma == 0 and noisy_reference:
                continue
            reference = Specimen(
                SHAPE, seed=SEED, noise=sigma if noisy_reference else 0.0
            ).reference()
            effective = float(np.sqrt(sigma**2 + 1 / 12))
            crb = _crb(clean, effective, both_noisy=noisy_reference or sigma == 0)
            frames = [
                Specimen(SHAPE, seed=SEED, noise=sigma, motions=[Translation(u=u, v=v)]).frame(k)
                for k, (u, v) in enumerate(shifts, start=1)
            ]
            for upsample in (100, 1000):
                results: dict[str, list[np.ndarray]] = {}
                for frame, truth in zip(frames, shifts, strict=True):
                    refs, curs = _cut(reference), _cut(frame)
                    measured = {
                        "scikit-image plain": _skimage(refs, curs, upsample, hann=False),
                        "scikit-image zero-mean Hann": _skimage(refs, curs, upsample, hann=True),
                    }
                    batch = register_many(refs, curs, upsample=upsample)
                    measured["rtcorr.register_many (pairs)"] = np.stack([batch.u, batch.v], 1)
                    sample = Tracker(reference, GRID, upsample=upsample).update(frame)
                    measured["rtcorr.Tracker (whole frames)"] = np.stack([sample.u, sample.v], 1)
                    for name, values in measured.items():
                        results.setdefault(name, []).append(values - truth)
                for name, errors in results.items():
                    error = np.concatenate(errors)
                    rms = float(np.sqrt(np.mean(error**2)))
                    bias = float(np.linalg.norm(error.mean(axis=0)))
                    ref_label = "noisy" if noisy_reference else "clean"
                    print(
                        f"{sigma:7.1f} {ref_label:>9} {upsample:5d}  {name:<34} {bias:9.5f} "
                        f"{rms:9.5f} {crb:8.5f} {rms / crb:7.2f}"
                    )
    print(
        "CRB: σ/sqrt(ΣI²) per axis (σ² + 1/12 for 8-bit rounding), x √2 where both images are "
        "noisy; the noise-free 8-bit case counts the rounding of both images."
    )


def large_mode_drift() -> None:
    specimen = Specimen(SHAPE, seed=SEED, motions=[Translation(velocity_u=150.0, velocity_v=50.0)])
    points = [Point("a", 100.0, 120.0), Point("b", 100.0, 360.0)]
    tracker = Tracker(specimen.reference(), points, mode="large")
    for index in range(1, 81):
        sample = tracker.update(specimen.frame(index))
    drift = np.hypot(sample.u - 120.0, sample.v - 40.0)
    print(
        f"\nLarge-displacement mode, 80 frames of (1.5, 0.5) px per frame: final drift "
        f"{drift.max():.4f} px (target <= 0.05)"
    )


def dic_challenge() -> None:
    folder = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dic_challenge_15"
    if not folder.exists():
        print(f"\nDIC Challenge: {folder} not found, skipped")
        return
    import tifffile

    with (folder / "command.csv").open() as handle:
        command = np.array([[float(x) for x in row] for row in csv.reader(handle)])
    reference = tifffile.imread(folder / "Reference.tif")
    print("\nDIC Challenge 2.0 sample 15, N = 64 subsets in the flat regions, κ = 1000")
    print(
        f"{'image':>6} {'points':>6} {'max |err| px':>12} {'mean err px':>11}  "
        "skimage plain max/mean"
    )
    for j, name in enumerate(["K50", "K100", "K150", "K200", "K250", "K300", "K350", "K400"]):
        v = command[:, 1 + j]
        margin = N // 2 + 12
        rows = [
            y
            for y in range(margin, v.size - margin, 8)
            if np.ptp(v[y - margin : y + margin]) < 1e-4
            and (abs(v[y] + 9.571) < 0.01 or abs(v[y]) < 0.01)
        ]
        rows = rows[:: max(1, len(rows) // 6)]
        points = [
            Point(f"p{k}", float(x), float(y))
            for k, (y, x) in enumerate((y, x) for y in rows for x in range(100, 1900, 150))
        ]
        truth = np.array([v[int(p.y)] for p in points])
        current = tifffile.imread(folder / f"P200_{name}_N2.tif")
        sample = Tracker(reference, points, upsample=1000).update(current)
        errors = np.concatenate([sample.v - truth, sample.u])
        plain = []
        for p, t in zip(points, truth, strict=True):
            rows_, cols_ = slice(int(p.y) - 32, int(p.y) + 32), slice(int(p.x) - 32, int(p.x) + 32)
            shift, _, _ = phase_cross_correlation(
                reference[rows_, cols_].astype(float),
                current[rows_, cols_].astype(float),
                upsample_factor=100,
                normalization=None,
            )
            plain.append(-shift[0] - t)
        print(
            f"{name:>6} {len(points):6d} {np.abs(errors).max():12.4f} "
            f"{np.mean(sample.v - truth):+11.4f}  {np.abs(plain).max():.3f} / {np.mean(plain):+.3f}"
        )


def main() -> int:
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        accuracy_table()
        large_mode_drift()
        dic_challenge()
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
