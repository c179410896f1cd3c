"""Time the pattern report on a 2000 x 1000 image against a match_template loop.

Run: ``python benchmarks/bench_pattern.py [--samples 400]``. Prints the time of
`rtcorr.core.pattern.pattern_report` with N in {10, 30} and of a reference that computes the
same NCC maps, one subset at a time, with ``skimage.feature.match_template``, and the largest
difference between the two maps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from skimage.feature import match_template

from rtcorr.core.pattern import pattern_report, subset_quality
from rtcorr.core.synthetic import Specimen


def _reference(image: np.ndarray, n: int, samples: int) -> tuple[float, float]:
    q = subset_quality(image, n, samples=samples)
    f = image.astype(float)
    start = time.perf_counter()
    worst = 0.0
    for y in q.y:
        for x in q.x:
            top, left = round(y - (n - 1) / 2), round(x - (n - 1) / 2)
            region = f[top - n : top + 2 * n, left - n : left + 2 * n]
            surface = match_template(region, f[top : top + n, left : left + n])
            worst = max(worst, float(np.abs(surface).max()))
    elapsed = time.perf_counter() - start
    difference = max(
        float(np.abs(s - match_template(*_cut(f, x, y, n))).max())
        for s, (x, y) in zip(q.ncc_examples, q.ncc_examples_at, strict=True)
    )
    return elapsed, difference


def _cut(f: np.ndarray, x: float, y: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    top, left = round(y - (n - 1) / 2), round(x - (n - 1) / 2)
    return f[top - n : top + 2 * n, left - n : left + 2 * n], f[top : top + n, left : left + n]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    image = Specimen((1000, 2000), noise=1.0, seed=0).reference()
    sizes = [10, 30]
    times = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        report = pattern_report(image, sizes, samples=args.samples)
        times.append(time.perf_counter() - start)
    print(f"image 2000 x 1000 px uint8, N = {sizes}, {args.samples} subsets per size")
    print(f"pattern_report (MIG, entropy, balance, NCC maps, α, CRLB): best {min(times):.3f} s")
    total = 0.0
    for n in sizes:
        elapsed, difference = _reference(image, n, args.samples)
        total += elapsed
        print(
            f"  reference match_template loop, N = {n}: {elapsed:.3f} s "
            f"(max |Δ NCC| {difference:.1e})"
        )
    print(
        f"reference NCC maps alone: {total:.3f} s; recommended N = {report['recommended_subset']}"
    )


if __name__ == "__main__":
    main()
