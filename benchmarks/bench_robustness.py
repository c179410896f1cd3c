"""Jumps of up to N/3: how many points the tracker finds, loses, or gets wrong.

Run: ``.venv/bin/python benchmarks/bench_robustness.py [--quick]`` (part of ``make
bench``).

For each subset size N (32, 48, 64), noise σ (1 and 2 grey levels) and jump size (0.1,
0.2, 0.3 and 1/3 of N, in random directions), the simulated specimen is moved rigidly
by the jump and a grid of points (whose subsets stay in the frame) is measured cold, in
one frame, as after a knock. It prints, for rtcorr's :class:`rtcorr.Tracker`:

- ``right``: valid and within 0.05 px of the truth;
- ``lost``: NaN (the instrument says it does not know);
- ``wrong``: valid but more than 0.05 px off — the count that must be 0;

and, as the reference in the same run, the same subsets (cut at the points' fixed
positions) registered by ``skimage.registration.phase_cross_correlation`` at
``upsample_factor=100``, which has no way to say "lost": its ``wrong`` count is every
subset it does not get within 0.05 px (the plain method on subsets cut from a larger image
is biased by a tenth of a pixel and more, see docs/registration.md), and ``> 0.5 px``
those it gets wrong by more than half a pixel.
"""

from __future__ import annotations

import argparse
import sys
import warnings

import numpy as np
from skimage.registration import phase_cross_correlation

from rtcorr import DegenerateSubsetWarning, Tracker
from rtcorr.core.field import grid_points
from rtcorr.core.synthetic import Specimen, Translation

TOLERANCE = 0.05  # px


def _case(n: int, noise: float, jump: float, seed: int, *, skimage: bool) -> dict[str, int]:
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi)
    u, v = jump * np.cos(angle), jump * np.sin(angle)
    reference = Specimen(seed=seed, noise=noise).reference()
    current = Specimen(seed=seed, noise=noise, motions=[Translation(u=u, v=v)]).frame(1)
    rows, cols = reference.shape
    reach = int(np.ceil(jump)) + 1
    points = [
        p
        for p in grid_points(reference.shape, subset=n, step=32).points()
        if n // 2 + reach <= p.x < cols - n // 2 - reach
        and n // 2 + reach <= p.y < rows - n // 2 - reach
    ]
    tracker = Tracker(reference, points, subset=n, upsample=100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DegenerateSubsetWarning)
        sample = tracker.update(current)
    error = np.hypot(sample.u - u, sample.v - v)
    lost = np.isnan(error)
    counts = {
        "points": len(points),
        "right": int((~lost & (error <= TOLERANCE)).sum()),
        "lost": int(lost.sum()),
        "wrong": int((~lost & (error > TOLERANCE)).sum()),
    }
    if skimage:
        wrong = far = 0
        for p in points:
            x0, y0 = int(p.x) - n // 2, int(p.y) - n // 2
            shift, _, _ = phase_cross_correlation(
                reference[y0 : y0 + n, x0 : x0 + n].astype(float),
                current[y0 : y0 + n, x0 : x0 + n].astype(float),
                upsample_factor=100,
                normalization=None,
            )
            # scikit-image returns (-v, -u).
            off = float(np.hypot(-shift[1] - u, -shift[0] - v))
            wrong += int(off > TOLERANCE)
            far += int(off > 0.5)
        counts["skimage_wrong"] = wrong
        counts["skimage_far"] = far
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed per case")
    args = parser.parse_args(argv)
    seeds = range(1) if args.quick else range(3)
    print(
        f"{'N':>3} {'σ':>3} {'jump px':>8} {'points':>7} {'right':>6} {'lost':>5} "
        f"{'wrong':>6} {'found %':>8} {'skimage wrong':>14} {'> 0.5 px':>9}"
    )
    total_wrong, worst_found = 0, 100.0
    for n in (32, 48, 64):
        for noise in (1.0, 2.0):
            for fraction in (0.1, 0.2, 0.3, 1 / 3):
                jump = fraction * n
                sums: dict[str, int] = {}
                for seed in seeds:
                    counts = _case(n, noise, jump, 100 + seed, skimage=True)
                    for key, value in counts.items():
                        sums[key] = sums.get(key, 0) + value
                found = 100.0 * sums["right"] / sums["points"]
                total_wrong += sums["wrong"]
                worst_found = min(worst_found, found)
                print(
                    f"{n:>3} {noise:>3.0f} {jump:>8.1f} {sums['points']:>7} {sums['right']:>6} "
                    f"{sums['lost']:>5} {sums['wrong']:>6} {found:>8.2f} "
                    f"{sums['skimage_wrong']:>14} {sums['skimage_far']:>9}",
                    flush=True,
                )
    print(
        f"\nrtcorr: {total_wrong} points reported valid more than {TOLERANCE} px off; "
        f"at least {worst_found:.2f} % found in every case (targets: 0 and 99 %)"
    )
    return 0 if total_wrong == 0 and worst_found >= 99.0 else 1


if __name__ == "__main__":
    sys.exit(main())
