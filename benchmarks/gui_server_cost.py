"""What the app's server costs a measurement: a WebSocket client started and stopped.

Run: ``.venv/bin/python benchmarks/gui_server_cost.py [--pairs 5] [--window 3]
[--no-preview] [--tick 15] [--fps 15]`` (not part of ``make bench``; Linux, for the thread's
counters). One long measurement through the app (the source and settings of
``bench_gui.py``); a Python WebSocket client in another process, which takes every
message and draws nothing, is started and killed in turn. For each window it prints the
measurement's rate and, from ``/proc/PID/task/PID/schedstat`` and ``stat`` of the
measuring process's main thread (the session), the share of time it ran, waited on the
run queue or was blocked (waiting for frames, locks), its
voluntary and involuntary switches a second, its CPU time per frame and its user and
system time. ``--no-preview`` sends no live frames (status and samples only);
``--tick`` sets the server's fastest loop rate (``server.PREVIEW_RATE``); ``--fps``, the live
view's rate the client asks for.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_gui import CONFIG, _images, window_costs
from bench_measure import MemorySequence
from gui_cost_breakdown import CLIENT
from rtcorr.app.web import server as web_server
from rtcorr.app.web.controller import Controller
from rtcorr.app.web.server import LiveServer

COLUMNS = ("frames/s", "ran", "run queue", "blocked", "vol/s", "invol/s", "µs/frame", "user", "sys")


def _counters(pid: int) -> tuple[float, ...]:
    """Seconds run and waited on the run queue, switches, user and system seconds."""
    task = Path(f"/proc/{pid}/task/{pid}")
    ran, waited, _ = (int(v) for v in (task / "schedstat").read_text().split())
    status = dict(
        line.split(":", 1) for line in (task / "status").read_text().splitlines() if ":" in line
    )
    fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return (
        ran / 1e9,
        waited / 1e9,
        float(status["voluntary_ctxt_switches"]),
        float(status["nonvoluntary_ctxt_switches"]),
        int(fields[11]) / tick,
        int(fields[12]) / tick,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--window", type=float, default=3.0, help="seconds a window")
    parser.add_argument("--no-preview", action="store_true", help="send no live frames")
    parser.add_argument("--tick", type=float, default=web_server.PREVIEW_RATE)
    parser.add_argument("--fps", type=float, default=web_server.PREVIEW_RATE)
    args = parser.parse_args()
    web_server.PREVIEW_RATE = args.tick
    rows: list[tuple[bool, tuple[float, ...]]] = []
    with tempfile.TemporaryDirectory() as folder:
        controller = Controller(MemorySequence(_images(), 10**8, 100.0), out=Path(folder))
        with controller, LiveServer(controller, port=0) as server:
            controller.load_config(CONFIG)
            if args.no_preview:
                controller.preview = lambda *_, **__: None  # type: ignore[method-assign]
            url = server.url.replace("http", "ws", 1) + "ws"
            pid = controller.start_measurement()["pid"]
            time.sleep(1.0)
            client = None
            try:
                for k in range(2 * args.pairs + 1):
                    connected = k % 2 == 1
                    if connected:
                        client = subprocess.Popen(
                            [sys.executable, "-c", CLIENT, url, str(args.fps)]
                        )
                    elif client is not None:
                        client.kill()
                        client.wait()
                    time.sleep(1.5)  # the client's interpreter starts and connects
                    frames, began = controller.progress()[1], time.monotonic()
                    before = _counters(pid)
                    time.sleep(args.window)
                    after = _counters(pid)
                    seconds = time.monotonic() - began
                    count = controller.progress()[1] - frames
                    ran, waited, vol, invol, user, system = (
                        (b - a) / seconds for a, b in zip(before, after, strict=True)
                    )
                    row = (
                        count / seconds,
                        ran,
                        waited,
                        1 - ran - waited,
                        vol,
                        invol,
                        1e6 * ran * seconds / max(1, count),
                        user,
                        system,
                    )
                    rows.append((connected, row))
                    state = "client" if connected else "none  "
                    print(
                        state, "  ".join(f"{n} {v:.3f}" for n, v in zip(COLUMNS, row, strict=True))
                    )
            finally:
                if client is not None and client.poll() is None:
                    client.kill()
                    client.wait()
                controller.stop_measurement()
    for connected in (False, True):
        medians = [statistics.median(r[i] for c, r in rows if c == connected) for i in range(9)]
        label = "with the client" if connected else "without       "
        print(
            f"median {label}",
            "  ".join(f"{n} {v:.3f}" for n, v in zip(COLUMNS, medians, strict=True)),
        )
    costs = window_costs([r[0] for _, r in rows])
    print(
        f"the client's cost: median {statistics.median(costs):+.1f} % "
        f"({', '.join(f'{c:+.0f}' for c in costs)})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
