"""Other sites and other people are kept out: Host, Origin, media types, tokens, TLS, links.

Every test runs the real server (`LiveServer`, uvicorn on 127.0.0.1, any free port) and
talks to it over the loopback with httpx and websockets, as a page on another site, a
DNS-rebinding attacker or another user of the machine would.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import ssl
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rtcorr.app.web.controller import Controller, GuiError

SOURCE = "synthetic:?motion=translation&velocity_u=4&size=320x240&fps=50&noise=0.5"
TOKEN = "a-token-long-enough-for-tests"
EVIL = "http://evil.example"


@pytest.fixture
def controller(tmp_path: Path):
    with Controller(SOURCE, out=tmp_path / "data") as made:
        made.wait_for_frame()
        yield made


@pytest.fixture
def server(web_extra: None, controller: Controller):
    """The default mode: the loopback, no token."""
    from rtcorr.app.web.server import LiveServer

    with LiveServer(controller, port=0) as running:
        yield running


def _ws_url(server) -> str:
    return server.base_url.replace("http", "ws", 1) + "ws"


def _ws_refused(url: str, **options) -> int:
    """Open a WebSocket; return the HTTP status of the refused handshake."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with pytest.raises(InvalidStatus) as refused, connect(url, open_timeout=5, **options) as ws:
        ws.recv(timeout=5)
    return refused.value.response.status_code


# -- Host: DNS rebinding ------------------------------------------------------------------


def test_a_rebinding_host_is_refused(server) -> None:
    import httpx

    port = server.port
    for host in ("attacker.example", f"attacker.example:{port}", "127.0.0.1.nip.io", "[::1"):
        answer = httpx.get(server.base_url + "api/state", headers={"Host": host})
        assert answer.status_code == 400, host
        assert "does not serve the host" in answer.json()["detail"]
    posted = httpx.post(
        server.base_url + "api/measurement/start",
        headers={"Host": f"attacker.example:{port}", "Origin": f"http://attacker.example:{port}"},
    )
    assert posted.status_code == 400
    assert server_state(server) == "idle"
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "localhost", "127.0.0.2"):
        assert httpx.get(server.base_url + "api/state", headers={"Host": host}).status_code == 200
    # The WebSocket too: a rebound name with its own (matching) Origin.
    import socket

    with socket.create_connection(("127.0.0.1", port)) as connection:
        status = _ws_refused(
            f"ws://attacker.example:{port}/ws",
            sock=connection,
            origin=f"http://attacker.example:{port}",
        )
    assert status == 403


def server_state(server) -> str:
    import httpx

    return httpx.get(server.base_url + "api/measurement").json()["state"]


# -- Origin: another site's page ---------------------------------------------------------


def test_another_sites_page_cannot_open_the_websocket(server) -> None:
    from websockets.sync.client import connect

    url = _ws_url(server)
    assert _ws_refused(url, origin=EVIL) == 403
    # Same site, another port (cookies ignore ports): refused as well.
    assert _ws_refused(url, origin="http://127.0.0.1:1") == 403
    assert _ws_refused(url, origin="null") == 403
    # A page's own origin, and a script (no Origin), are served.
    for origin in (f"http://127.0.0.1:{server.port}", None):
        with connect(url, origin=origin, open_timeout=5) as ws:
            assert ws.recv(timeout=10)


def test_a_cross_site_post_starts_nothing(server, controller: Controller) -> None:
    import httpx

    base = server.base_url
    # What another site's page may send without asking (a "simple" request): refused
    # before any route runs.
    for headers in (
        {"Origin": EVIL, "Content-Type": "text/plain"},
        {"Origin": EVIL, "Content-Type": "application/x-www-form-urlencoded"},
        {"Origin": EVIL},
        {"Origin": "null", "Content-Type": "text/plain"},
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site"},
    ):
        answer = httpx.post(base + "api/measurement/start", headers=headers, content=b"{}")
        assert answer.status_code == 403, headers
    assert httpx.post(base + "api/measurement/stop", headers={"Origin": EVIL}).status_code == 403
    assert server_state(server) == "idle"
    assert not any(controller.project_folder.glob("*/meta.json"))
    # A GET from another site's script is refused too (a rebound name reads nothing).
    assert httpx.get(base + "api/state", headers={"Origin": EVIL}).status_code == 403


