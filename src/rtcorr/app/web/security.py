"""What keeps other sites and other people out of the live app: hosts, origins, tokens.

A page on any other site the user has open may send requests to the app's address (the
browser does, whatever the address), and a site whose name the attacker makes resolve to
127.0.0.1 (DNS rebinding) may even read the answers. `SiteGuard` refuses both, in every
mode, before any route runs:

* **Host**: the ``Host`` header must name an address the server serves (`allowed_hosts`):
  for a loopback bind the loopback names and addresses; otherwise any IP address (a DNS
  rebinding needs a name) and the machine's names, plus the names given (a reverse
  proxy's). Else 400.
* **Origin**: a request that a page sends carries its page's ``Origin``: it must be the
  app's own (scheme aside: a TLS reverse proxy), for every request and the WebSocket; a
  state-changing request (POST, PUT, PATCH, DELETE) or a WebSocket whose
  ``Sec-Fetch-Site`` says another site is refused too. Else 403. Scripts send no Origin.
* **Media type**: a state-changing request to a JSON route with a body of another type
  (``text/plain``, a form: what another site's page may send without asking) gets 415.
* **Headers** on every answer: a Content-Security-Policy that lets the page load scripts,
  styles and connections from its own origin only and be framed by none, and
  ``X-Frame-Options: DENY``, ``X-Content-Type-Options: nosniff``,
  ``Referrer-Policy: no-referrer``, ``Cross-Origin-Opener-Policy`` and
  ``Cross-Origin-Resource-Policy: same-origin``.

Tokens (`check_token`, `new_token`, `token_from`): at least `MIN_TOKEN` characters, so
that an unset shell variable (``--token "$TOKEN"``) cannot switch the check off.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import socket
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from rtcorr.app.web.controller import GuiError

__all__ = [
    "CONTENT_SECURITY_POLICY",
    "MIN_TOKEN",
    "TOKEN_VARIABLE",
    "SiteGuard",
    "allowed_hosts",
    "check_token",
    "is_loopback",
    "new_token",
    "send_problem",
    "token_from",
]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
App = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Fewest characters of a token.
MIN_TOKEN = 16
#: The environment variable a token may come from (not shown by ``ps``).
TOKEN_VARIABLE = "RTCORR_TOKEN"
#: The page's policy: its own scripts, styles, images and connections only (the WebSocket
#: included), no plugin, no frame around it. Plotly sets style attributes, hence
#: ``'unsafe-inline'`` for styles (never for scripts).
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self'; font-src 'self'; object-src 'none'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
_HEADERS = [
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
]
_CHANGES = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: Routes whose body is not JSON: (method, path) → the media types taken.
_OTHER_BODIES = {("PUT", "/api/config"): ("application/toml", "text/plain", "text/x-toml")}
#: Host and Origin values a guard remembers its answer for (then it starts again).
_REMEMBERED = 256
_LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost"})


def is_loopback(host: str) -> bool:
    """Return True for an address only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    host = host.strip("[]").lower()
    if host in _LOOPBACK_NAMES or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    return True


