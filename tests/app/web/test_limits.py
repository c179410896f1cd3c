"""Nothing a client sends stalls the server or gets a 500: limits, strict models, close codes.

Against a real server (uvicorn on 127.0.0.1, port 0), with httpx and a websockets client.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import socket
import threading
import time
from collections.abc import Iterable
from pathlib import Path

import pytest

from rtcorr.app.web.controller import Controller

STREAM = "synthetic:?motion=translation&velocity_u=4&size=320x240&fps=25&noise=0.5"
VIEW = {"type": "view", "x0": 0, "y0": 0, "x1": 320, "y1": 240, "width": 160, "height": 120}


@pytest.fixture
def controller(tmp_path: Path):
    with Controller(STREAM, out=tmp_path) as made:
        made.wait_for_frame()
        yield made


@pytest.fixture
def server(web_extra: None, controller: Controller):
    from rtcorr.app.web.server import LiveServer

    with LiveServer(controller, port=0) as made:
        yield made


@pytest.fixture
def http(server):
    import httpx

    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


def _ws(server, **options):
    from websockets.sync.client import connect

    return connect(server.url.replace("http", "ws") + "ws", open_timeout=10, **options)


def _closed_with(ws, seconds: float = 10.0):
    """Read until the server closes; return its close frame (code, reason)."""
    from websockets.exceptions import ConnectionClosed

    deadline = time.monotonic() + seconds
    with pytest.raises(ConnectionClosed) as caught:  # noqa: PT012
        while time.monotonic() < deadline:
            ws.recv(timeout=deadline - time.monotonic())
    assert caught.value.rcvd is not None, "closed without a close frame"
    return caught.value.rcvd.code, caught.value.rcvd.reason


def _texts(ws, kind: str, seconds: float = 5.0) -> list[dict]:
    """The JSON messages of `kind` the WebSocket brings in `seconds` (or until one comes)."""
    found, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline and not found:
        message = ws.recv(timeout=deadline - time.monotonic())
        if isinstance(message, str) and json.loads(message)["type"] == kind:
            found.append(json.loads(message))
    return found


# -- 1. the event loop never stalls ----------------------------------------------------------


def test_a_huge_config_stalls_no_other_client(server, http) -> None:
    # 10⁵ points (3.9 MB of TOML) froze every client for 161 s: O(n²) name checks on the
    # event loop. Now it is refused (at most 1,000 points), off the loop, and the others
    # are answered meanwhile.
    text = "".join(f'[[points]]\nname="p{k}"\nx=160\ny=120\n' for k in range(100_000))
    assert len(text.encode()) < 4 * 2**20
    answer: dict = {}

    def put() -> None:
        started = time.monotonic()
        response = http.put(
            "/api/config", content=text, headers={"Content-Type": "application/toml"}
        )
        answer.update(status=response.status_code, detail=response.json()["detail"],
                      seconds=time.monotonic() - started)  # fmt: skip

    import httpx

    worst = 0.0
    with httpx.Client(base_url=server.url, timeout=30) as other:
        thread = threading.Thread(target=put)
        thread.start()
        while thread.is_alive():
            started = time.monotonic()
            assert other.get("/api/settings").status_code == 200
            worst = max(worst, time.monotonic() - started)
            time.sleep(0.02)
        thread.join()
    assert answer["status"] == 422
    assert "at most 1000" in answer["detail"]
    assert answer["seconds"] < 30
    assert worst < 1.0, f"another client waited {worst:.2f} s"
    assert http.get("/api/points").json() == []


def test_the_set_up_holds_at_most_a_thousand_points(http, controller: Controller) -> None:
    for _ in range(1000):
        controller.add_point(160, 120)
    refused = http.post("/api/points", json={"x": 160, "y": 120})
    assert refused.status_code == 422
    assert "at most 1000" in refused.json()["detail"]


def test_history_is_bounded_by_numbers_not_samples(
    server, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    from rtcorr.app.web import limits

    monkeypatch.setattr(limits, "HISTORY_VALUES", 2000)
    for k in range(10):
        controller.add_point(100 + 10 * k, 120)
    controller.start_measurement()
    try:
        deadline = time.monotonic() + 30
        while controller.progress()[1] < 100:
            assert time.monotonic() < deadline, "no samples"
            time.sleep(0.05)
        with _ws(server) as ws:
            ws.send(json.dumps(VIEW))
            (history,) = _texts(ws, "samples")
    finally:
        controller.stop_measurement()
    width = 2 + 3 * 10  # frame, time, then u, v, quality of each point
    assert history["reset"] is True
    assert 1 <= len(history["t"]) <= 2000 // width
    assert history["count"] >= 100


def test_too_many_pages_are_refused_with_1013(server, monkeypatch: pytest.MonkeyPatch) -> None:
    from rtcorr.app.web import limits

    monkeypatch.setattr(limits, "MAX_CLIENTS", 2)
    with _ws(server) as first, _ws(server) as second:
        for ws in (first, second):
            ws.send(json.dumps(VIEW))
            assert _texts(ws, "status")
        with _ws(server) as third:
            code, reason = _closed_with(third)
        assert code == 1013
        assert "2 pages" in reason
    time.sleep(0.5)  # the server sees the two go within a tick
    with _ws(server) as again:  # pages closed: room for another
        assert _texts(again, "status")


def test_a_page_that_does_not_read_is_dropped(server, monkeypatch: pytest.MonkeyPatch) -> None:
    # A raw WebSocket that never reads: its buffers fill with previews; the server stops
    # waiting for it after SEND_TIMEOUT and closes the connection.
    from rtcorr.app.web import limits

    monkeypatch.setattr(limits, "SEND_TIMEOUT", 1.0)
    sock = socket.create_connection(("127.0.0.1", server.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    time.sleep(8)  # not reading: previews of 320 × 240 px pile up, some MB
    sock.settimeout(10)
    ended = False
    # Reading now, the backlog comes, then the end; the server that kept the page would
    # go on sending previews.
    deadline = time.monotonic() + 10
    try:
        while time.monotonic() < deadline:
            if not sock.recv(1 << 20):
                ended = True
                break
    except (ConnectionResetError, TimeoutError):
        ended = True
    finally:
        sock.close()
    assert ended, "the server still sends to a page that has not read for 8 s"


# -- 2. bodies are limited, and bad input is not echoed -----------------------------------------


def _raw(server, head: str, body: Iterable[bytes] = ()) -> str:
    """Send a request's head (and what of `body` the server takes); return the answer."""
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    answer = b""
    try:
        sock.sendall(head.encode())
        with contextlib.suppress(OSError):  # the server answers, and closes, before the end
            for chunk in body:
                sock.sendall(chunk)
        while chunk := sock.recv(65536):  # the server closes after its answer
            answer += chunk
    except ConnectionResetError:  # closed with our bytes unread: the answer may be lost
        answer += b"(reset)"
    finally:
        sock.close()
    return answer.decode("latin-1")


