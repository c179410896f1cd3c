"""Batch engine throughput and memory, against a scikit-image phase_cross_correlation loop.

(1) one 50 x 50 subset at kappa = 200 on a memory-mapped MRAW (default 20,000 frames of
128 x 128): frames/s end to end with 1 and 2 workers, peak memory of the parent
(tracemalloc) and of the children (ru_maxrss); (2) a 100,000-frame 64 x 64 MRAW: peak RSS
of self and children; (3) Dask LocalCluster with 2 workers against 1 worker.

Run: python benchmarks/bench_batch.py [--frames 20000] [--long 100000] [--skimage 1000]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from rtcorr.app.batch import measure_batch
from rtcorr.core.gauges import Point
from rtcorr.core.synthetic import Specimen, Translation
from rtcorr.io.config import MeasurementConfig
from rtcorr.io.sources import open_source
from rtcorr.io.writers import write_sequence


def _mraw(folder: Path, frames: int, size: int) -> str:
    specimen = Specimen(shape=(size, size), motions=[Translation(u=30.0, v=-20.0)])
    base = [specimen.frame(k) for k in range(64)]  # a cycle of 64 distinct frames
    images = (np.clip(base[k % 64], 0, 255).astype(np.uint8) for k in range(frames))
    return str(write_sequence(images, folder / f"seq{frames}", format="mraw", fps=10000.0))


def _config(size: int) -> MeasurementConfig:
    return MeasurementConfig(subset=50, upsample=200, points=(Point("p", size / 2, size / 2),))


def _rss_mb(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024


def _skimage(path: str, frames: int, size: int) -> float:
    from skimage.registration import phase_cross_correlation

    source = open_source(path)
    half, c = 25, size // 2
    ref = source.get_frame(0).image[c - half : c + half, c - half : c + half].astype(float)
    start = time.perf_counter()
    for k in range(frames):
        cur = source.get_frame(k).image[c - half : c + half, c - half : c + half].astype(float)
        phase_cross_correlation(ref, cur, upsample_factor=200)
    source.close()
    return frames / (time.perf_counter() - start)


def _run(
    path: str, out: Path, size: int, trace: bool = False, **options: object
) -> tuple[float, float]:
    # tracemalloc slows Python code that runs under it: frames/s are timed without it.
    if trace:
        tracemalloc.start()
    start = time.perf_counter()
    summary = measure_batch(path, config=_config(size), out=out, hdf5=True, **options)  # type: ignore[arg-type]
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1] if trace else 0
    tracemalloc.stop()
    assert summary.status == "complete", summary
    return summary.frames / seconds, peak / 2**20


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--long", type=int, default=100_000)
    parser.add_argument("--skimage", type=int, default=1_000)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = _mraw(folder, args.frames, 128)
        rate = _skimage(path, args.skimage, 128)
        print(f"skimage phase_cross_correlation loop (1 process): {rate:8.0f} frames/s")
        print(f"(1) {args.frames} frames of 128x128 MRAW, one 50x50 subset, kappa=200")
        for workers in (1, args.workers):
            fps, _ = _run(path, folder / f"out{workers}", 128, workers=workers)
            _, peak = _run(path, folder / f"mem{workers}", 128, trace=True, workers=args.workers)
            print(
                f"    workers={workers}: {fps:8.0f} frames/s end to end; parent tracemalloc "
                f"peak {peak:6.1f} MB; children max RSS {_rss_mb(resource.RUSAGE_CHILDREN):6.0f} MB"
            )
        half = _mraw(folder, args.frames // 4, 128)
        _, peak = _run(half, folder / "quarter", 128, trace=True, workers=args.workers)
        print(
            f"    {args.frames // 4} frames: parent tracemalloc peak {peak:6.1f} MB "
            "(flat in length)"
        )
        long = _mraw(folder, args.long, 64)
        config_size = 64
        start = time.perf_counter()
        summary = measure_batch(
            long, config=MeasurementConfig(subset=50, upsample=200, points=(Point("p", 32, 32),)),
            out=folder / "long", workers=args.workers, progress=False,
        )  # fmt: skip
        seconds = time.perf_counter() - start
        print(
            f"(2) {summary.frames} frames of {config_size}x{config_size}: "
            f"{summary.frames / seconds:8.0f} frames/s; peak RSS self "
            f"{_rss_mb(resource.RUSAGE_SELF):6.0f} MB, children "
            f"{_rss_mb(resource.RUSAGE_CHILDREN):6.0f} MB (target < 500 MB)"
        )
        rates = {}
        for workers in (1, args.workers):
            rates[workers], _ = _run(
                path, folder / f"dask{workers}", 128, workers=workers, scheduler="local"
            )
            print(f"(3) Dask LocalCluster {workers} worker(s): {rates[workers]:8.0f} frames/s")
        print(f"    ratio {args.workers} vs 1: {rates[args.workers] / rates[1]:.2f}x (target 1.7x)")


if __name__ == "__main__":
    main()
