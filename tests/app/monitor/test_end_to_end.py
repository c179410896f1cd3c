"""End to end: a station's real tus uploads → analysis → ``rtcorr server export``.

48 hourly images of the simulated site (`rtcorr.app.monitor.scene`: creep, an opening
crack, the light of day and night, camera shake) and a log beside each are uploaded with
tuspy in shuffled order (the first image first: it is the site's reference). The series
exported must be in capture order and match the truth within 0.01 px RMS; the same
against a real PostgreSQL server.
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import io
import json
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.app.monitor.scene import SiteScene

START = datetime.datetime(2026, 3, 1, 0, 0, tzinfo=datetime.UTC)
IMAGES = 48


def png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def tus_upload(
    url: str, token: str, body: bytes, kind: str, captured_at: datetime.datetime, filename: str
) -> str:
    """Upload `body` with tuspy, as a station does; return the upload's URL."""
    from tusclient import client

    tus = client.TusClient(f"{url}/api/v1/uploads/", headers={"Authorization": f"Bearer {token}"})
    uploader = tus.uploader(
        file_stream=io.BytesIO(body),
        chunk_size=256 * 1024,
        metadata={
            "kind": kind,
            "sha256": hashlib.sha256(body).hexdigest(),
            "captured_at": captured_at.isoformat().replace("+00:00", "Z"),
            "filename": filename,
        },
        upload_checksum=True,
    )
    uploader.upload()
    return str(uploader.url)


def station_files(scene: SiteScene, count: int = IMAGES) -> list[dict[str, Any]]:
    """The station's files: an image and a log each hour, with the truth of each image."""
    files = []
    for index in range(count):
        shot = scene.image(index)
        at = START + datetime.timedelta(hours=index)
        files.append(
            {
                "index": index,
                "at": at,
                "image": png(shot.pixels),
                "log": json.dumps(
                    {
                        "battery_v": 12.6 - 0.01 * index,
                        "cpu_temperature_c": 20.0 + 5 * np.sin(index / 4),
                        "free_disk_mb": 9000 - index,
                        "clock_synced": True,
                        "errors": [],
                    }
                ).encode(),
                "truth": shot.truth,
            }
        )
    return files


def upload_shuffled(monitor: Any, files: list[dict[str, Any]], seed: int = 3) -> None:
    order = [files[0], *random.Random(seed).sample(files[1:], len(files) - 1)]
    for item in order:
        name = f"img_{item['index']:03d}"
        tus_upload(
            monitor.url, monitor.station_token, item["image"], "image", item["at"], f"{name}.png"
        )
        tus_upload(
            monitor.url, monitor.station_token, item["log"], "log", item["at"], f"{name}.json"
        )


def export(data: Path, *extra: str) -> list[dict[str, str]]:
    out = data / "series.csv"
    done = subprocess.run(
        [
            str(Path(sys.executable).with_name("rtcorr")),
            "server",
            "export",
            "bridge",
            "--data",
            str(data),
            "--wait",
            "120",
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr
    with open(out, newline="") as f:
        return list(csv.DictReader(f))


def check_series(rows: list[dict[str, str]], files: list[dict[str, Any]]) -> dict[str, float]:
    assert len(rows) == len(files)
    captured = [row["captured_at"] for row in rows]
    assert captured == [f["at"].isoformat().replace("+00:00", "Z") for f in files]
    assert [row["image_sha256"] for row in rows] == [
        hashlib.sha256(f["image"]).hexdigest() for f in files
    ]
    assert {row["analysis"] for row in rows} == {"done"}
    errors: dict[str, list[float]] = {}
    for row, item in zip(rows, files, strict=True):
        for point in ("p1", "p2"):
            u, v = item["truth"][point]
            errors.setdefault(f"{point}_u", []).append(float(row[f"{point}_u"]) - u)
            errors.setdefault(f"{point}_v", []).append(float(row[f"{point}_v"]) - v)
        opening = item["truth"]["p2"][0] - item["truth"]["p1"][0]
        errors.setdefault("crack_dx", []).append(float(row["crack_dx"]) - opening)
        assert float(row["battery_v"]) == pytest.approx(12.6 - 0.01 * item["index"])
        assert float(row["clock_synced"]) == 1.0
    rms = {name: float(np.sqrt(np.mean(np.square(e)))) for name, e in errors.items()}
    # The figures docs/monitoring.md and the note quote: `pytest -rP` shows them.
    print("RMS against the truth, px:", {name: round(value, 4) for name, value in rms.items()})
    assert max(rms.values()) <= 0.01, rms
    # The creep is there, and large against the error: 1.6 px over the two days.
    assert float(rows[-1]["p1_v"]) == pytest.approx(0.8 * 47 / 24, abs=0.02)
    return rms


@pytest.fixture(scope="module")
def files() -> list[dict[str, Any]]:
    return station_files(SiteScene())


def test_shuffled_uploads_give_the_series_in_capture_order(monitor: Any, files: list) -> None:
    upload_shuffled(monitor, files)
    rows = export(monitor.context.data)
    check_series(rows, files)
    # A retry of everything (a station that lost its acknowledgements) stores nothing twice.
    tus_upload(
        monitor.url, monitor.station_token, files[5]["image"], "image", files[5]["at"], "again.png"
    )
    assert len(export(monitor.context.data)) == len(files)


def test_the_same_against_postgresql(monitor_on: Any, postgres_uri: str, files: list) -> None:
    monitor = monitor_on(postgres_uri)
    upload_shuffled(monitor, files, seed=11)
    rows = export(monitor.context.data, "--db", postgres_uri)
    check_series(rows, files)
