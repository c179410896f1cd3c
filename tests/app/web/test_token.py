"""The token: required on every request and the WebSocket when the app has one."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtcorr.app.web.controller import Controller

TOKEN = "s3cret-token-of-the-tests"


@pytest.fixture
def client(web_extra: None, tmp_path: Path):
    from fastapi.testclient import TestClient

    from rtcorr.app.web.server import create_app

    controller = Controller("synthetic:?size=320x240&fps=50", out=tmp_path)
    with (
        controller,
        TestClient(create_app(controller, token=TOKEN), base_url="http://127.0.0.1") as made,
    ):
        yield made


@pytest.mark.parametrize("path", ["/", "/api/state", "/openapi.json", "/static/app.js"])
def test_requests_without_the_token_are_refused(client, path: str) -> None:
    answer = client.get(path)
    assert answer.status_code == 401
    assert "token is required" in answer.json()["detail"]
    assert answer.headers["www-authenticate"] == "Bearer"


def test_a_wrong_token_is_refused(client) -> None:
    answer = client.get("/api/state", headers={"Authorization": "Bearer wrong"})
    assert answer.status_code == 401
    assert "wrong" in answer.json()["detail"]
    assert client.get("/api/state", params={"token": "wrong"}).status_code == 401
    client.cookies.set("rtcorr_token", "wrong")
    assert client.get("/api/state").status_code == 401


def test_the_bearer_header_is_accepted(client) -> None:
    answer = client.get("/api/state", headers={"Authorization": f"Bearer {TOKEN}"})
    assert answer.status_code == 200
    posted = client.post(
        "/api/points", json={"x": 160, "y": 120}, headers={"Authorization": f"Bearer {TOKEN}"}
    )
    assert posted.status_code == 201


def test_the_query_token_sets_a_cookie(client) -> None:
    page = client.get("/", params={"token": TOKEN, "x": "1"}, follow_redirects=False)
    # The page's first load sets the cookie and drops the token from the address.
    assert page.status_code == 303
    assert page.headers["location"] == "/?x=1"
    cookie = page.headers["set-cookie"]
    assert "HttpOnly" in cookie
    assert "SameSite=Strict" in cookie
    assert "Secure" not in cookie  # plain HTTP: a Secure cookie would not come back
    # From now on the cookie carries it, as in the browser.
    assert client.get("/").status_code == 200
    assert client.get("/api/state").status_code == 200
    # A script's ?token= on another route is answered directly, with the cookie.
    client.cookies.clear()
    answer = client.get("/api/state", params={"token": TOKEN})
    assert answer.status_code == 200
    assert "set-cookie" in answer.headers


def test_the_websocket_needs_the_token(client) -> None:
    from starlette.websockets import WebSocketDisconnect

    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect("ws://127.0.0.1/ws") as ws,
    ):
        ws.receive()
    assert refused.value.code == 1008
    with client.websocket_connect(f"ws://127.0.0.1/ws?token={TOKEN}") as ws:
        assert ws.receive()  # a preview frame or a status message
    client.get("/", params={"token": TOKEN})
    with client.websocket_connect("ws://127.0.0.1/ws") as ws:
        assert ws.receive()


def test_off_the_loopback_a_token_is_made(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from rtcorr.app.web import launch, server

    assert server.is_loopback("127.0.0.1")
    assert server.is_loopback("::1")
    assert server.is_loopback("localhost")
    assert not server.is_loopback("0.0.0.0")
    seen: dict[str, object] = {}

    def fake_serve(controller, *, host, port, token, on_ready, **tls_and_hosts):
        seen.update(host=host, token=token)
        on_ready(f"http://{host}:{port}/?token={token}")

    monkeypatch.setattr(server, "serve", fake_serve)
    import io

    out = io.StringIO()
    code = launch.run_gui(
        "synthetic:?size=320x240&fps=50",
        host="0.0.0.0",
        port=1,
        open_browser=False,
        out=tmp_path,
        stream=out,
    )
    assert code == 0
    assert isinstance(seen["token"], str)
    assert len(seen["token"]) >= 20
    assert f"token {seen['token']}" in out.getvalue()