def allowed_hosts(bind: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """Return the host names a server bound to `bind` answers to (IP addresses aside).

    Parameters
    ----------
    bind : str
        The address listened on.
    extra : iterable of str
        More names: a reverse proxy's, a DNS name of the machine.

    Returns
    -------
    frozenset of str
        Lower-case names: the loopback's, and for any other bind the machine's own
        (``socket.gethostname()``, its ``.local`` mDNS name and, when it has dots, its
        first label), with `extra`.
    """
    names = set(_LOOPBACK_NAMES)
    if not is_loopback(bind):
        machine = socket.gethostname().lower()
        if machine:
            names |= {machine, f"{machine}.local", machine.split(".")[0]}
    names |= {name.strip().lower() for name in extra if name.strip()}
    return frozenset(names)


def check_token(token: str, where: str = "the token") -> str:
    """Return `token` when it is long enough, else raise `GuiError` saying why.

    Raises
    ------
    GuiError
        For an empty token (an unset shell variable?) or one under `MIN_TOKEN` characters.
    """
    if not isinstance(token, str):
        raise GuiError(f"{where} must be a string, got {type(token).__name__}")
    if token != token.strip() or any(c.isspace() or ord(c) < 33 for c in token):
        raise GuiError(f"{where} must not contain spaces or control characters")
    if not token:
        raise GuiError(
            f"{where} is empty (an unset shell variable?): give one of at least {MIN_TOKEN} "
            "characters, or leave it out to have one made"
        )
    if len(token) < MIN_TOKEN:
        raise GuiError(
            f"{where} has {len(token)} characters; it needs at least {MIN_TOKEN} (leave it "
            "out to have one made)"
        )
    return token


def new_token() -> str:
    """Return a fresh random token (32 URL-safe characters)."""
    return secrets.token_urlsafe(24)


def token_from(
    token: str | None = None,
    file: str | os.PathLike[str] | None = None,
    environ: MutableMapping[str, str] | None = None,
) -> str | None:
    """Return the token given: on the command line, in a file, or in ``RTCORR_TOKEN``.

    Parameters
    ----------
    token : str, optional
        Given as is (``--token``; visible to other users in ``ps``).
    file : path, optional
        A file holding it (``--token-file``), its surrounding white space ignored.
    environ : mapping, optional
        Where ``RTCORR_TOKEN`` is looked up (`os.environ`).

    Returns
    -------
    str or None
        The first given, checked (`check_token`); None when none is.

    Raises
    ------
    GuiError
        When more than one way is used, the file cannot be read, or the token is too short.
    """
    environ = os.environ if environ is None else environ
    if token is not None and file is not None:
        raise GuiError("give the token with --token or --token-file, not both")
    if token is not None:
        return check_token(token, "--token")
    if file is not None:
        try:
            text = Path(file).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as error:
            raise GuiError(f"cannot read the token file {os.fspath(file)!r}: {error}") from None
        return check_token(text.strip(), f"the token in {os.fspath(file)!r}")
    if TOKEN_VARIABLE in environ:
        return check_token(environ[TOKEN_VARIABLE], TOKEN_VARIABLE)
    return None


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``host[:port]`` or ``[v6][:port]`` → (lower-case host, port); None if malformed."""
    try:
        parts = urlsplit(f"//{value}")
        host, port = parts.hostname, parts.port
    except ValueError:
        return None
    if not host or parts.username is not None or parts.path or parts.query:
        return None
    return host.lower(), port


async def send_problem(
    send: Send, status: int, detail: str, headers: Iterable[tuple[bytes, bytes]] = ()
) -> None:
    """Answer an HTTP request with ``{"detail": detail}`` before any route has run."""
    body = json.dumps({"detail": detail}).encode()
    start = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        *headers,
    ]
    await send({"type": "http.response.start", "status": status, "headers": start})
    await send({"type": "http.response.body", "body": body})


class SiteGuard:
    """ASGI middleware: Host, Origin and media-type checks, security headers on every answer.

    Parameters
    ----------
    app : ASGI app
        The app guarded.
    hosts : iterable of str
        Host names served (`allowed_hosts`).
    any_ip : bool
        Serve any IP address in ``Host`` (a bind other than the loopback); else only
        loopback addresses.
    bodies : callable, optional
        ``bodies(method, path)``: the media types a state-changing request to that path
        may carry, or None for the app's own rule (JSON, but for the config's TOML).
    program : str
        The command whose printed address the refusal of an unknown host points to.
    """

    def __init__(
        self,
        app: App,
        hosts: Iterable[str],
        any_ip: bool = False,
        *,
        bodies: Callable[[str, str], tuple[str, ...] | None] | None = None,
        program: str = "rtcorr gui",
    ) -> None:
        self.app = app
        self.hosts = frozenset(h.lower() for h in hosts)
        self.any_ip = any_ip
        self.bodies = bodies
        self.program = program
        # Host and Origin values seen, judged once (parsing them costs ~50 µs a request).
        self._hosts: dict[str, tuple[str, int | None] | None] = {}
        self._origins: dict[tuple[str, str], bool] = {}

    def _served(self, raw: str) -> tuple[str, int | None] | None:
        """Return the (host, port) of a ``Host`` value if served, else None; remembered."""
        if raw not in self._hosts:
            if len(self._hosts) > _REMEMBERED:
                self._hosts.clear()
            host = _split_host(raw)
            self._hosts[raw] = host if host is not None and self._host_ok(host[0]) else None
        return self._hosts[raw]

    def _host_ok(self, host: str) -> bool:
        if _is_ip(host):
            return self.any_ip or is_loopback(host)
        return host in self.hosts or (host.endswith(".localhost") and "localhost" in self.hosts)

    def _refusal(self, scope: Scope, headers: dict[bytes, str]) -> tuple[int, str] | None:
        raw_host = headers.get(b"host")
        if raw_host is None:
            return 400, "a Host header is required"
        host = self._served(raw_host)
        if host is None:
            return 400, (
                f"this server does not serve the host {raw_host[:60]!r}: open it by the "
                f"address {self.program} printed (a reverse proxy's name must be allowed "
                "with --allow-host)"
            )
        websocket = scope["type"] == "websocket"
        method = scope.get("method", "GET")
        origin = headers.get(b"origin")
        if origin is not None and not self._same(origin, raw_host, host):
            return 403, f"a request from another site's page ({origin[:60]!r}) is refused"
        if websocket or method in _CHANGES:
            site = headers.get(b"sec-fetch-site", "same-origin")
            if site not in ("same-origin", "none"):
                return 403, f"a request from another site's page (Sec-Fetch-Site: {site[:20]})"
        if not websocket and method in _CHANGES:
            path = scope.get("path", "")
            kind = headers.get(b"content-type")
            if kind is not None and path.startswith("/api/"):
                media = kind.split(";")[0].strip().lower()
                own = None if self.bodies is None else self.bodies(method, path)
                taken = own or _OTHER_BODIES.get((method, path), ("application/json",))
                if media not in taken:
                    return 415, (f"{method} {path} takes {' or '.join(taken)}, not {media[:40]!r}")
        return None

    def _same(self, origin: str, raw_host: str, host: tuple[str, int | None]) -> bool:
        key = (origin, raw_host)
        if key not in self._origins:
            if len(self._origins) > _REMEMBERED:
                self._origins.clear()
            self._origins[key] = self._same_origin(origin, host)
        return self._origins[key]

    @staticmethod
    def _same_origin(origin: str, host: tuple[str, int | None]) -> bool:
        try:
            parts = urlsplit(origin)
            scheme, name, port = parts.scheme, parts.hostname, parts.port
        except ValueError:
            return False
        if scheme not in ("http", "https") or not name:
            return False  # "null": a sandboxed frame, a file, a redirect from elsewhere
        default = 443 if scheme == "https" else 80
        return (name.lower(), port or default) == (host[0], host[1] or default)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Refuse what comes from elsewhere; add the security headers to every answer."""
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {key.lower(): value.decode("latin-1") for key, value in scope["headers"]}
        refused = self._refusal(scope, headers)
        if refused is not None:
            status, why = refused
            if scope["type"] == "websocket":
                # Before the handshake is accepted, a close is answered as HTTP 403.
                await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
                return
            await send_problem(send, status, why, _HEADERS)
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {key.lower() for key, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in _HEADERS if k not in present]
                message["headers"] = [*message.get("headers", []), *extra]
            await send(message)

        await self.app(scope, receive, send_with_headers)
