"""Registrations per second: rtcorr against a loop over scikit-image, in the same run.

Run: ``.venv/bin/python benchmarks/bench_registration.py [--quick]`` (part of ``make
bench``).

For each subset size N, upsampling κ and number K of subsets per frame it times

- ``skimage``: a loop over ``skimage.registration.phase_cross_correlation(ref, cur,
  upsample_factor=κ, normalization=None)``, the plain method, one pair at a time;
- ``pairs``: ``rtcorr.register_many`` on the K pairs, with the reference spectra prepared
  once (as for every frame of a measurement) and the default two re-centring passes;
- ``live``: ``rtcorr.Tracker.update`` on whole 8-bit frames holding K points, which
  cuts the subsets, follows the pattern and computes everything a sample holds, over a
  sequence in harmonic motion of some 0.1 px per frame, as a camera at a high rate sees
  it: each point starts from the last frame's estimate;
- ``cold``: the same over frames shifted at random in [-2, 2] px, so that every frame
  needs the full search from the correlation peak (the worst case, and the first frame);

and prints registrations per second, the ratio to scikit-image, and the peak memory of
one rtcorr call (tracemalloc). The frames are the simulated specimen moved by a
subpixel shift. Timings take the best of several repeats, so that other load on a
shared machine shows as little as possible; both sides are measured the same way.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
from skimage.registration import phase_cross_correlation

from rtcorr import Point, Tracker, prepare_references, register_many
from rtcorr.core.registration import fft_backend
from rtcorr.core.synthetic import Harmonic, Specimen, Translation


def _rate(function: Callable[[], object], budget: float, repeats: int = 5) -> float:
    """Return calls per second: the best of `repeats` runs of `budget` seconds in all."""
    function()
    best = np.inf
    for _ in range(repeats):
        count, start = 0, time.perf_counter()
        while True:
            function()
            count += 1
            elapsed = time.perf_counter() - start
            if elapsed >= budget / repeats:
                break
        best = min(best, elapsed / count)
    return 1.0 / best


def _peak_kib(function: Callable[[], object]) -> float:
    tracemalloc.start()
    function()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 1024


def _points(shape: tuple[int, int], n: int, count: int) -> list[Point]:
    rows, cols = shape
    margin = n // 2 + 4
    side = int(np.ceil(np.sqrt(count * cols / rows)))
    xs = np.linspace(margin, cols - margin, side)
    ys = np.linspace(margin, rows - margin, int(np.ceil(count / side)))
    grid = [(x, y) for y in ys for x in xs][:count]
    return [Point(f"p{i}", float(x), float(y)) for i, (x, y) in enumerate(grid)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 64, K = 20 only")
    parser.add_argument("--budget", type=float, default=1.0, help="seconds per timing")
    args = parser.parse_args()

    sizes = (64,) if args.quick else (32, 64, 128)
    counts = (20,) if args.quick else (2, 20, 200)
    print(f"FFT backend: {fft_backend()}")
    print(
        f"{'N':>4} {'κ':>5} {'K':>4} {'skimage/s':>10} {'pairs/s':>9} {'ratio':>6} "
        f"{'live/s':>9} {'ratio':>6} {'cold/s':>9} {'ratio':>6} {'live KiB':>9}"
    )
    tracker_rate: dict[tuple[int, int, int], float] = {}
    for n in sizes:
        for count in counts:
            # Frames big enough for K subsets of N px side by side.
            cells = int(np.ceil(np.sqrt(count)))
            shape = (max(480, cells * (n + 8) + 16), max(640, cells * (n + 8) + 16))
            reference = Specimen(shape, seed=1).reference()
            motion = Harmonic(amplitude_u=1.5, amplitude_v=-2.0, frequency=1.0)
            moving = Specimen(shape, seed=1, motions=[motion])
            live = [moving.frame(index) for index in range(12)]
            jumps = np.random.default_rng(2).uniform(-2, 2, (6, 2))
            cold = [
                Specimen(shape, seed=1, motions=[Translation(u=u, v=v)]).frame(1) for u, v in jumps
            ]
            # Back and forth, so that the live sequence never jumps.
            live += live[-2:0:-1]
            cold += cold[-2:0:-1]
            points = _points(shape, n, count)
            refs = np.stack([_cut(reference, p, n) for p in points])
            curs = np.stack([_cut(cold[0], p, n) for p in points])
            for upsample in (10, 100, 1000):
                if upsample == 1000 and n != 64:
                    continue
                prepared = prepare_references(refs)

                def scikit(refs=refs, curs=curs, upsample=upsample) -> None:
                    for a, b in zip(refs, curs, strict=True):
                        phase_cross_correlation(a, b, upsample_factor=upsample, normalization=None)

                def pairs(prepared=prepared, curs=curs, upsample=upsample) -> None:
                    register_many(prepared, curs, upsample=upsample)

                budget = args.budget * (0.5 if count == 2 else 1.0)
                theirs = _rate(scikit, budget) * count
                ours_pairs = _rate(pairs, budget) * count
                rates = []
                for frames in (live, cold):
                    tracker = Tracker(reference, points, subset=n, upsample=upsample)
                    sequence = itertools.cycle(frames)
                    rates.append(
                        _rate(lambda t=tracker, s=sequence: t.update(next(s)), budget) * count
                    )
                tracker = Tracker(reference, points, subset=n, upsample=upsample)
                tracker.update(live[0])
                memory = _peak_kib(lambda t=tracker, frame=live[1]: t.update(frame))
                tracker_rate[(n, upsample, count)] = rates[0]
                print(
                    f"{n:4d} {upsample:5d} {count:4d} {theirs:10.0f} {ours_pairs:9.0f} "
                    f"{ours_pairs / theirs:6.1f} {rates[0]:9.0f} {rates[0] / theirs:6.1f} "
                    f"{rates[1]:9.0f} {rates[1] / theirs:6.1f} {memory:9.0f}"
                )
    if (64, 100, 20) in tracker_rate and (64, 1000, 20) in tracker_rate:
        slowdown = tracker_rate[(64, 100, 20)] / tracker_rate[(64, 1000, 20)]
        print(
            f"\nN = 64, K = 20, live: the tracker at κ = 1000 is {slowdown:.2f}x slower "
            "than at κ = 100"
        )
    return 0


def _cut(image: np.ndarray, point: Point, n: int) -> np.ndarray:
    top, left = int(point.y) - n // 2, int(point.x) - n // 2
    return image[top : top + n, left : left + n]


if __name__ == "__main__":
    sys.exit(main())
