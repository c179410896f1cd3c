"""The alerts: judged on the latest data, sent once per change, retried, never blocking.

Each test runs a real database (SQLite in a temporary folder) and a real HTTP server on
loopback that records what it is sent.
"""

from __future__ import annotations

import datetime
import itertools
import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest

from rtcorr.app.monitor.scene import SITE_CONFIG

pytest.importorskip("sqlalchemy", reason="the monitoring server needs the 'server' extra")
pytest.importorskip("alembic", reason="the monitoring server needs the 'server' extra")
httpx = pytest.importorskip("httpx", reason="the monitoring server needs the 'server' extra")

from sqlalchemy import insert, select, update  # noqa: E402

from rtcorr.app.monitor.server import alerts  # noqa: E402
from rtcorr.app.monitor.server.admin import add_station, put_site  # noqa: E402
from rtcorr.app.monitor.server.context import ServerContext  # noqa: E402
from rtcorr.app.monitor.server.schema import (  # noqa: E402
    alert_events,
    alert_states,
    deliveries,
    images,
    logs,
    now,
    results,
    sites,
    stations,
)
from rtcorr.app.monitor.server.sites import parse_site_config  # noqa: E402

POINTS = SITE_CONFIG

T0 = datetime.datetime(2024, 5, 1, 0, 0, 0)
_sha = itertools.count()


# -- a webhook receiver ----------------------------------------------------------------


class Hook:
    """A local HTTP server recording the JSON bodies POSTed to it.

    `codes` are answered in turn (then 200); with `hang` set, each request waits for
    `release` (or 10 s) before its answer.
    """

    def __init__(self) -> None:
        self.bodies: list[dict[str, Any]] = []
        self.paths: list[str] = []
        self.codes: list[int] = []
        self.always: int = 200
        self.hang = False
        self.release = threading.Event()
        self.received = threading.Event()
        hook = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length", "0"))
                body = json.loads(self.rfile.read(length) or b"null")
                hook.paths.append(self.path)
                hook.bodies.append(body)
                hook.received.set()
                if hook.hang:
                    hook.release.wait(10)
                code = hook.codes.pop(0) if hook.codes else hook.always
                self.send_response(code)
                if 300 <= code < 400:
                    self.send_header("Location", "/elsewhere")
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.release.set()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)


@pytest.fixture
def hook() -> Iterator[Hook]:
    receiver = Hook()
    try:
        yield receiver
    finally:
        receiver.close()


@pytest.fixture
def context(tmp_path: Path) -> Iterator[ServerContext]:
    opened = ServerContext.open(tmp_path / "data")
    try:
        yield opened
    finally:
        opened.db.close()


# -- helpers ---------------------------------------------------------------------------


def make_site(context: ServerContext, alerts_toml: str) -> int:
    site_id = put_site(context, "bridge", parse_site_config(POINTS + alerts_toml)).site_id
    add_station(context, "cam1", "bridge")
    return site_id


def _station(context: ServerContext, site_id: int) -> int:
    with context.db.begin() as connection:
        return connection.execute(
            select(stations.c.id).where(stations.c.site_id == site_id)
        ).scalar_one()


def add_image(
    context: ServerContext,
    site_id: int,
    captured_at: datetime.datetime,
    row: dict[str, Any] | None = None,
    *,
    received_at: datetime.datetime | None = None,
) -> int:
    """Store an image and, with `row`, its result under the site's current version."""
    station = _station(context, site_id)
    with context.db.begin() as connection:
        image_id = connection.execute(
            insert(images).values(
                site_id=site_id,
                station_id=station,
                sha256=f"{next(_sha):064x}",
                captured_at=captured_at,
                received_at=received_at or now(),
                filename="x.jpg",
                width=640,
                height=480,
            )
        ).inserted_primary_key[0]
        if row is not None:
            version = connection.execute(
                select(sites.c.version).where(sites.c.id == site_id)
            ).scalar_one()
            connection.execute(
                insert(results).values(
                    image_id=image_id, version=version, row=row, analysed_at=now()
                )
            )
    return int(image_id)


def add_log(
    context: ServerContext, site_id: int, captured_at: datetime.datetime, **document: Any
) -> None:
    station = _station(context, site_id)
    with context.db.begin() as connection:
        connection.execute(
            insert(logs).values(
                site_id=site_id,
                station_id=station,
                sha256=f"{next(_sha):064x}",
                captured_at=captured_at,
                received_at=now(),
                document=document,
            )
        )


