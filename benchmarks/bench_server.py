"""The monitoring server under load: 200 stations uploading 640 × 480 PNGs at once.

Run: ``.venv/bin/python benchmarks/bench_server.py`` (``--stations 200 --images 5``;
``--db postgresql://…`` against a PostgreSQL server instead of the embedded SQLite).

``rtcorr server serve`` runs in a process of its own on loopback; this process is the
200 stations, each a task of one asyncio loop speaking tus 1.0 over httpx (creation,
then one PATCH with the whole file and its ``Upload-Checksum``). Each station uploads
its images one after the other, all stations at once. Printed:

* uploads per second, sustained over the whole run, and the p50/p99/max latency of an
  upload (creation to the last acknowledgement);
* the analysis throughput (images analysed per second while the queue held work, from
  the ``results`` timestamps), and whether it kept up with the uploads;
* lost (acknowledged, not stored) and duplicated (stored or analysed twice): both must
  be 0.

The reference, in this process on the same images: the floor of the two costs, a plain
HTTP ``PUT`` of each file to a bare Starlette endpoint that writes it to disk (no tus, no
checks, no database), and the tracker alone on the decoded images (no queue, no
database). Targets (the issue): ≥ 50 uploads/s, analysis ≥ 20 images/s, on this 2-core
machine where the server, its worker and the 200 stations share the two cores.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import datetime
import hashlib
import io
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rtcorr.app.monitor.scene import SiteScene

RTCORR = str(Path(sys.executable).with_name("rtcorr"))
SITE = """
subset = 64
upsample = 1000
reference_point = "fixed"
[[points]]
name = "fixed"
x = 80
y = 80
[[points]]
name = "p1"
x = 320
y = 200
[[points]]
name = "p2"
x = 480
y = 360
[[extensometers]]
name = "crack"
a = "p1"
b = "p2"
"""
START = datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def cli(*args: str) -> str:
    done = subprocess.run([RTCORR, "server", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(done.stderr)
    return done.stdout


def metadata(**items: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in items.items())


async def station(
    client: Any, url: str, token: str, bodies: list[bytes], first: int, latencies: list[float]
) -> int:
    acknowledged = 0
    for k, body in enumerate(bodies):
        start = time.perf_counter()
        headers = {"Authorization": f"Bearer {token}", "Tus-Resumable": "1.0.0"}
        created = await client.post(
            f"{url}/api/v1/uploads/",
            headers={
                **headers,
                "Upload-Length": str(len(body)),
                "Upload-Metadata": metadata(
                    kind="image",
                    sha256=hashlib.sha256(body).hexdigest(),
                    captured_at=(START + datetime.timedelta(hours=first + k)).isoformat(),
                    filename=f"img_{first + k}.png",
                ),
            },
        )
        created.raise_for_status()
        location = created.headers["location"]
        sha1 = base64.b64encode(hashlib.sha1(body).digest()).decode()
        patched = await client.patch(
            f"{url}{location}" if location.startswith("/") else location,
            content=body,
            headers={
                **headers,
                "Upload-Offset": "0",
                "Content-Type": "application/offset+octet-stream",
                "Upload-Checksum": f"sha1 {sha1}",
            },
        )
        patched.raise_for_status()
        latencies.append(time.perf_counter() - start)
        acknowledged += 1
    return acknowledged


async def stations(url: str, tokens: list[str], bodies: list[bytes], per: int) -> dict[str, Any]:
    import httpx

    latencies: list[float] = []
    limits = httpx.Limits(max_connections=len(tokens), max_keepalive_connections=len(tokens))
    async with httpx.AsyncClient(timeout=120, limits=limits) as client:
        start = time.perf_counter()
        counts = await asyncio.gather(
            *(
                station(
                    client,
                    url,
                    token,
                    [bodies[(s * per + k) % len(bodies)] for k in range(per)],
                    s * per,
                    latencies,
                )
                for s, token in enumerate(tokens)
            )
        )
        elapsed = time.perf_counter() - start
    return {"acknowledged": sum(counts), "elapsed": elapsed, "latencies": latencies}


def reference_put(bodies: list[bytes], count: int, concurrency: int) -> float:
    """Return the uploads per second of a bare PUT-to-disk endpoint, in this process."""
    import httpx
    import uvicorn
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import Response
    from starlette.routing import Route

    folder = Path(tempfile.mkdtemp(prefix="bench-put-"))

    async def put(request: Request) -> Response:
        body = await request.body()
        (folder / request.path_params["name"]).write_bytes(body)
        return Response(status_code=204)

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            Starlette(routes=[Route("/{name}", put, methods=["PUT"])]),
            host="127.0.0.1",
            port=port,
            log_level="warning",
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.01)

    async def run() -> float:
        async with httpx.AsyncClient(timeout=120) as client:
            semaphore = asyncio.Semaphore(concurrency)

            async def one(k: int) -> None:
                async with semaphore:
                    answer = await client.put(
                        f"http://127.0.0.1:{port}/f{k}", content=bodies[k % len(bodies)]
                    )
                    answer.raise_for_status()

            start = time.perf_counter()
            await asyncio.gather(*(one(k) for k in range(count)))
            return count / (time.perf_counter() - start)

    rate = asyncio.run(run())
    server.should_exit = True
    thread.join(timeout=10)
    return rate


def reference_tracker(images: list[np.ndarray]) -> float:
    """Return the images per second of the tracker alone on decoded images."""
    from rtcorr.app.monitor.server.sites import parse_site_config

    tracker = parse_site_config(SITE).measurement.tracker(images[0])
    start = time.perf_counter()
    for image in images[1:]:
        tracker.update(image)
    return (len(images) - 1) / (time.perf_counter() - start)


def analysis_rate(data: Path, db: str | None) -> tuple[int, float, int, int, int]:
    import sqlalchemy as sa

    from rtcorr.app.monitor.server.database import Database

    with Database(data, db) as database, database.begin() as connection:
        stamps = [
            row[0]
            for row in connection.execute(
                sa.text("SELECT analysed_at FROM results ORDER BY analysed_at")
            )
        ]
        images = connection.execute(sa.text("SELECT count(*) FROM images")).scalar_one()
        distinct = connection.execute(
            sa.text("SELECT count(DISTINCT site_id || ':' || sha256) FROM images")
        ).scalar_one()
        twice = connection.execute(
            sa.text(
                "SELECT count(*) FROM (SELECT image_id FROM results GROUP BY image_id, version "
                "HAVING count(*) > 1) AS t"
            )
        ).scalar_one()
    if isinstance(stamps[0], str):
        stamps = [datetime.datetime.fromisoformat(s) for s in stamps]
    span = (stamps[-1] - stamps[0]).total_seconds() if len(stamps) > 1 else float("nan")
    return len(stamps), (len(stamps) - 1) / span, int(images), int(distinct), int(twice)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stations", type=int, default=200)
    parser.add_argument("--images", type=int, default=5, help="Images each station uploads.")
    parser.add_argument("--db", default=None)
    parser.add_argument("--workers", type=int, default=1, help="Analysis threads.")
    options = parser.parse_args()

    scene = SiteScene()
    shots = [scene.image(k).pixels for k in range(24)]
    bodies = [png(p) for p in shots]
    print(
        f"{options.stations} stations × {options.images} images of 640 × 480 "
        f"({statistics.mean(map(len, bodies)) / 1024:.0f} KiB PNG), {os.cpu_count()} cores"
    )
    with tempfile.TemporaryDirectory(prefix="bench-server-") as tmp:
        data = Path(tmp) / "data"
        site = Path(tmp) / "site.toml"
        site.write_text(SITE)
        db = ["--db", options.db] if options.db else []
        tokens = []
        for s in range(options.stations // 10 or 1):
            cli("add-site", f"site{s}", "--config", str(site), "--data", str(data), *db)
        sites = options.stations // 10 or 1
        for s in range(options.stations):
            tokens.append(
                cli(
                    "add-station",
                    f"st{s}",
                    "--site",
                    f"site{s % sites}",
                    "--data",
                    str(data),
                    *db,
                ).splitlines()[-1]
            )
        port = free_port()
        server = subprocess.Popen(
            [
                RTCORR,
                "server",
                "serve",
                "--data",
                str(data),
                "--port",
                str(port),
                "--workers",
                str(options.workers),
                *db,
            ],
            stdout=subprocess.DEVNULL,
        )
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                    break
                except OSError:
                    time.sleep(0.05)
            run = asyncio.run(stations(f"http://127.0.0.1:{port}", tokens, bodies, options.images))
            uploaded = run["acknowledged"]
            uploads_over = time.perf_counter()
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                analysed, rate, images, distinct, twice = analysis_rate(data, options.db)
                if analysed >= images:
                    break
                time.sleep(0.5)
            finished = time.perf_counter()
        finally:
            server.send_signal(signal.SIGINT)
            server.wait(timeout=30)
        latencies = sorted(run["latencies"])
        p = lambda q: latencies[min(len(latencies) - 1, int(q * len(latencies)))]  # noqa: E731
        print(
            f"uploads: {uploaded} acknowledged in {run['elapsed']:.1f} s = "
            f"{uploaded / run['elapsed']:.1f} uploads/s (target ≥ 50); latency p50 "
            f"{1e3 * p(0.5):.0f} ms, p99 {1e3 * p(0.99):.0f} ms, max {1e3 * latencies[-1]:.0f} ms"
        )
        print(
            f"analysis: {analysed} images at {rate:.1f} images/s while the queue held work "
            f"(target ≥ 20); the last {finished - uploads_over:.1f} s after the last upload"
        )
        print(
            f"lost: {uploaded - images} (acknowledged, not stored); duplicated: "
            f"{images - distinct} stored twice, {twice} analysed twice"
        )
    decoded = [np.asarray(s) for s in shots]
    put = reference_put(bodies, 400, 200)
    print(f"reference: a bare PUT to disk (no tus, no checks, no database) {put:.0f} uploads/s")
    print(f"reference: the tracker alone {reference_tracker(decoded):.0f} images/s")


if __name__ == "__main__":
    main()