def _head(server, method: str, path: str, media: str, length: int | None) -> str:
    size = "Transfer-Encoding: chunked" if length is None else f"Content-Length: {length}"
    return (
        f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
        f"Content-Type: {media}\r\n{size}\r\n\r\n"
    )


def test_a_body_over_the_limit_gets_413_before_it_is_sent(server, http) -> None:
    # Only the head is sent: the answer comes at once, the body is never waited for.
    for method, path, length, media, most in (
        ("POST", "/api/points", 2**20 + 1, "application/json", "1 MiB"),
        ("PUT", "/api/config", 4 * 2**20 + 1, "application/toml", "4 MiB"),
        ("PUT", "/api/config", 10**9, "application/toml", "4 MiB"),
    ):
        answer = _raw(server, _head(server, method, path, media, length))
        assert answer.startswith("HTTP/1.1 413"), answer[:200]
        assert most in answer
    # A body sent without its length (chunked) is read up to the limit only, then refused
    # (413, or a reset where the client was still sending: the server does not wait).
    chunk = b"x" * 65536
    chunks = [b'10\r\n{"x": 1, "y": ""\r\n', *([b"10000\r\n" + chunk + b"\r\n"] * 40)]
    answer = _raw(server, _head(server, "POST", "/api/points", "application/json", None), chunks)
    assert answer.startswith(("HTTP/1.1 413", "(reset)")), answer[:200]
    assert http.get("/api/points").json() == []
    # A config takes more than a JSON body, up to 4 MiB.
    config = "# " + "x" * (3 * 2**20) + '\n[[points]]\nname = "a"\nx = 160.0\ny = 120.0\n'
    loaded = http.put("/api/config", content=config, headers={"Content-Type": "application/toml"})
    assert loaded.status_code == 200
    assert http.post("/api/points", json={"x": 160, "y": 120, "name": "y" * 60}).status_code == 201


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("post", "/api/points", {"x": 160.0, "y": 120.0, "name": "x" * 500_000}),
        ("post", "/api/points", {"x": "a" * 500_000, "y": 120.0}),
        ("post", "/api/points", {"x": 160.0, "y": 120.0, "x" * 500_000: 1}),
        ("put", "/api/focus", {"roi": [[1.0] * 20_000] * 4}),
        ("patch", "/api/settings", {"project": "y" * 500_000}),
    ],
)
def test_a_refusal_echoes_a_few_dozen_characters(http, method: str, path: str, body) -> None:
    answer = http.request(method, path, json=body)
    assert answer.status_code == 422
    assert len(answer.content) < 2000, answer.content[:300]