def feed(
    context: ServerContext,
    site_id: int,
    quantity: str,
    values: list[float | None],
    *,
    step_h: float = 1.0,
    start_h: float = 0.0,
) -> list[list[int]]:
    """Store one image per value (every `step_h` from T0 + `start_h`), judging after each.

    Returns the new events of each judgement.
    """
    created = []
    for k, value in enumerate(values):
        hours = start_h + k * step_h
        add_image(context, site_id, T0 + datetime.timedelta(hours=hours), {quantity: value})
        created.append(alerts.evaluate_site(context, site_id))
    return created


def events(context: ServerContext, site_id: int) -> list[Any]:
    with context.db.begin() as connection:
        return connection.execute(
            select(alert_events)
            .where(alert_events.c.site_id == site_id)
            .order_by(alert_events.c.id)
        ).all()


def state(context: ServerContext, site_id: int, name: str) -> Any:
    with context.db.begin() as connection:
        return connection.execute(
            select(alert_states).where(
                alert_states.c.site_id == site_id, alert_states.c.name == name
            )
        ).first()


def delivery_rows(context: ServerContext) -> list[Any]:
    with context.db.begin() as connection:
        return connection.execute(select(deliveries).order_by(deliveries.c.id)).all()


def later(seconds: float) -> datetime.datetime:
    return now() + datetime.timedelta(seconds=seconds)


# -- judging ---------------------------------------------------------------------------


def test_noise_around_the_threshold_is_one_raise_and_one_clear(
    context: ServerContext, hook: Hook
) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
webhook = "{hook.url}"
""",
    )
    # Noise around 0.002 after the crossing (each value would flip a bare threshold),
    # then back inside by more than 5 % (≤ 0.0019), then noise below the threshold.
    values = [0.0010, 0.0015, 0.0021, 0.00199, 0.00201, 0.00196, 0.00203, 0.00192, 0.0018]
    values += [0.00195, 0.00199, 0.0019]
    created = feed(context, site_id, "crack_strain", values)
    assert [len(new) for new in created] == [0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0, 0]
    # The first judgement, fine, set the state silently.
    assert [event.state for event in events(context, site_id)] == ["raised", "cleared"]
    assert alerts.deliver_due(context) == 2
    assert [body["state"] for body in hook.bodies] == ["raised", "cleared"]
    raised, cleared = hook.bodies
    assert raised["site"] == "bridge"
    assert raised["alert"] == "crack opening"
    assert raised["value"] == pytest.approx(0.0021)
    assert raised["captured_at"] == "2024-05-01T02:00:00Z"
    assert raised["event_id"] == created[2][0]
    assert "0.0021 > 0.002" in raised["message"]
    assert cleared["value"] == pytest.approx(0.0018)
    assert cleared["captured_at"] == "2024-05-01T08:00:00Z"
    assert {d.state for d in delivery_rows(context)} == {"delivered"}
    # Nothing more to send.
    assert alerts.deliver_due(context) == 0
    assert len(hook.bodies) == 2


def test_below_raises_and_clears_past_the_margin(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "settlement"
quantity = "p1_v"
below = -1.0
""",
    )
    created = feed(context, site_id, "p1_v", [-0.5, -1.2, -0.97, -1.01, -0.94])
    assert [len(new) for new in created] == [0, 1, 0, 0, 1]
    assert [event.state for event in events(context, site_id)] == ["raised", "cleared"]
    # No target: the history only.
    assert delivery_rows(context) == []