def test_a_body_that_is_not_json_is_refused_before_any_change(server) -> None:
    import httpx

    base = server.base_url
    body = b'{"x": 160, "y": 120}'
    for kind in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data"):
        answer = httpx.post(base + "api/points", content=body, headers={"Content-Type": kind})
        assert answer.status_code == 415, kind
        assert "application/json" in answer.json()["detail"]
        started = httpx.post(
            base + "api/measurement/start", content=b"", headers={"Content-Type": kind}
        )
        assert started.status_code == 415
    assert httpx.get(base + "api/points").json() == []
    assert server_state(server) == "idle"
    added = httpx.post(
        base + "api/points", content=body, headers={"Content-Type": "application/json"}
    )
    assert added.status_code == 201
    # The config is TOML, and takes TOML (or plain text) only.
    config = httpx.get(base + "api/config").text
    for kind, status in (("application/toml", 200), ("text/plain", 200), ("text/html", 415)):
        answer = httpx.put(base + "api/config", content=config, headers={"Content-Type": kind})
        assert answer.status_code == status, kind


def test_every_answer_carries_the_security_headers(server) -> None:
    import httpx

    for path in ("", "api/state", "static/app.js", "vendor/plotly.min.js", "api/nowhere"):
        answer = httpx.get(server.base_url + path)
        policy = answer.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in policy
        assert "script-src 'self';" in policy
        assert "unsafe-eval" not in policy
        assert answer.headers["x-frame-options"] == "DENY"
        assert answer.headers["x-content-type-options"] == "nosniff"
        assert answer.headers["referrer-policy"] == "no-referrer"
    refused = httpx.get(server.base_url, headers={"Host": "attacker.example"})
    assert refused.headers["x-frame-options"] == "DENY"


def test_the_page_has_no_inline_script(server) -> None:
    import httpx

    page = httpx.get(server.base_url).text
    for script in re.findall(r"<script\b[^>]*>(.*?)</script>", page, flags=re.S):
        assert script.strip() == ""
    # No inline event handler either (the policy would block it).
    assert not re.search(r"<[^>]+\son[a-z]+\s*=", page)


# -- tokens -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "token", ["", "short", "x" * 15, " " + "x" * 20, "x" * 10 + " " + "x" * 10]
)
def test_an_empty_or_short_token_is_refused(web_extra: None, controller: Controller, token) -> None:
    from rtcorr.app.web.server import LiveServer, create_app

    with pytest.raises(GuiError, match="token"):
        create_app(controller, token=token)
    with pytest.raises(GuiError, match="token"):
        LiveServer(controller, port=0, token=token)


def test_off_the_loopback_the_library_makes_a_token(
    web_extra: None, controller: Controller
) -> None:
    import httpx

    from rtcorr.app.web.server import LiveServer

    # Every address (only ever reached through 127.0.0.1 here); the token keeps others out.
    with LiveServer(controller, host="0.0.0.0", port=0) as server:
        assert isinstance(server.token, str)
        assert len(server.token) >= 16
        assert server.url.endswith(f"?token={server.token}")
        local = f"http://127.0.0.1:{server.port}/"
        assert httpx.get(local + "api/state").status_code == 401
        # An empty cookie (the old empty token's way in) is no token.
        assert (
            httpx.get(local + "api/state", headers={"Cookie": "rtcorr_token="}).status_code == 401
        )
        authorised = {"Authorization": f"Bearer {server.token}"}
        assert httpx.get(local + "api/state", headers=authorised).status_code == 200
        # Any IP address is served off the loopback, and the machine's name; never another.
        import socket

        for host, status in ((socket.gethostname(), 200), ("attacker.example", 400)):
            answer = httpx.get(local + "api/state", headers={**authorised, "Host": host})
            assert answer.status_code == status, host


def _rtcorr_gui(tmp_path: Path, *args: str, env: dict[str, str] | None = None):
    """Start ``rtcorr gui``; return the process and its first lines up to the address."""
    process = subprocess.Popen(
        [str(Path(sys.executable).with_name("rtcorr")), "gui", SOURCE, "--port", "0",
         "--no-browser", "--out", str(tmp_path / "data"), *args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, **(env or {})},
    )  # fmt: skip
    assert process.stdout is not None
    lines: list[str] = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "open http" in line:
            break
    return process, lines


