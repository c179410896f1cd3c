"""``rtcorr server add-site|add-station|add-viewer|export`` as a user runs them."""

from __future__ import annotations

import csv
import datetime
import hashlib
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rtcorr.app.monitor.scene import SITE_CONFIG, SiteScene

pytest.importorskip("alembic", reason="the monitoring server needs the 'server' extra")

RTCORR = str(Path(sys.executable).with_name("rtcorr"))


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run([RTCORR, "server", *args], capture_output=True, text=True, timeout=60)
    if check:
        assert done.returncode == 0, done.stderr
    return done


def png(pixels: np.ndarray, path: Path) -> Path:
    from PIL import Image

    Image.fromarray(pixels).save(path)
    return path


@pytest.fixture
def site(tmp_path: Path) -> Path:
    config = tmp_path / "site.toml"
    config.write_text(SITE_CONFIG)
    return config


def test_tokens_are_printed_once_and_only_their_hash_is_kept(tmp_path: Path, site: Path) -> None:
    data = tmp_path / "data"
    assert "added" in run("add-site", "slope", "--config", str(site), "--data", str(data)).stdout
    station = run("add-station", "cam1", "--site", "slope", "--data", str(data)).stdout
    viewer = run("add-viewer", "engineer", "--data", str(data)).stdout
    tokens = [station.splitlines()[-1], viewer.splitlines()[-1]]
    assert all(len(token) >= 40 for token in tokens)
    database = (data / "server.sqlite3").read_bytes()
    for token in tokens:
        assert token.encode() not in database
        assert hashlib.sha256(token.encode()).hexdigest().encode() in database
    again = run("add-station", "cam1", "--site", "slope", "--data", str(data), check=False)
    assert again.returncode == 2
    assert "already called 'cam1'" in again.stderr
    unknown = run("add-station", "cam2", "--site", "ridge", "--data", str(data), check=False)
    assert unknown.returncode == 2
    assert "no site is called 'ridge'" in unknown.stderr


def test_a_site_config_is_checked_before_anything_is_stored(tmp_path: Path, site: Path) -> None:
    data = tmp_path / "data"
    large = tmp_path / "large.toml"
    large.write_text('mode = "large"\n' + SITE_CONFIG)
    refused = run("add-site", "slope", "--config", str(large), "--data", str(data), check=False)
    assert refused.returncode == 2
    assert "small" in refused.stderr
    alert = tmp_path / "alert.toml"
    alert.write_text(SITE_CONFIG + '\n[[alerts]]\nname = "x"\nquantity = "p9_v"\nabove = 1\n')
    refused = run("add-site", "slope", "--config", str(alert), "--data", str(data), check=False)
    assert refused.returncode == 2
    assert "p9_v" in refused.stderr
    bad = run(
        "add-site",
        "slope",
        "--config",
        str(site),
        "--data",
        str(data),
        "--db",
        "mysql://x@y/z",
        check=False,
    )
    assert bad.returncode == 2
    assert "not supported" in bad.stderr


def test_a_reference_given_and_the_export_as_csv_and_hdf5(monitor_on, site: Path) -> None:
    # The server of the fixture, its site `bridge` given a reference from a file; then an
    # image uploaded by its station: the series holds both, the reference's row at zero.
    monitor = monitor_on()
    data = monitor.context.data
    scene = SiteScene(light=False)
    reference = png(scene.image(0).pixels, data.parent / "reference.png")
    config = data.parent / "bridge.toml"
    config.write_text(SITE_CONFIG)
    changed = run(
        "add-site",
        "bridge",
        "--config",
        str(config),
        "--data",
        str(data),
        "--reference",
        str(reference),
        "--reference-captured-at",
        "2026-03-01T00:00:00Z",
    )
    assert "config version" in changed.stdout
    from tusclient import client

    body = io.BytesIO()
    from PIL import Image

    Image.fromarray(scene.image(12).pixels).save(body, format="PNG")
    tus = client.TusClient(
        f"{monitor.url}/api/v1/uploads/",
        headers={"Authorization": f"Bearer {monitor.station_token}"},
    )
    tus.uploader(
        file_stream=io.BytesIO(body.getvalue()),
        metadata={
            "kind": "image",
            "sha256": hashlib.sha256(body.getvalue()).hexdigest(),
            "captured_at": "2026-03-01T12:00:00Z",
            "filename": "noon.png",
        },
    ).upload()
    out = data.parent / "series.csv"
    run("export", "bridge", "--data", str(data), "--wait", "60", "--out", str(out))
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [row["captured_at"] for row in rows] == ["2026-03-01T00:00:00Z", "2026-03-01T12:00:00Z"]
    assert rows[0]["station"] == ""
    assert float(rows[0]["p1_v"]) == 0.0
    assert float(rows[1]["p1_v"]) == pytest.approx(0.4, abs=0.01)  # 0.8 px a day, half a day
    assert float(rows[1]["time_s"]) == 12 * 3600
    h5py = pytest.importorskip("h5py")
    table = data.parent / "series.h5"
    run("export", "bridge", "--data", str(data), "--out", str(table))
    with h5py.File(table) as f:
        group = f["bridge"]
        assert list(group.attrs["columns"])[:3] == ["captured_at", "image_sha256", "station"]
        np.testing.assert_allclose(group["p1_v"][:], [float(r["p1_v"]) for r in rows])
    on_stdout = run("export", "bridge", "--data", str(data)).stdout
    assert on_stdout.splitlines()[0].startswith("captured_at,image_sha256,station,frame,time_s")


def test_export_waits_for_the_analysis_and_says_when_it_gives_up(
    tmp_path: Path, site: Path
) -> None:
    from rtcorr.app.monitor.server.admin import store_reference
    from rtcorr.app.monitor.server.context import ServerContext

    data = tmp_path / "data"
    run("add-site", "slope", "--config", str(site), "--data", str(data))
    context = ServerContext.open(data)
    image = png(SiteScene(light=False).image(0).pixels, tmp_path / "first.png")
    store_reference(context, "slope", image, datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC))
    context.db.close()
    run("add-site", "slope", "--config", str(site), "--data", str(data), "--reference", str(image))
    # No server runs on this data: nothing analyses the image.
    waited = run("export", "slope", "--data", str(data), "--wait", "0.5", check=False)
    assert waited.returncode == 3
    assert "still not analysed" in waited.stderr
    assert "rtcorr server serve" in waited.stderr