def test_rate_per_day(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "fast opening"
quantity = "crack_extension"
rate_per_day = 0.5
window_days = 1
webhook = "{hook.url}"
""",
    )
    # Every 6 h: a slow drift of 0.1 mm/day, then 1 mm in a day, then still.
    drift = [0.025 * k for k in range(9)]  # 0 .. 0.2 over 2 days
    created = feed(context, site_id, "crack_extension", drift, step_h=6)
    # Less than a day of data: nothing judged; then fine, silently.
    assert state(context, site_id, "fast opening").state == "cleared"
    assert not any(created)
    start = T0 + datetime.timedelta(hours=6 * 8)
    for k, value in enumerate([0.45, 0.7, 0.95, 1.2], start=1):
        add_image(
            context,
            site_id,
            start + datetime.timedelta(hours=6 * k),
            {"crack_extension": value},
        )
        alerts.evaluate_site(context, site_id)
    history = events(context, site_id)
    assert [event.state for event in history] == ["raised"]
    # 0.45 at 54 h: (0.45 - 0.125) over the day since 30 h, 0.325/day, fine; 0.7 at 60 h:
    # (0.7 - 0.15)/day, raised.
    assert history[0].value == pytest.approx(0.55)
    assert history[0].captured_at == T0 + datetime.timedelta(hours=60)
    rate_now = state(context, site_id, "fast opening").value
    assert rate_now == pytest.approx((1.2 - 0.2) / 1.0)
    # Still for more than a day: the rate falls to 0 and the alert clears.
    start = start + datetime.timedelta(hours=6 * 4)
    for k in range(1, 6):
        add_image(
            context, site_id, start + datetime.timedelta(hours=6 * k), {"crack_extension": 1.2}
        )
        alerts.evaluate_site(context, site_id)
    assert [event.state for event in events(context, site_id)] == ["raised", "cleared"]
    assert alerts.deliver_due(context) == 2
    assert [body["state"] for body in hook.bodies] == ["raised", "cleared"]
    assert hook.bodies[0]["value"] > 0.5


def test_rate_uses_the_value_at_or_before_the_window(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "fast"
quantity = "p1_u"
rate_per_day = 1.0
window_days = 2
""",
    )
    add_image(context, site_id, T0, {"p1_u": 0.0})
    add_image(context, site_id, T0 + datetime.timedelta(days=1), {"p1_u": 0.5})
    assert alerts.evaluate_site(context, site_id) == []
    assert state(context, site_id, "fast") is None  # less than a window: not judged
    add_image(context, site_id, T0 + datetime.timedelta(days=2), {"p1_u": 2.5})
    # 2.5 over the 2 days since T0: 1.25/day > 1.
    assert len(alerts.evaluate_site(context, site_id)) == 1
    assert state(context, site_id, "fast").value == pytest.approx(1.25)


def test_missing_for_hours(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "silent"
missing_for_hours = 6
webhook = "{hook.url}"
""",
    )
    # No image at all: counted from the site's creation.
    assert alerts.evaluate_site(context, site_id, at=later(3600)) == []
    assert state(context, site_id, "silent").state == "cleared"
    assert len(alerts.evaluate_site(context, site_id, at=later(7 * 3600))) == 1
    received = later(8 * 3600)
    add_image(context, site_id, T0, {"p1_u": 0.0}, received_at=received)
    assert len(alerts.evaluate_site(context, site_id, at=later(8 * 3600 + 60))) == 1
    assert alerts.evaluate_site(context, site_id, at=later(12 * 3600)) == []
    # Silent again for more than 6 h after that image.
    [event_id] = alerts.evaluate_site(context, site_id, at=later(15 * 3600))
    assert [event.state for event in events(context, site_id)] == ["raised", "cleared", "raised"]
    assert events(context, site_id)[-1].id == event_id
    assert events(context, site_id)[-1].value == pytest.approx(7.0, abs=0.1)
    assert alerts.deliver_due(context) == 3
    assert [body["state"] for body in hook.bodies] == ["raised", "cleared", "raised"]


def test_battery_below_from_the_latest_log(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "battery low"
battery_below = 11.5
""",
    )
    hour = datetime.timedelta(hours=1)
    changes = []
    for k, volts in enumerate([12.4, 11.3, 11.6, 11.45, 12.0, 12.2]):
        add_log(context, site_id, T0 + k * hour, battery_v=volts, cpu_temperature_c=30)
        changes.append(len(alerts.evaluate_site(context, site_id)))
    # Raised at 11.3; 11.6 and 12.0 are not back by 5 % (12.075); cleared at 12.2.
    assert changes == [0, 1, 0, 0, 0, 1]
    # A late log, older than the latest: nothing changes.
    add_log(context, site_id, T0 + 0.5 * hour, battery_v=10.0)
    assert alerts.evaluate_site(context, site_id) == []
    # A log without the number keeps the state.
    add_log(context, site_id, T0 + 9 * hour, battery_v=None)
    assert alerts.evaluate_site(context, site_id) == []
    assert state(context, site_id, "battery low").state == "cleared"
    add_log(context, site_id, T0 + 10 * hour, battery_v=11.0)
    assert len(alerts.evaluate_site(context, site_id)) == 1