def _end(process) -> str:
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    rest = process.stdout.read()
    process.stdout.close()
    return rest


def _refused(process, lines: list[str]) -> str:
    """Wait for ``rtcorr gui`` to exit with 2 (bad usage); return all it printed."""
    try:
        assert process.wait(timeout=30) == 2, lines
    finally:
        if process.poll() is None:
            process.kill()
    output = "".join(lines) + process.stdout.read()
    process.stdout.close()
    return output


@pytest.mark.parametrize("given", [["--token", ""], ["--token", "short"]])
def test_the_command_refuses_an_empty_or_short_token(
    web_extra: None, tmp_path: Path, given: list[str]
) -> None:
    output = _refused(*_rtcorr_gui(tmp_path, *given))
    assert "at least 16" in output
    assert "open http" not in output


def test_the_command_makes_a_token_on_the_loopback_too(web_extra: None, tmp_path: Path) -> None:
    import httpx

    process, lines = _rtcorr_gui(tmp_path)
    try:
        found = re.search(r"open (http://\S+)/\?token=(\S+)", "".join(lines))
        assert found, lines
        base, token = found.group(1), found.group(2)
        assert len(token) >= 16
        assert httpx.get(base + "/api/state").status_code == 401
        page = httpx.get(f"{base}/?token={token}", follow_redirects=True)
        assert page.status_code == 200
        # The page is served at the address without the token, which the cookie carries.
        assert str(page.url) == base + "/"
        assert page.history[0].status_code == 303
    finally:
        _end(process)


@pytest.mark.parametrize("way", ["file", "environment"])
def test_the_token_from_a_file_or_the_environment_is_not_in_ps(
    web_extra: None, tmp_path: Path, way: str
) -> None:
    import httpx

    token = "token-from-elsewhere-0123456789"
    if way == "file":
        path = tmp_path / "token"
        path.write_text(token + "\n")
        process, lines = _rtcorr_gui(tmp_path, "--token-file", str(path))
    else:
        process, lines = _rtcorr_gui(tmp_path, env={"RTCORR_TOKEN": token})
    try:
        output = "".join(lines)
        found = re.search(r"open (http://\S+)", output)
        assert found, lines
        base = found.group(1)
        assert token not in output  # nor in the log, nor in the address printed
        assert "?token" not in base
        cmdline = Path(f"/proc/{process.pid}/cmdline").read_bytes()
        assert token.encode() not in cmdline
        assert httpx.get(base + "api/state").status_code == 401
        authorised = {"Authorization": f"Bearer {token}"}
        assert httpx.get(base + "api/state", headers=authorised).status_code == 200
    finally:
        _end(process)


def test_no_token_is_for_the_loopback_only(web_extra: None, tmp_path: Path) -> None:
    output = _refused(*_rtcorr_gui(tmp_path, "--no-token", "--host", "0.0.0.0"))
    assert "--no-token is for the loopback only" in output


# -- TLS ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and localhost, made with the openssl CLI."""
    openssl = shutil.which("openssl")
    if openssl is None:
        message = "the TLS tests need the openssl command: apt-get install -y openssl"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    return cert, key


def test_tls_serves_https_and_wss_with_a_secure_cookie(
    web_extra: None, controller: Controller, certificate: tuple[Path, Path]
) -> None:
    import httpx
    from websockets.sync.client import connect

    from rtcorr.app.web.server import LiveServer

    cert, key = certificate
    trust = ssl.create_default_context(cafile=str(cert))
    with LiveServer(controller, port=0, token=TOKEN, certfile=cert, keyfile=key) as server:
        assert server.url.startswith("https://127.0.0.1:")
        first = httpx.get(server.url, verify=trust, follow_redirects=False)
        assert first.status_code == 303
        cookie = first.headers["set-cookie"]
        assert "Secure" in cookie
        assert "HttpOnly" in cookie
        with httpx.Client(verify=trust) as client:
            # Redirected, then the cookie carries the token.
            assert client.get(server.url, follow_redirects=True).status_code == 200
            assert client.get(server.base_url + "api/state").status_code == 200
        # Plain HTTP is not answered on a TLS port.
        with pytest.raises(httpx.HTTPError):
            httpx.get(server.base_url.replace("https", "http", 1) + "api/state")
        url = server.base_url.replace("https", "wss", 1) + "ws"
        with connect(
            url, ssl=trust, additional_headers={"Authorization": f"Bearer {TOKEN}"}, open_timeout=5
        ) as ws:
            assert ws.recv(timeout=10)


