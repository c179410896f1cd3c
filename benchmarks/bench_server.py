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

from rtcorr.app.monitor.scene import SITE_CONFIG, SiteScene
from rtcorr.app.monitor.server.admin import add_station, put_site
from rtcorr.app.monitor.server.context import ServerContext
from rtcorr.app.monitor.server.sites import parse_site_config

RTCORR = str(Path(sys.executable).with_name("rtcorr"))
SITE = SITE_CONFIG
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


def cpu_s(pid: int) -> float:
    """Return the CPU seconds (user + system) a process has used, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def metadata(**items: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in items.items())


async def upload(
    client: Any, url: str, token: str, body: bytes, index: int, *, one_request: bool = True
) -> None:
    """Upload one file with tus: creation with the whole file (creation-with-upload).

    Or creation then one PATCH; the file's SHA-1 in ``Upload-Checksum`` either way.
    """
    headers = {"Authorization": f"Bearer {token}", "Tus-Resumable": "1.0.0"}
    sha1 = base64.b64encode(hashlib.sha1(body).digest()).decode()
    carry = {
        "Content-Type": "application/offset+octet-stream",
        "Upload-Checksum": f"sha1 {sha1}",
    }
    created = await client.post(
        f"{url}/api/v1/uploads/",
        content=body if one_request else None,
        headers={
            **headers,
            **(carry if one_request else {}),
            "Upload-Length": str(len(body)),
            "Upload-Metadata": metadata(
                kind="image",
                sha256=hashlib.sha256(body).hexdigest(),
                captured_at=(START + datetime.timedelta(hours=index)).isoformat(),
                filename=f"img_{index}.png",
            ),
        },
    )
    created.raise_for_status()
    if one_request and created.headers.get("upload-offset") == str(len(body)):
        return
    location = created.headers["location"]
    patched = await client.patch(
        f"{url}{location}" if location.startswith("/") else location,
        content=body,
        headers={**headers, **carry, "Upload-Offset": "0"},
    )
    patched.raise_for_status()


async def station(
    client: Any,
    url: str,
    token: str,
    bodies: list[bytes],
    first: int,
    latencies: list[float],
    retries: list[str],
    one_request: bool,
) -> int:
    import httpx

    acknowledged = 0
    for k, body in enumerate(bodies):
        start = time.perf_counter()
        for attempt in range(5):
            try:
                await upload(client, url, token, body, first + k, one_request=one_request)
                break
            except (httpx.TransportError, httpx.HTTPStatusError) as error:
                # What a station does: send again; the server acknowledges a file it has.
                retries.append(type(error).__name__)
                if attempt == 4:
                    raise
                await asyncio.sleep(0.5)
        latencies.append(time.perf_counter() - start)
        acknowledged += 1
    return acknowledged


async def stations(
    url: str, tokens: list[str], bodies: list[bytes], per: int, one_request: bool
) -> dict[str, Any]:
    import httpx

    latencies: list[float] = []
    retries: list[str] = []
    limits = httpx.Limits(max_connections=len(tokens), max_keepalive_connections=len(tokens))
    async with httpx.AsyncClient(timeout=120, limits=limits) as client:
        start = time.perf_counter()
        counts = await asyncio.gather(
            *(
                station(
                    client,
                    url,
                    token,
                    bodies[s * per : (s + 1) * per],
                    s * per,
                    latencies,
                    retries,
                    one_request,
                )
                for s, token in enumerate(tokens)
            )
        )
        elapsed = time.perf_counter() - start
    return {
        "acknowledged": sum(counts),
        "elapsed": elapsed,
        "latencies": latencies,
        "retries": retries,
    }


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
    parser.add_argument(
        "--worker-process",
        action="store_true",
        help="Analyse in a process of its own (rtcorr server work), not in the server's.",
    )
    parser.add_argument(
        "--two-requests",
        action="store_true",
        help="Creation, then a PATCH (as tuspy does), not creation-with-upload.",
    )
    options = parser.parse_args()

    scene = SiteScene()
    shots = [scene.image(k).pixels for k in range(24)]
    total = options.stations * options.images

    def distinct(k: int) -> bytes:
        # Each upload its own bytes (the same bytes twice are one image: idempotence),
        # marked in a corner far from every subset.
        pixels = shots[k % len(shots)].copy()
        pixels[0, :4] = np.frombuffer(k.to_bytes(4, "little"), dtype=np.uint8)
        return png(pixels)

    bodies = [distinct(k) for k in range(total)]
    print(
        f"{options.stations} stations × {options.images} images of 640 × 480 "
        f"({statistics.mean(map(len, bodies)) / 1024:.0f} KiB PNG), {os.cpu_count()} cores"
    )
    with tempfile.TemporaryDirectory(prefix="bench-server-") as tmp:
        data = Path(tmp) / "data"
        db = ["--db", options.db] if options.db else []
        context = ServerContext.open(data, options.db)
        sites = options.stations // 10 or 1
        config = parse_site_config(SITE)
        for s in range(sites):
            put_site(context, f"site{s}", config)
        tokens = [
            add_station(context, f"st{s}", f"site{s % sites}") for s in range(options.stations)
        ]
        context.db.close()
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
                "0" if options.worker_process else str(options.workers),
                *db,
            ],
            stdout=subprocess.DEVNULL,
        )
        worker = None
        if options.worker_process:
            worker = subprocess.Popen(
                [RTCORR, "server", "work", "--data", str(data), "--workers", "1", *db],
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
            server_before, client_before = cpu_s(server.pid), time.process_time()
            worker_before = cpu_s(worker.pid) if worker is not None else 0.0
            run = asyncio.run(
                stations(
                    f"http://127.0.0.1:{port}",
                    tokens,
                    bodies,
                    options.images,
                    not options.two_requests,
                )
            )
            uploaded = run["acknowledged"]
            uploads_over = time.perf_counter()
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                analysed, rate, images, distinct, twice = analysis_rate(data, options.db)
                if analysed >= images:
                    break
                time.sleep(0.5)
            finished = time.perf_counter()
            server_cpu = cpu_s(server.pid) - server_before
            if worker is not None:
                server_cpu += cpu_s(worker.pid) - worker_before
            client_cpu = time.process_time() - client_before
        finally:
            for process in (server, worker):
                if process is not None:
                    process.send_signal(signal.SIGINT)
                    process.wait(timeout=30)
        latencies = sorted(run["latencies"])
        p = lambda q: latencies[min(len(latencies) - 1, int(q * len(latencies)))]  # noqa: E731
        print(
            f"uploads: {uploaded} acknowledged in {run['elapsed']:.1f} s = "
            f"{uploaded / run['elapsed']:.1f} uploads/s (target ≥ 50); latency p50 "
            f"{1e3 * p(0.5):.0f} ms, p99 {1e3 * p(0.99):.0f} ms, max {1e3 * latencies[-1]:.0f} ms; "
            f"{len(run['retries'])} retries ({', '.join(sorted(set(run['retries']))) or 'none'})"
        )
        print(
            f"analysis: {analysed} images at {rate:.1f} images/s while the queue held work "
            f"(target ≥ 20); the last {finished - uploads_over:.1f} s after the last upload"
        )
        print(
            f"CPU: the server {1e3 * server_cpu / uploaded:.1f} ms an image (upload and "
            f"analysis: {uploaded / server_cpu:.0f} images/s a core), the 200 stations "
            f"{1e3 * client_cpu / uploaded:.1f} ms an upload, on the same 2 cores"
        )
        print(
            f"lost: {uploaded - images} (acknowledged, not stored); duplicated: "
            f"{images - distinct} stored twice, {twice} analysed twice"
        )
    decoded = [np.asarray(s) for s in shots]
    put = reference_put(bodies, min(total, 1000), options.stations)
    print(f"reference: a bare PUT to disk (no tus, no checks, no database) {put:.0f} uploads/s")
    print(f"reference: the tracker alone {reference_tracker(decoded):.0f} images/s")


if __name__ == "__main__":
    main()