def test_health_quantity_from_the_logs(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "hot"
quantity = "cpu_temperature_c"
above = 70
""",
    )
    add_log(context, site_id, T0, cpu_temperature_c=40.0)
    add_log(context, site_id, T0 + datetime.timedelta(hours=1), battery_v=12.0)
    assert alerts.evaluate_site(context, site_id) == []
    add_log(context, site_id, T0 + datetime.timedelta(hours=2), cpu_temperature_c=75.0)
    assert len(alerts.evaluate_site(context, site_id)) == 1


def test_nan_neither_raises_nor_clears(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
""",
    )
    # A lost value first: not judged at all.
    assert feed(context, site_id, "crack_strain", [None]) == [[]]
    assert state(context, site_id, "crack opening") is None
    values = [0.001, None, 0.003, None, None]
    created = feed(context, site_id, "crack_strain", values, start_h=1)
    assert [len(new) for new in created] == [0, 0, 1, 0, 0]
    kept = state(context, site_id, "crack opening")
    assert kept.state == "raised"
    assert kept.value is None  # shown unknown
    with context.db.begin() as connection:
        [active] = alerts.active_alerts(connection, site_id)
    assert active["value"] is None
    assert "NaN" in active["note"]
    # A value again: it clears.
    feed(context, site_id, "crack_strain", [0.0015], start_h=6)
    assert [event.state for event in events(context, site_id)] == ["raised", "cleared"]


def test_a_late_older_image_changes_nothing(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
""",
    )
    add_image(context, site_id, T0 + datetime.timedelta(hours=10), {"crack_strain": 0.001})
    assert alerts.evaluate_site(context, site_id) == []
    add_image(context, site_id, T0 + datetime.timedelta(hours=5), {"crack_strain": 0.01})
    assert alerts.evaluate_site(context, site_id) == []
    assert state(context, site_id, "crack opening").value == pytest.approx(0.001)
    # And once raised, a late low image does not clear it.
    add_image(context, site_id, T0 + datetime.timedelta(hours=11), {"crack_strain": 0.004})
    assert len(alerts.evaluate_site(context, site_id)) == 1
    add_image(context, site_id, T0 + datetime.timedelta(hours=6), {"crack_strain": 0.0})
    assert alerts.evaluate_site(context, site_id) == []
    assert state(context, site_id, "crack opening").state == "raised"


def test_an_image_from_the_future_waits_for_its_time(context: ServerContext) -> None:
    site_id = make_site(
        context,
        """
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
""",
    )
    present = now()
    add_image(context, site_id, present - datetime.timedelta(hours=1), {"crack_strain": 0.001})
    add_image(context, site_id, present + datetime.timedelta(days=30), {"crack_strain": 0.009})
    assert alerts.evaluate_site(context, site_id, at=present) == []
    add_image(context, site_id, present, {"crack_strain": 0.003})
    assert len(alerts.evaluate_site(context, site_id, at=present)) == 1
    assert state(context, site_id, "crack opening").value == pytest.approx(0.003)


def test_a_rule_removed_loses_its_state(context: ServerContext) -> None:
    text = """
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
"""
    site_id = make_site(context, text)
    feed(context, site_id, "crack_strain", [0.003])
    assert state(context, site_id, "crack opening").state == "raised"
    put_site(context, "bridge", parse_site_config(POINTS))
    assert alerts.evaluate_site(context, site_id) == []
    assert state(context, site_id, "crack opening") is None


# -- delivery ----------------------------------------------------------------------------


def raise_one(context: ServerContext, target_toml: str) -> int:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
{target_toml}
""",
    )
    [[event_id]] = feed(context, site_id, "crack_strain", [0.003])
    return event_id


def test_retry_with_backoff_then_delivered(context: ServerContext, hook: Hook) -> None:
    raise_one(context, f'webhook = "{hook.url}"')
    hook.codes = [500, 503]
    t0 = later(1)
    assert alerts.deliver_due(context, now=t0) == 0
    [row] = delivery_rows(context)
    assert (row.state, row.attempts, row.last_error) == ("pending", 1, "HTTP 500")
    assert row.next_try_at == t0 + datetime.timedelta(seconds=alerts.BACKOFF_S)
    # Not due yet: not tried.
    assert alerts.deliver_due(context, now=t0 + datetime.timedelta(seconds=5)) == 0
    assert len(hook.bodies) == 1
    t1 = t0 + datetime.timedelta(seconds=10)
    assert alerts.deliver_due(context, now=t1) == 0
    [row] = delivery_rows(context)
    assert (row.attempts, row.last_error) == (2, "HTTP 503")
    assert row.next_try_at == t1 + datetime.timedelta(seconds=2 * alerts.BACKOFF_S)
    assert alerts.deliver_due(context, now=t1 + datetime.timedelta(seconds=20)) == 1
    [row] = delivery_rows(context)
    assert (row.state, row.attempts, row.last_error) == ("delivered", 3, None)
    assert len(hook.bodies) == 3
    assert hook.bodies[0] == hook.bodies[2]


