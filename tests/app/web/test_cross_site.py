"""Another site's page, in a real Chromium, can neither watch, nor drive, nor frame the app.

The app runs in its weakest mode (`LiveServer` on the loopback without a token). A
second small HTTP server, on another port, serves the attacker's page; Chromium maps
the names ``evil.example`` and ``rebind.example`` to 127.0.0.1 (``--host-resolver-rules``),
so the page has an origin of its own, and a DNS rebinding is what the browser really
does. The page opens ``/ws``, posts to START as ``text/plain`` (``fetch`` without
CORS) and as a form, reads ``/api/state``, and frames the app. Then the app's own page,
in the same browser, must still work under its Content-Security-Policy.
"""

from __future__ import annotations

import http.server
import threading
from pathlib import Path

import pytest

from rtcorr.app.web.controller import Controller

SOURCE = "synthetic:?motion=translation&velocity_u=4&size=320x240&fps=50&noise=0.5"
#: The attacker's names, resolved to this machine (no DNS is reached).
RESOLVE = "--host-resolver-rules=MAP evil.example 127.0.0.1, MAP rebind.example 127.0.0.1"

EVIL_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>another site</title></head><body>
<form id="form" method="POST" action="{app}api/measurement/start" enctype="text/plain"
      target="sink"><input name='{{"a":"' value='"}}'></form>
<iframe name="sink"></iframe>
<iframe id="framed" src="{app}"></iframe>
<script>
window.seen = {{ws: "pending", messages: 0, post: "pending", read: "pending"}};
const socket = new WebSocket("{ws}");
socket.onopen = () => {{ seen.ws = "open"; }};
socket.onmessage = () => {{ seen.messages += 1; }};
socket.onerror = () => {{ if (seen.ws === "pending") seen.ws = "error"; }};
socket.onclose = (event) => {{ seen.ws += " closed " + event.code; }};
fetch("{app}api/measurement/start", {{method: "POST", mode: "no-cors",
  headers: {{"Content-Type": "text/plain"}}, body: "{{}}"}})
  .then((answer) => {{ seen.post = "sent " + answer.type; }})
  .catch((error) => {{ seen.post = "error " + error; }});
fetch("{app}api/state").then((answer) => answer.text())
  .then((text) => {{ seen.read = "read " + text.slice(0, 40); }})
  .catch(() => {{ seen.read = "blocked"; }});
document.getElementById("form").submit();
</script></body></html>
"""


class _Evil(http.server.ThreadingHTTPServer):
    page = b""


class _EvilHandler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        body = self.server.page  # type: ignore[attr-defined]
        self.send_response(200)
        self.send_header("Content-Type", "text/html; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def app(web_extra: None, tmp_path: Path):
    from rtcorr.app.web.server import LiveServer

    with Controller(SOURCE, out=tmp_path / "data") as controller:
        controller.wait_for_frame()
        controller.add_point(160, 120)
        with LiveServer(controller, port=0) as server:
            assert server.token is None  # the weakest mode
            yield controller, server


@pytest.fixture
def evil(app):
    _, server = app
    made = _Evil(("127.0.0.1", 0), _EvilHandler)
    base = server.base_url  # http://127.0.0.1:PORT/
    made.page = EVIL_PAGE.format(app=base, ws=base.replace("http", "ws", 1) + "ws").encode()
    thread = threading.Thread(target=made.serve_forever, daemon=True)
    thread.start()
    yield f"http://evil.example:{made.server_address[1]}/"
    made.shutdown()
    made.server_close()


@pytest.fixture
def browser(chromium: Path, chromium_args: list[str]):
    from playwright.sync_api import sync_playwright

    playwright = sync_playwright().start()
    launched = playwright.chromium.launch(
        executable_path=str(chromium), args=[*chromium_args, RESOLVE]
    )
    yield launched
    launched.close()
    playwright.stop()


def test_another_sites_page_can_neither_watch_nor_drive_nor_frame_the_app(
    app, evil: str, browser
) -> None:
    controller, server = app
    page = browser.new_context().new_page()
    console: list[str] = []
    page.on("console", lambda message: console.append(message.text))
    page.goto(evil)
    page.wait_for_function(
        "seen.ws.includes('closed') && seen.post !== 'pending' && seen.read !== 'pending'",
        timeout=15_000,
    )
    page.wait_for_timeout(1500)  # the form's POST, the frame
    seen = page.evaluate("seen")
    # /ws: refused at the handshake, not one frame or sample received.
    assert not seen["ws"].startswith("open"), seen
    assert seen["messages"] == 0
    # START, by fetch and by a form: nothing started, no folder made.
    assert controller.measurement_status()["state"] == "idle"
    assert not any(controller.project_folder.glob("*/meta.json"))
    # Nor could the page read the state.
    assert seen["read"] == "blocked", seen
    # The framed app did not load: Chromium shows its error page in the frame instead.
    framed = [f for f in page.frames if f.name != "sink" and f is not page.main_frame]
    assert framed
    for frame in framed:
        assert not frame.url.startswith(server.base_url) or not frame.query_selector(
            "[data-testid=live-view]"
        )
    assert any("frame-ancestors" in text or "X-Frame-Options" in text for text in console), console


def test_a_rebound_name_gets_nothing(app, browser) -> None:
    controller, server = app
    page = browser.new_context().new_page()
    answer = page.goto(f"http://rebind.example:{server.port}/")
    assert answer is not None
    assert answer.status == 400
    assert "live-view" not in page.content()
    # The page's own requests under the rebound name are refused as well.
    status = page.evaluate(
        "fetch('/api/measurement/start', {method: 'POST'}).then((a) => a.status)"
    )
    assert status == 400
    assert controller.measurement_status()["state"] == "idle"


def test_the_apps_own_page_works_under_its_policy(app, browser) -> None:
    controller, server = app
    page = browser.new_context().new_page()
    problems: list[str] = []
    page.on("pageerror", lambda error: problems.append(str(error)))
    page.on(
        "console",
        lambda message: problems.append(message.text) if message.type == "error" else None,
    )
    page.goto(server.url)
    page.wait_for_function(
        "() => document.querySelector('[data-testid=state]').textContent.startsWith('idle')",
        timeout=15_000,
    )
    page.click("[data-testid=start]")
    page.wait_for_function(
        "() => document.querySelector('[data-testid=state]').textContent === 'measuring'",
        timeout=15_000,
    )
    page.wait_for_function("() => document.body.dataset.plotted === 'true'", timeout=15_000)
    page.click("[data-testid=stop]")
    page.wait_for_function(
        "() => document.querySelector('[data-testid=state]').textContent.startsWith('idle')",
        timeout=20_000,
    )
    assert controller.measurement_status()["frames"] > 0
    assert problems == [], problems
