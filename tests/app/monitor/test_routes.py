"""The read API against a real server: tokens, every route's answer, 404s, the schema.

The data is put in the database and the store directly (`seed`): images of a speckle
pattern, their results, station logs, an alert raised by the alert rules themselves
(`~rtcorr.app.monitor.server.alerts.evaluate_site`) and its deliveries. `seed` is also
the dashboard's test data (test_dashboard.py loads it from this file).
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtcorr.app.monitor.scene import SITE_CONFIG

httpx = pytest.importorskip("httpx")
h5py = pytest.importorskip("h5py", reason="the monitoring server needs the 'server' extra")
pytest.importorskip("PIL", reason="the monitoring server needs the 'server' extra")

#: The site ``bridge`` as seeded (its second config: the fixture's is the first): a
#: stationary point, two points on the moving part, an extensometer between them.
SITE = SITE_CONFIG + "\n[monitoring]\nevery_hours = 1\n"
#: Two alert rules of ``bridge``, with no target: nothing is ever sent.
ALERTS = """
[[alerts]]
name = "battery low"
battery_below = 11.5

[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.01
"""
#: Images captured these many hours before now (one hour missing: 5 of 6 expected).
HOURS = (5.0, 4.0, 3.0, 1.0, 0.0)
WIDTH, HEIGHT = 640, 480


@dataclass
class Seeded:
    """What `seed` put in: the images' SHA-256 in capture order, another site's image."""

    shas: list[str]
    other_sha: str
    tiff_sha: str
    site_id: int


def speckle(seed: int = 0, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """A grey speckle pattern, 8 bits: blurred noise."""
    from scipy import ndimage

    noise = np.random.default_rng(seed).normal(size=(height, width))
    blurred = ndimage.gaussian_filter(noise, 2.0)
    blurred = (blurred - blurred.min()) / np.ptp(blurred)
    return (40 + 180 * blurred).astype(np.uint8)


def _store(context: Any, folder: Path, pixels: np.ndarray, suffix: str) -> str:
    from PIL import Image

    path = folder / f"upload{suffix}"
    Image.fromarray(pixels).save(path)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    context.store.put(path, sha, suffix)
    return sha


def seed(context: Any, folder: Path) -> Seeded:
    """Fill the site ``bridge`` (and a site ``tunnel``) with images, results, logs, alerts."""
    from sqlalchemy import insert, select

    from rtcorr.app.monitor.server import alerts
    from rtcorr.app.monitor.server.admin import add_station, put_site
    from rtcorr.app.monitor.server.schema import (
        alert_events,
        deliveries,
        images,
        jobs,
        logs,
        now,
        results,
        sites,
        stations,
    )
    from rtcorr.app.monitor.server.sites import parse_site_config

    folder.mkdir(parents=True, exist_ok=True)
    site_id = put_site(context, "bridge", parse_site_config(SITE + ALERTS)).site_id
    put_site(context, "tunnel", parse_site_config(SITE))
    add_station(context, "cam2", "tunnel")
    start = now()
    shas = []
    with context.db.begin() as connection:
        version = connection.execute(
            select(sites.c.version).where(sites.c.id == site_id)
        ).scalar_one()
        station = connection.execute(
            select(stations.c.id).where(stations.c.name == "cam1")
        ).scalar_one()
        for k, hours in enumerate(HOURS):
            captured = start - datetime.timedelta(hours=hours, seconds=30)
            sha = _store(context, folder, np.roll(speckle(), k, axis=1), ".png")
            shas.append(sha)
            image_id = connection.execute(
                insert(images).values(
                    site_id=site_id,
                    station_id=station,
                    sha256=sha,
                    captured_at=captured,
                    received_at=captured + datetime.timedelta(seconds=20),
                    filename=f"img{k}.png",
                    width=WIDTH,
                    height=HEIGHT,
                )
            ).inserted_primary_key[0]
            if k < len(HOURS) - 1:
                row: dict[str, Any] = {"frame": image_id, "time_s": 3600.0 * (HOURS[0] - hours)}
                for name, drift in (("fixed", 0.0), ("p1", 0.1), ("p2", 0.3)):
                    row[f"{name}_u"] = drift * k
                    row[f"{name}_v"] = -drift * k / 2
                    row[f"{name}_quality"] = 0.99
                row.update(crack_dx=0.2 * k, crack_dy=0.0, crack_extension=0.2 * k)
                row["crack_strain"] = 0.001 * k
                # One point lost in one image: NaN, stored as null.
                if k == 2:
                    row["p2_u"] = None
                connection.execute(
                    insert(jobs).values(
                        image_id=image_id, version=version, state="done", attempts=1
                    )
                )
                connection.execute(
                    insert(results).values(
                        image_id=image_id, version=version, row=row, analysed_at=captured
                    )
                )
            else:
                # Claimed by a worker that is busy with it: pending, and left alone by the
                # server's own worker (it claims only pending jobs).
                connection.execute(
                    insert(jobs).values(
                        image_id=image_id,
                        version=version,
                        state="running",
                        attempts=1,
                        worker="elsewhere",
                        claimed_at=start,
                    )
                )
            connection.execute(
                insert(logs).values(
                    site_id=site_id,
                    station_id=station,
                    sha256=hashlib.sha256(f"log{k}".encode()).hexdigest(),
                    captured_at=captured,
                    received_at=captured + datetime.timedelta(seconds=10),
                    document={
                        "battery_v": 12.4 - 0.3 * k,
                        "cpu_temperature_c": 40.0 + k,
                        "clock_synced": True,
                        "errors": [],
                    },
                )
            )
        # A 16-bit TIFF: served as it is, or as an 8-bit PNG preview.
        tiff_sha = _store(context, folder, (speckle(7).astype(np.uint16) * 200), ".tif")
        connection.execute(
            insert(images).values(
                site_id=site_id,
                station_id=station,
                sha256=tiff_sha,
                captured_at=start - datetime.timedelta(hours=6),
                received_at=start,
                filename="old.tif",
                width=WIDTH,
                height=HEIGHT,
            )
        )
        tunnel = connection.execute(select(sites.c.id).where(sites.c.name == "tunnel")).scalar()
        cam2 = connection.execute(select(stations.c.id).where(stations.c.name == "cam2")).scalar()
        other_sha = _store(context, folder, speckle(3), ".png")
        connection.execute(
            insert(images).values(
                site_id=tunnel,
                station_id=cam2,
                sha256=other_sha,
                captured_at=start,
                received_at=start,
                filename="t.png",
                width=WIDTH,
                height=HEIGHT,
            )
        )
    # The last log says 11.2 V: the rule itself raises the alert.
    (event,) = alerts.evaluate_site(context, site_id)
    with context.db.begin() as connection:
        later = start + datetime.timedelta(days=1)
        for state, target, error in (
            ("delivered", "https://hooks.example/secret/path", None),
            ("failed", "http://127.0.0.1:9/hook", "ConnectError: refused"),
            ("pending", "apprise:mailto://user:password@mail.example", None),
        ):
            connection.execute(
                insert(deliveries).values(
                    event_id=event,
                    target=target,
                    state=state,
                    attempts=1,
                    next_try_at=later,  # not due: the alert service leaves it be
                    delivered_at=start if state == "delivered" else None,
                    last_error=error,
                )
            )
        assert connection.execute(select(alert_events.c.id)).all()
    return Seeded(shas, other_sha, tiff_sha, site_id)


@pytest.fixture
def seeded(monitor: Any, tmp_path: Path) -> Seeded:
    return seed(monitor.context, tmp_path / "uploads")


@pytest.fixture
def api(monitor: Any) -> Any:
    with httpx.Client(base_url=monitor.url, headers=monitor.viewer_headers()) as client:
        yield client


def _routes(seeded: Seeded) -> list[str]:
    sha = seeded.shas[0]
    return [
        "/api/v1/sites",
        "/api/v1/sites/bridge",
        "/api/v1/sites/bridge/series",
        "/api/v1/sites/bridge/series.csv",
        "/api/v1/sites/bridge/series.h5",
        "/api/v1/sites/bridge/images/latest",
        f"/api/v1/sites/bridge/images/{sha}",
        "/api/v1/sites/bridge/logs",
        "/api/v1/sites/bridge/alerts",
        "/api/v1/deliveries",
        "/api/v1/openapi.json",
    ]


def test_only_the_page_is_readable_without_a_viewers_token(monitor: Any, seeded: Seeded) -> None:
    station = {"Authorization": f"Bearer {monitor.station_token}"}
    with httpx.Client(base_url=monitor.url) as client:
        for path in [*_routes(seeded), "/api/v1/sites/nowhere", "/api/v1/sites/bridge/images/x"]:
            for headers in ({}, station, {"Authorization": "Bearer " + "x" * 40}):
                answer = client.get(path, headers=headers)
                assert answer.status_code == 401, (path, headers, answer.text)
                assert answer.headers["www-authenticate"] == "Bearer"
                assert "token" in answer.json()["detail"]
        # And no schema nor docs page anywhere else.
        for path in ("/openapi.json", "/docs", "/redoc", "/api/v1/docs"):
            assert client.get(path).status_code == 404, path
        for path in _routes(seeded):
            assert client.get(path, headers=monitor.viewer_headers()).status_code == 200, path

    with httpx.Client(base_url=monitor.url) as client:
        page = client.get("/")
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert "script-src 'self'" in page.headers["content-security-policy"]
        assert "<script>" not in page.text  # no inline script: the CSP would refuse it
        for asset, kind in (
            ("/static/dashboard.js", "text/javascript"),
            ("/static/dashboard.css", "text/css"),
            ("/static/plotly.min.js", "text/javascript"),
        ):
            answer = client.get(asset)
            assert answer.status_code == 200, asset
            assert answer.headers["content-type"].startswith(kind), asset
        for other in ("/static/dashboard.html", "/static/..%2Froutes.py", "/static/nothing.js"):
            assert client.get(other).status_code == 404, other


def test_the_sites_their_state_and_an_unknown_site(api: Any, seeded: Seeded) -> None:
    listed = api.get("/api/v1/sites").json()
    assert [site["name"] for site in listed] == ["bridge", "tunnel"]
    bridge = listed[0]
    assert bridge["stations"] == ["cam1"]
    assert bridge["version"] == 2
    assert bridge["last_image"]["sha256"] == seeded.shas[-1]
    assert bridge["last_image"]["station"] == "cam1"
    assert (
        bridge["last_image"]["captured_at"].endswith("Z")
        or "+00:00" in (bridge["last_image"]["captured_at"])
    )
    assert bridge["battery_v"] == pytest.approx(12.4 - 0.3 * 4)
    assert bridge["cpu_temperature_c"] == pytest.approx(44.0)
    assert bridge["last_log"]["values"]["clock_synced"] is True
    # 6 images (the TIFF 6 h ago among them) over 6 h + 30 s at one an hour: 7 expected.
    availability = bridge["availability"]
    assert (availability["received"], availability["expected"]) == (6, 7)
    assert availability["ratio"] == pytest.approx(6 / 7)
    assert availability["every_hours"] == 1.0
    assert bridge["images"] == {"received": 6, "analysed": 4, "pending": 1, "failed": 0}
    assert bridge["reanalysing"] is True
    assert [a["alert"] for a in bridge["active_alerts"]] == ["battery low"]
    assert bridge["active_alerts"][0]["value"] == pytest.approx(11.2)
    tunnel = listed[1]
    assert tunnel["stations"] == ["cam2"]
    assert tunnel["last_log"] is None
    assert tunnel["battery_v"] is None
    assert tunnel["active_alerts"] == []
    assert tunnel["reanalysing"] is False

    detail = api.get("/api/v1/sites/bridge").json()
    assert {k: detail[k] for k in bridge} == bridge
    assert [(p["name"], p["x"], p["y"]) for p in detail["points"]] == [
        ("fixed", 80, 80),
        ("p1", 320, 200),
        ("p2", 480, 360),
    ]
    assert detail["extensometers"] == [{"name": "crack", "a": "p1", "b": "p2"}]
    assert detail["reference_point"] == "fixed"
    assert detail["subset"] == 64
    assert detail["unit"] == "px"
    assert "battery_below = 11.5" in detail["config"]
    assert detail["config_error"] is None

    for path in _routes(seeded)[1:-2]:
        answer = api.get(path.replace("/bridge", "/nowhere"))
        assert answer.status_code == 404, path
        assert answer.headers["content-type"] == "application/json"
        assert answer.json() == {"detail": "no site is called 'nowhere'"}
    assert api.get("/api/v1/deliveries", params={"site": "nowhere"}).status_code == 404


def test_the_series_and_the_images(api: Any, monitor: Any, seeded: Seeded, tmp_path: Path) -> None:
    series = api.get("/api/v1/sites/bridge/series").json()
    columns = series["columns"]
    assert columns[:3] == ["captured_at", "image_sha256", "station"]
    assert {"p1_u", "p1_v", "p2_quality", "crack_strain"} <= set(series["measured"])
    assert series["health"][:2] == ["battery_v", "cpu_temperature_c"]
    rows = [dict(zip(columns, row, strict=True)) for row in series["rows"]]
    assert [r["image_sha256"] for r in rows] == [seeded.tiff_sha, *seeded.shas]
    assert rows[-2]["crack_strain"] == pytest.approx(0.003)
    assert rows[3]["p2_u"] is None  # NaN as null
    assert rows[-1]["p1_u"] is None  # not analysed yet
    assert rows[-1]["analysis"] == "pending"
    assert rows[1]["battery_v"] == pytest.approx(12.4)
    assert all(r["captured_at"].endswith("Z") for r in rows)

    since = rows[2]["captured_at"]
    until = rows[4]["captured_at"]
    part = api.get("/api/v1/sites/bridge/series", params={"since": since, "until": until})
    assert [row[1] for row in part.json()["rows"]] == [r["image_sha256"] for r in rows[2:5]]
    assert api.get("/api/v1/sites/bridge/series", params={"since": "yesterday"}).status_code == 422

    answer = api.get("/api/v1/sites/bridge/series.csv")
    assert answer.headers["content-type"].startswith("text/csv")
    assert answer.headers["content-disposition"] == 'attachment; filename="bridge-series.csv"'
    table = list(csv.reader(io.StringIO(answer.text)))
    assert table[0] == columns
    assert len(table) == 1 + len(rows)
    assert float(table[-2][columns.index("crack_strain")]) == pytest.approx(0.003)
    part_csv = api.get("/api/v1/sites/bridge/series.csv", params={"since": since})
    assert len(list(csv.reader(io.StringIO(part_csv.text)))) == 1 + len(rows) - 2

    answer = api.get("/api/v1/sites/bridge/series.h5")
    assert answer.headers["content-type"] == "application/x-hdf5"
    assert answer.headers["content-disposition"] == 'attachment; filename="bridge-series.h5"'
    path = tmp_path / "series.h5"
    path.write_bytes(answer.content)
    with h5py.File(path, "r") as file:
        strain = file["bridge"]["crack_strain"][()]
    assert strain.shape == (len(rows),)
    assert strain[-2] == pytest.approx(0.003)
    assert math.isnan(strain[-1])

    from PIL import Image

    latest = api.get("/api/v1/sites/bridge/images/latest")
    assert latest.headers["content-type"] == "image/png"
    assert latest.headers["x-image-sha256"] == seeded.shas[-1]
    assert hashlib.sha256(latest.content).hexdigest() == seeded.shas[-1]
    first = api.get(f"/api/v1/sites/bridge/images/{seeded.shas[0]}")
    assert hashlib.sha256(first.content).hexdigest() == seeded.shas[0]
    assert "immutable" in first.headers["cache-control"]
    # A PNG is shown as it is; a 16-bit TIFF as it is, or as an 8-bit PNG to show.
    same = api.get(f"/api/v1/sites/bridge/images/{seeded.shas[0]}", params={"preview": True})
    assert same.content == first.content
    tiff = api.get(f"/api/v1/sites/bridge/images/{seeded.tiff_sha}")
    assert tiff.headers["content-type"] == "image/tiff"
    assert hashlib.sha256(tiff.content).hexdigest() == seeded.tiff_sha
    preview = api.get(f"/api/v1/sites/bridge/images/{seeded.tiff_sha}?preview=true")
    assert preview.headers["content-type"] == "image/png"
    shown = Image.open(io.BytesIO(preview.content))
    assert (shown.mode, shown.size) == ("L", (WIDTH, HEIGHT))
    assert np.ptp(np.asarray(shown)) == 255  # stretched over its own range

    # Another site's image is not this site's, though it is in the store.
    other = api.get(f"/api/v1/sites/bridge/images/{seeded.other_sha}")
    assert other.status_code == 404
    assert seeded.other_sha in other.json()["detail"]
    assert api.get(f"/api/v1/sites/tunnel/images/{seeded.other_sha}").status_code == 200
    assert api.get(f"/api/v1/sites/tunnel/images/{seeded.shas[0]}").status_code == 404
    for bad in ("abc", seeded.shas[0].upper(), seeded.shas[0] + "0", "..%2F..%2Fserver.sqlite3"):
        assert api.get(f"/api/v1/sites/bridge/images/{bad}").status_code in (404, 422), bad
    assert api.get(f"/api/v1/sites/bridge/images/{seeded.shas[0][:-1]}g").status_code == 422
    # A site without images.
    from rtcorr.app.monitor.server.admin import put_site
    from rtcorr.app.monitor.server.sites import parse_site_config

    put_site(monitor.context, "empty", parse_site_config("[[points]]\nname = 'a'\nx = 9\ny = 9\n"))
    empty = api.get("/api/v1/sites/empty/images/latest")
    assert empty.status_code == 404
    assert "no image" in empty.json()["detail"]


def test_logs_alerts_deliveries_and_the_schema(api: Any, seeded: Seeded) -> None:
    logs = api.get("/api/v1/sites/bridge/logs", params={"limit": 2}).json()
    assert len(logs) == 2
    assert logs[0]["captured_at"] > logs[1]["captured_at"]  # newest first
    assert logs[0]["values"]["battery_v"] == pytest.approx(11.2)
    assert logs[0]["document"]["errors"] == []
    assert logs[0]["station"] == "cam1"
    assert len(api.get("/api/v1/sites/bridge/logs").json()) == len(HOURS)
    for limit in (0, 1001, -1):
        assert api.get("/api/v1/sites/bridge/logs", params={"limit": limit}).status_code == 422
        assert api.get("/api/v1/deliveries", params={"limit": limit}).status_code == 422
        assert api.get("/api/v1/sites/bridge/alerts", params={"limit": limit}).status_code == 422
    assert api.get("/api/v1/sites/bridge/logs", params={"limit": 1000}).status_code == 200

    alerts = api.get("/api/v1/sites/bridge/alerts").json()
    assert [a["alert"] for a in alerts["active"]] == ["battery low"]
    assert [(e["alert"], e["state"]) for e in alerts["history"]] == [("battery low", "raised")]
    assert alerts["history"][0]["deliveries"] == {"pending": 1, "delivered": 1, "failed": 1}

    listed = api.get("/api/v1/deliveries").json()
    assert [d["state"] for d in listed] == ["failed", "pending", "delivered"]
    # Where, never a secret: the path of a webhook, the password of an Apprise URL.
    assert all("secret" not in d["target"] and "password" not in d["target"] for d in listed)
    assert listed[0]["last_error"] == "ConnectError: refused"
    assert [d["state"] for d in api.get("/api/v1/deliveries?limit=1").json()] == ["failed"]
    assert api.get("/api/v1/deliveries", params={"site": "tunnel"}).json() == []
    assert len(api.get("/api/v1/deliveries", params={"site": "bridge"}).json()) == 3

    schema = api.get("/api/v1/openapi.json").json()
    paths = schema["paths"]
    for path in (
        "/api/v1/sites",
        "/api/v1/sites/{site}",
        "/api/v1/sites/{site}/series",
        "/api/v1/sites/{site}/series.csv",
        "/api/v1/sites/{site}/series.h5",
        "/api/v1/sites/{site}/images/latest",
        "/api/v1/sites/{site}/images/{sha256}",
        "/api/v1/sites/{site}/logs",
        "/api/v1/sites/{site}/alerts",
        "/api/v1/deliveries",
    ):
        assert "get" in paths[path], path
        assert paths[path]["get"]["security"] == [{"viewer": []}], path
    assert schema["components"]["securitySchemes"]["viewer"]["scheme"] == "bearer"
    models = schema["components"]["schemas"]
    assert {"SiteState", "SiteDetail", "SeriesOut", "LogEntry", "Delivery"} <= set(models)
    sha = next(p for p in paths["/api/v1/sites/{site}/images/{sha256}"]["get"]["parameters"]
               if p["name"] == "sha256")  # fmt: skip
    assert sha["schema"]["pattern"] == "^[0-9a-f]{64}$"
    # The page and its assets are not part of the API.
    assert "/" not in paths
    assert not any(path.startswith("/static") for path in paths)


def test_another_sites_page_and_a_name_that_is_not_ours_are_refused(monitor: Any) -> None:
    # A page of another site the viewer has open sends the viewer's requests with its own
    # Origin; a DNS rebinding sends a Host of its own: both are refused before any route,
    # uploads included, whatever the token.
    with httpx.Client(base_url=monitor.url) as client:
        foreign = client.get(
            "/api/v1/sites", headers={**monitor.viewer_headers(), "Origin": "http://evil.test"}
        )
        assert foreign.status_code == 403
        upload = client.post(
            "/api/v1/uploads/",
            headers={
                **monitor.station_headers(),
                "Origin": "http://evil.test",
                "Upload-Length": "10",
            },
        )
        assert upload.status_code == 403
        rebound = client.get(
            "/api/v1/sites", headers={**monitor.viewer_headers(), "Host": "evil.test:8600"}
        )
        assert rebound.status_code == 400
        own = client.get("/api/v1/sites", headers=monitor.viewer_headers())
        assert own.status_code == 200
        assert "frame-ancestors 'none'" in own.headers["content-security-policy"]
