"""``kill -9`` of ``rtcorr server serve`` during uploads and during analysis.

After a restart and a retry of every upload, each image is stored once and analysed once:
one row in ``images`` and one in ``results`` per image, every job done, nothing left in
``uploads/`` but what is still in progress.
"""

from __future__ import annotations

import datetime
import hashlib
import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.app.monitor.scene import SiteScene

RTCORR = str(Path(sys.executable).with_name("rtcorr"))
START = datetime.datetime(2026, 5, 1, tzinfo=datetime.UTC)

#: A site slow enough to analyse (a grid of 60 points) that a kill finds it at work.
GRID = "\n".join(
    f'[[points]]\nname = "g{k}"\nx = {60 + 52 * (k % 10)}\ny = {60 + 60 * (k // 10)}\n'
    for k in range(60)
)
SITE = f'subset = 48\nupsample = 100\nreference_point = "g0"\n{GRID}'


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def cli(*args: str) -> str:
    done = subprocess.run([RTCORR, "server", *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout


class Serve:
    """``rtcorr server serve`` in a process of its own."""

    def __init__(self, data: Path) -> None:
        self.data = data
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen[str] | None = None

    def start(self) -> None:
        self.log = self.data.parent / "serve.log"
        with open(self.log, "a") as log:
            self.process = subprocess.Popen(
                [RTCORR, "server", "serve", "--data", str(self.data), "--port", str(self.port)],
                stdout=log,
                stderr=subprocess.STDOUT,
                text=True,
            )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                if self.process.poll() is not None:
                    raise RuntimeError(self.log.read_text()) from None
                time.sleep(0.05)
        raise RuntimeError("rtcorr server serve did not start")

    def kill(self) -> None:
        assert self.process is not None
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()


def png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG", compress_level=0)
    return buffer.getvalue()


def uploader(
    url: str, token: str, body: bytes, index: int, *, chunk: int, at_url: str | None = None
) -> Any:
    from tusclient import client

    tus = client.TusClient(f"{url}/api/v1/uploads/", headers={"Authorization": f"Bearer {token}"})
    return tus.uploader(
        file_stream=io.BytesIO(body),
        url=at_url,
        chunk_size=chunk,
        metadata={
            "kind": "image",
            "sha256": hashlib.sha256(body).hexdigest(),
            "captured_at": (START + datetime.timedelta(hours=index)).isoformat(),
            "filename": f"img_{index:03d}.png",
        },
        upload_checksum=True,
    )


def counts(data: Path) -> dict[str, Any]:
    import sqlalchemy as sa

    from rtcorr.app.monitor.server.database import Database

    with Database(data) as db, db.begin() as connection:

        def count(table: str) -> int:
            return int(connection.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar_one())

        states = dict(
            connection.execute(sa.text("SELECT state, count(*) FROM jobs GROUP BY state")).all()
        )
        per_image = connection.execute(
            sa.text("SELECT image_id, count(*) FROM results GROUP BY image_id HAVING count(*) > 1")
        ).all()
        return {
            "images": count("images"),
            "results": count("results"),
            "distinct_sha": int(
                connection.execute(
                    sa.text("SELECT count(DISTINCT sha256) FROM images")
                ).scalar_one()
            ),
            "jobs": states,
            "twice": per_image,
        }


@pytest.mark.slow
def test_kill_9_during_uploads_and_analysis_loses_and_doubles_nothing(tmp_path: Path) -> None:
    data = tmp_path / "data"
    site = tmp_path / "site.toml"
    site.write_text(SITE)
    cli("add-site", "slope", "--config", str(site), "--data", str(data))
    token = cli("add-station", "cam", "--site", "slope", "--data", str(data)).splitlines()[-1]
    scene = SiteScene(light=False)
    bodies = [png(scene.image(k).pixels) for k in range(24)]
    serve = Serve(data)
    serve.start()
    try:
        # During uploads: small chunks, so that the kill falls in the middle of a PATCH.
        interrupted: dict[int, str] = {}
        done: list[int] = []

        def upload_all() -> None:
            for k, body in enumerate(bodies[:12]):
                up = uploader(serve.url, token, body, k, chunk=32 * 1024)
                try:
                    up.upload()
                    done.append(k)
                except Exception:
                    if up.url:
                        interrupted[k] = up.url
                    return

        thread = threading.Thread(target=upload_all)
        thread.start()
        while len(done) < 4:
            time.sleep(0.01)
        time.sleep(0.05)
        serve.kill()
        thread.join(timeout=30)
        assert len(done) < 12, "the kill came after every upload"

        serve.start()
        # The interrupted upload resumes where the server says it is, the others are retried
        # from the start: a station that is unsure sends again.
        for k, url in interrupted.items():
            uploader(serve.url, token, bodies[k], k, chunk=32 * 1024, at_url=url).upload()
        for k, body in enumerate(bodies[:12]):
            uploader(serve.url, token, body, k, chunk=1 << 20).upload()

        # During analysis: 12 more images, killed as soon as the first of them is analysed,
        # the worker at the others and the station still uploading.
        analysed = counts(data)["results"]

        def upload_more() -> None:
            for k in range(12, 24):
                try:
                    uploader(serve.url, token, bodies[k], k, chunk=1 << 20).upload()
                except Exception:
                    return  # the kill: sent again after the restart

        more = threading.Thread(target=upload_more)
        more.start()
        deadline = time.monotonic() + 60
        while counts(data)["results"] <= analysed and time.monotonic() < deadline:
            time.sleep(0.005)
        serve.kill()
        more.join(timeout=30)
        middle = counts(data)
        assert analysed < middle["results"] < 24, "the kill did not fall during the analysis"

        serve.start()
        for k, body in enumerate(bodies):
            uploader(serve.url, token, body, k, chunk=1 << 20).upload()
        deadline = time.monotonic() + 120
        while counts(data)["results"] < 24 and time.monotonic() < deadline:
            time.sleep(0.2)
        after = counts(data)
    finally:
        serve.stop()
    assert after["images"] == after["distinct_sha"] == 24
    assert after["results"] == 24
    assert after["twice"] == []
    assert after["jobs"] == {"done": 24}
    stored = [p for p in (data / "images").rglob("*") if p.is_file()]
    assert len(stored) == 24
    assert {p.name.split(".")[0] for p in stored} == {hashlib.sha256(b).hexdigest() for b in bodies}
