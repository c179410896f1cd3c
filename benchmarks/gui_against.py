"""The app's cost to a measurement, this checkout against another revision, alternating.

Run: ``.venv/bin/python benchmarks/gui_against.py REV [--pairs 3] [--windows 6]`` (not
part of ``make bench``; needs what ``bench_gui.py`` needs, and git). REV is checked out
in a temporary git worktree. Each pair runs this checkout, then REV, each in an
interpreter of its own with its ``src/`` and ``benchmarks/`` first on the path:
``bench_gui.without_page`` between two bare runs (the app with no page), then
``bench_gui.alternating``, the page's browser stopped and resumed every 3 s during one
measurement (the page's cost, window by window). REV's ``bench_gui`` must have both
(``62526e7`` and later). The machine's speed drifts within minutes: compare within a pair.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def one(checkout: Path, windows: int) -> dict[str, float]:
    """Measure with `checkout`'s code (this interpreter's path set to it)."""
    sys.path[:0] = [str(checkout / "src"), str(checkout / "benchmarks")]
    from playwright.sync_api import sync_playwright

    import bench_gui

    images = bench_gui._images()
    with tempfile.TemporaryDirectory() as folder, sync_playwright() as playwright:
        out = Path(folder)
        before = bench_gui.bare(images, out / "bare")
        alone = bench_gui.without_page(images, out / "alone")
        after = bench_gui.bare(images, out / "bare")
        costs, busy = bench_gui.alternating(images, out / "windows", playwright, pairs=windows)
    return {
        "no_page": 100 * (1 - alone / ((before + after) / 2)),
        "page": statistics.median(costs),
        "browser": busy,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revision")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--windows", type=int, default=6, help="page windows a run")
    parser.add_argument("--one", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.one, args.windows)))
        return 0
    with tempfile.TemporaryDirectory() as folder:
        other = Path(folder) / "other"
        subprocess.run(
            ["git", "-C", str(HERE), "worktree", "add", "--detach", str(other), args.revision],
            check=True,
            capture_output=True,
        )
        try:
            results: dict[str, list[dict[str, float]]] = {"this checkout": [], args.revision: []}
            for _ in range(args.pairs):
                for label, checkout in (("this checkout", HERE), (args.revision, other)):
                    # -P: this script's folder stays off the path, so that the checkout's
                    # own bench_gui is the one imported.
                    run = subprocess.run(
                        [
                            sys.executable,
                            "-P",
                            __file__,
                            args.revision,
                            "--one",
                            str(checkout),
                            "--windows",
                            str(args.windows),
                        ],
                        check=True,
                        capture_output=True,
                        text=True,
                        cwd=checkout,
                    )
                    result = json.loads(run.stdout.splitlines()[-1])
                    results[label].append(result)
                    print(
                        f"{label:>14}: page {result['page']:+5.1f} % (browser "
                        f"{result['browser']:.2f} core), no page {result['no_page']:+5.1f} %",
                        flush=True,
                    )
        finally:
            subprocess.run(
                ["git", "-C", str(HERE), "worktree", "remove", "--force", str(other)],
                check=False,
                capture_output=True,
            )
    for label, runs in results.items():
        pages = ", ".join(f"{r['page']:.1f}" for r in runs)
        alone = ", ".join(f"{r['no_page']:.1f}" for r in runs)
        print(f"{label:>14}: page {pages} %; no page {alone} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