def test_failed_after_the_most_attempts_and_listed(context: ServerContext, hook: Hook) -> None:
    raise_one(context, f'webhook = "{hook.url}/secret-key?token=abc"')
    hook.always = 500
    instant = later(1)
    with httpx.Client(timeout=5) as client:
        for _ in range(alerts.MAX_ATTEMPTS + 3):
            alerts.deliver_due(context, client=client, now=instant)
            instant += datetime.timedelta(seconds=alerts.BACKOFF_MAX_S)
    assert len(hook.bodies) == alerts.MAX_ATTEMPTS
    [row] = delivery_rows(context)
    assert (row.state, row.attempts) == ("failed", alerts.MAX_ATTEMPTS)
    with context.db.begin() as connection:
        [listed] = alerts.delivery_list(connection, state="failed")
        assert alerts.delivery_list(connection, state="delivered") == []
        json.dumps(listed)
        assert listed["state"] == "failed"
        assert listed["last_error"] == "HTTP 500"
        assert listed["alert"] == "crack opening"
        assert listed["site"] == "bridge"
        assert "secret" not in listed["target"]
        assert "abc" not in listed["target"]
        assert listed["target"].startswith("http://127.0.0.1:")
        assert listed["next_try_at"] is None
        # Put back by hand, it goes again.
        assert alerts.retry_delivery(connection, listed["id"])
    hook.always = 200
    assert alerts.deliver_due(context, now=later(2)) == 1


def test_messages_to_a_target_go_in_order(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
webhook = "{hook.url}"
""",
    )
    feed(context, site_id, "crack_strain", [0.001, 0.003, 0.001])
    hook.codes = [500]
    t0 = later(1)
    # The raise failed: the clear waits for it.
    assert alerts.deliver_due(context, now=t0) == 0
    assert [body["state"] for body in hook.bodies] == ["raised"]
    assert alerts.deliver_due(context, now=t0 + datetime.timedelta(seconds=10)) == 2
    assert [body["state"] for body in hook.bodies] == ["raised", "raised", "cleared"]


def test_redirects_are_not_followed(context: ServerContext, hook: Hook) -> None:
    raise_one(context, f'webhook = "{hook.url}"')
    hook.codes = [302]
    assert alerts.deliver_due(context, now=later(1)) == 0
    assert hook.paths == ["/hook"]
    [row] = delivery_rows(context)
    assert row.state == "pending"
    assert "redirect" in row.last_error


def test_only_http_targets_are_sent(context: ServerContext, hook: Hook) -> None:
    raise_one(context, f'webhook = "{hook.url}"')
    with context.db.begin() as connection:
        connection.execute(update(deliveries).values(target="file:///etc/passwd"))
    assert alerts.deliver_due(context, now=later(1)) == 0
    [row] = delivery_rows(context)
    assert (row.state, row.attempts) == ("failed", 1)
    assert hook.bodies == []


def test_a_hanging_webhook_costs_one_timeout(context: ServerContext, hook: Hook) -> None:
    raise_one(context, f'webhook = "{hook.url}"')
    hook.hang = True
    with httpx.Client(timeout=0.5) as client:
        started = time.monotonic()
        assert alerts.deliver_due(context, client=client, now=later(1)) == 0
        assert time.monotonic() - started < 2.0
    [row] = delivery_rows(context)
    assert (row.state, row.attempts) == ("pending", 1)
    assert "Timeout" in row.last_error


def test_a_trickling_webhook_is_abandoned_at_the_deadline(
    context: ServerContext, hook: Hook
) -> None:
    raise_one(context, f'webhook = "{hook.url}"')
    hook.hang = True
    # Each step of httpx has its 5 s; the whole send has its deadline.
    started = time.monotonic()
    assert alerts.deliver_due(context, now=later(1), deadline_s=0.3) == 0
    assert time.monotonic() - started < 1.5
    [row] = delivery_rows(context)
    assert row.attempts == 1
    assert "abandoned" in row.last_error


def test_apprise_json_delivery(context: ServerContext, hook: Hook) -> None:
    port = hook.server.server_address[1]
    raise_one(context, f'apprise = "json://127.0.0.1:{port}/apprise"')
    [row] = delivery_rows(context)
    assert row.target == f"apprise:json://127.0.0.1:{port}/apprise"
    assert alerts.deliver_due(context, now=later(1)) == 1
    [body] = hook.bodies
    assert hook.paths == ["/apprise"]
    assert "crack opening" in body["title"]
    assert "raised" in body["title"]
    assert "0.003 > 0.002" in body["message"]
    # A failing Apprise target is retried like a webhook.
    hook.always = 500
    with context.db.begin() as connection:
        connection.execute(update(deliveries).values(state="pending", attempts=0))
    assert alerts.deliver_due(context, now=later(2)) == 0
    [row] = delivery_rows(context)
    assert (row.state, row.attempts) == ("pending", 1)
    assert row.last_error.startswith("apprise")


def test_history_and_active_alerts_are_json(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
webhook = "{hook.url}"

[[alerts]]
name = "settlement"
quantity = "p1_v"
below = -1
""",
    )
    feed(context, site_id, "crack_strain", [0.001, 0.003])
    alerts.deliver_due(context)
    with context.db.begin() as connection:
        [active] = alerts.active_alerts(connection, site_id)
        history = alerts.alert_history(connection, site_id)
        listed = alerts.delivery_list(connection, site_id)
        assert alerts.delivery_list(connection, site_id + 1) == []
    json.dumps([active, history, listed])
    assert active["alert"] == "crack opening"
    assert active["value"] == pytest.approx(0.003)
    assert active["note"] is None
    assert active["captured_at"] == "2024-05-01T01:00:00Z"
    [event] = history
    assert event["state"] == "raised"
    assert event["deliveries"] == {"pending": 0, "delivered": 1, "failed": 0}
    assert listed[0]["state"] == "delivered"
    assert listed[0]["delivered_at"].endswith("Z")


