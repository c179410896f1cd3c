"""Whether this machine's cores are independent: a loop alone, and beside a busy core.

Run: ``.venv/bin/python benchmarks/machine_cores.py [--rounds 5]`` (Linux: it pins with
``sched_setaffinity``; not part of ``make bench``). A pure-Python loop runs pinned to the
last core, alone and then with a busy loop pinned to each other core, in turn, several
rounds. On independent cores the loop beside busy ones runs as fast as alone. Where it is
slower, any work on the other cores (a browser drawing the live page, a second
measurement) slows a measurement by about that much times the cores' load: virtual CPUs
that share a physical core (SMT siblings) or a power budget do that. On the 2-core
development machine it was 48-52 % slower (medians of two runs; single loops 25-88 %).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

BUSY = "import os, sys\nos.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True: pass"


def _loop() -> float:
    began = time.perf_counter()
    total = 0
    for k in range(5_000_000):
        total += k & 7
    return time.perf_counter() - began


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        print("one core only: nothing to compare", file=sys.stderr)
        return 1
    here, others = cores[-1], cores[:-1]
    os.sched_setaffinity(0, {here})
    alone, beside = [], []
    for _ in range(args.rounds):
        alone.append(_loop())
        hogs = [subprocess.Popen([sys.executable, "-c", BUSY, str(core)]) for core in others]
        try:
            time.sleep(0.3)  # the loops start and spin
            beside.append(_loop())
        finally:
            for hog in hogs:
                hog.kill()
                hog.wait()
    slower = [100 * (b / a - 1) for a, b in zip(alone, beside, strict=True)]
    print(
        f"a loop on core {here}: alone median {statistics.median(alone):.3f} s, with "
        f"{len(others)} other core(s) busy {statistics.median(beside):.3f} s: "
        f"{statistics.median(slower):+.0f} % ({', '.join(f'{s:+.0f}' for s in slower)})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