def test_the_command_serves_https(
    web_extra: None, tmp_path: Path, certificate: tuple[Path, Path]
) -> None:
    import httpx

    cert, key = certificate
    process, lines = _rtcorr_gui(tmp_path, "--certfile", str(cert), "--keyfile", str(key))
    try:
        found = re.search(r"open ((https://\S+/)\?token=\S+)", "".join(lines))
        assert found, lines
        with httpx.Client(verify=ssl.create_default_context(cafile=str(cert))) as client:
            first = client.get(found.group(1), follow_redirects=False)
            assert first.status_code == 303
            assert "Secure" in first.headers["set-cookie"]
            assert client.get(found.group(2) + "api/state").status_code == 200
    finally:
        _end(process)


def test_a_bad_certificate_is_refused_with_the_reason(
    web_extra: None, controller: Controller, certificate: tuple[Path, Path], tmp_path: Path
) -> None:
    from rtcorr.app.web.server import LiveServer

    _, key = certificate
    with pytest.raises(GuiError, match="not a file"):
        LiveServer(controller, port=0, certfile=tmp_path / "none.pem")
    with pytest.raises(GuiError, match="cannot use the TLS certificate"):
        LiveServer(controller, port=0, certfile=key, keyfile=key)
    with pytest.raises(GuiError, match="needs its certificate"):
        LiveServer(controller, port=0, keyfile=key)


# -- results folders and links ------------------------------------------------------------


def test_a_result_linked_out_of_the_project_is_not_served(
    server, controller: Controller, tmp_path: Path
) -> None:
    import json

    import httpx

    secret = tmp_path / "secret.txt"
    secret.write_text("root:x:0:0:root:/root:/bin/bash\n")
    folder = controller.project_folder / "20260101-000000"
    folder.mkdir(parents=True)
    meta = {"status": "complete", "config": {}, "started": "2026-01-01T00:00:00"}
    (folder / "meta.json").write_text(json.dumps(meta))
    (folder / "results.csv").symlink_to(secret)
    base = server.base_url + "api/measurements/20260101-000000/"
    answer = httpx.get(base + "results.csv")
    assert answer.status_code == 404
    assert "root:" not in answer.text
    # A whole measurement folder linked from elsewhere, and its meta.json, neither.
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "meta.json").write_text(json.dumps(meta))
    (outside / "results.csv").write_text("frame,time_s\n0,0.0\n")
    (controller.project_folder / "20260101-000001").symlink_to(outside)
    for file in ("results.csv", "meta.json"):
        answer = httpx.get(server.base_url + f"api/measurements/20260101-000001/{file}")
        assert answer.status_code == 404, file
    # A link inside the project is still served.
    (folder / "results.csv").unlink()
    (folder / "real.csv").write_text("frame,time_s\n0,0.0\n")
    (folder / "results.csv").symlink_to(folder / "real.csv")
    assert httpx.get(base + "results.csv").text.startswith("frame,time_s")


# -- code that runs from data -------------------------------------------------------------


def test_the_page_cannot_name_a_library_to_load(server) -> None:
    import httpx

    base = server.base_url
    httpx.post(base + "api/points", json={"x": 160, "y": 120}).raise_for_status()
    before = httpx.get(base + "api/config").text
    planted = before + '\n[camera]\ncti = "/tmp/planted.so"\n'
    answer = httpx.put(
        base + "api/config", content=planted, headers={"Content-Type": "application/toml"}
    )
    assert answer.status_code == 422
    assert "cti cannot be set from the page" in answer.json()["detail"]
    after = httpx.get(base + "api/config").text
    assert after == before
    assert "cti" not in httpx.get(base + "api/config", params={"download": "true"}).text
    # The rest of a [camera] table is taken.
    camera = before + "\n[camera]\nexposure_us = 2000.0\n"
    answer = httpx.put(base + "api/config", content=camera, headers={"Content-Type": "text/plain"})
    assert answer.status_code == 200, answer.text