# -- the service ---------------------------------------------------------------------------


def test_service_judges_on_notify_and_stops_promptly(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
webhook = "{hook.url}"
""",
    )
    add_image(context, site_id, T0, {"crack_strain": 0.001})
    service = alerts.AlertService(context, period_s=600).start()
    try:
        # The first round judges every site (silently here).
        deadline = time.monotonic() + 5
        while state(context, site_id, "crack opening") is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        add_image(context, site_id, T0 + datetime.timedelta(hours=1), {"crack_strain": 0.003})
        service.notify(site_id)
        assert hook.received.wait(5)
        assert hook.bodies[0]["state"] == "raised"
        while delivery_rows(context)[0].state != "delivered":
            assert time.monotonic() < deadline + 5
            time.sleep(0.02)
        # A webhook that hangs: the service is stuck sending, yet notify returns at once
        # and stop is prompt.
        hook.hang = True
        hook.received.clear()
        add_image(context, site_id, T0 + datetime.timedelta(hours=2), {"crack_strain": 0.0})
        service.notify(site_id)
        assert hook.received.wait(5)
        started = time.monotonic()
        for _ in range(100):
            service.notify(site_id)
        assert time.monotonic() - started < 0.1
    finally:
        started = time.monotonic()
        service.stop()
        stopped = time.monotonic() - started
    assert stopped < 2.0
    assert not service._thread.is_alive()
    # The send cut short is pending still, to be sent again.
    assert [(d.state, d.attempts) for d in delivery_rows(context)] == [
        ("delivered", 1),
        ("pending", 0),
    ]


def test_service_survives_a_broken_site(context: ServerContext, hook: Hook) -> None:
    site_id = make_site(
        context,
        f"""
[[alerts]]
name = "crack opening"
quantity = "crack_strain"
above = 0.002
webhook = "{hook.url}"
""",
    )
    with context.db.begin() as connection:
        other = connection.execute(
            insert(sites).values(name="broken", config="not toml [", version=1, created_at=now())
        ).inserted_primary_key[0]
    add_image(context, site_id, T0, {"crack_strain": 0.003})
    service = alerts.AlertService(context, period_s=0.05).start()
    try:
        service.notify(other)
        assert hook.received.wait(5)
        assert service._thread.is_alive()
    finally:
        service.stop()
    assert hook.bodies[0]["state"] == "raised"