def test_a_config_refusal_echoes_a_few_dozen_characters(http) -> None:
    text = f'[[points]]\nname = "{"x" * 1_000_000}"\nx = 1.0\ny = 2.0\n'
    answer = http.put("/api/config", content=text, headers={"Content-Type": "application/toml"})
    assert answer.status_code == 422
    assert len(answer.content) < 500


# -- 3. bad input gets a clear 4xx or close code --------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "-Infinity", "1e999"])
def test_a_preview_of_nan_is_refused_not_a_500(http, value: str) -> None:
    answer = http.get("/api/preview", params={"x1": value})
    assert answer.status_code == 422


@pytest.mark.parametrize(
    "message",
    [
        VIEW | {"x0": "nan"},
        VIEW | {"x0": "320"},
        VIEW | {"fps": 5e-324},
        VIEW | {"fps": 0},
        VIEW | {"width": 0},
        VIEW | {"width": 10**30},
        VIEW | {"x1": 1e300},
        {"type": "view"},
        {"type": "zoom"},
        [1, 2],
        "view",
    ],
)
def test_a_bad_view_message_is_answered_and_the_page_served_on(server, message) -> None:
    with _ws(server) as ws:
        ws.send(json.dumps(message))
        (error,) = _texts(ws, "error")
        assert error["detail"]
        ws.send(json.dumps(VIEW))  # the connection is still served
        assert _texts(ws, "status")


@pytest.mark.parametrize(
    ("message", "code"),
    [
        ('{"type": "view", "x0": NaN, "y0": 0}', 1007),
        ('{"type": "view", "x0": Infinity}', 1007),
        ("{not json", 1007),
        ("[" * 50_000, 1007),
        (b"\x00\x01", 1003),
        ("x" * 100_000, 1009),
    ],
)
def test_a_message_that_is_not_json_text_is_closed_with_a_code(
    server, message: str | bytes, code: int
) -> None:
    with _ws(server, max_size=None) as ws:
        ws.send(message)
        closed, reason = _closed_with(ws)
    assert closed == code
    assert code == 1009 or reason


def test_a_deeply_nested_config_is_422(http) -> None:
    answer = http.put(
        "/api/config", content="subset = " + "[" * 900 + "]" * 900,
        headers={"Content-Type": "application/toml"},
    )  # fmt: skip
    assert answer.status_code == 422
    assert "nested too deeply" in answer.json()["detail"]
    nested_json = http.post(
        "/api/points", content="[" * 100_000, headers={"Content-Type": "application/json"}
    )
    assert 400 <= nested_json.status_code < 500


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("post", "/api/points", {"x": "160", "y": 120}),
        ("patch", "/api/settings", {"save_frames": 1}),
        ("post", "/api/points", {"x": 160, "y": 120, "name": "p1\n"}),
        ("post", "/api/points", {"x": 160, "y": 120, "name": "a b"}),
        ("post", "/api/points", {"x": 160, "y": 120, "colour": "red"}),
        ("patch", "/api/settings", {"save_frames": "yes"}),
        ("patch", "/api/settings", {"upsample": 1e30}),
        ("patch", "/api/settings", {"upsample": 10**30}),
        ("patch", "/api/settings", {"subset": 64.0}),
        ("patch", "/api/settings", {"rate": 1e308}),
        ("patch", "/api/settings", {"project": "a\n"}),
        ("patch", "/api/settings", {"project": "a "}),
        ("patch", "/api/settings", {"mode": "small", "speed": 1}),
        ("put", "/api/scale", {"px_per_mm": True}),
        ("put", "/api/scale", {"px_per_mm": 5e-324}),
        ("put", "/api/scale", {"px_per_mm": 1e300}),
        ("put", "/api/focus", {"roi": [0, 0, "100", 100]}),
    ],
)
def test_strict_models_refuse_loose_values(http, method: str, path: str, body) -> None:
    before = http.get("/api/state").json()
    answer = http.request(method, path, json=body)
    assert answer.status_code == 422, answer.text
    after = http.get("/api/state").json()
    assert after["settings"] == before["settings"]
    assert after["points"] == before["points"]


def test_a_config_follows_the_pages_name_rules_and_cannot_wipe_the_set_up(http) -> None:
    assert http.post("/api/points", json={"x": 160, "y": 120, "name": "keep"}).status_code == 201
    toml = {"Content-Type": "application/toml"}
    for text in ("", "\n# nothing\n", '[[points]]\nname = "a b"\nx = 160.0\ny = 120.0\n',
                 '[[points]]\nname = "p1\\n"\nx = 160.0\ny = 120.0\n',
                 '[[points]]\nname = "p1"\nx = 160.0\ny = 120.0\nz = 1.0\n'):  # fmt: skip
        answer = http.put("/api/config", content=text, headers=toml)
        assert answer.status_code == 422, text
    assert [p["name"] for p in http.get("/api/points").json()] == ["keep"]
