"""``rtcorr gui``: open the source, start the controller, serve the page, open a browser."""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import sys
import threading
import webbrowser
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from rtcorr.app.web.controller import DEFAULT_SOURCE, Controller, GuiError, Settings
from rtcorr.core.errors import RtcorrError

__all__ = ["run_gui"]


def _graphical() -> bool:
    """Return True where a browser window can open.

    Without a display, Python's `webbrowser` falls back to console browsers (lynx, w3m)
    that would take over the terminal `rtcorr gui` reports in.
    """
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """Take SIGTERM (a service manager's stop) as Ctrl-C: the measurement ends properly.

    uvicorn stops serving on SIGTERM, then raises it again for the handler it found:
    without this one, the default would end the process before the running measurement's
    ``meta.json`` records its end.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_gui(
    source: str | None = None,
    *,
    host: str = "127.0.0.1",
    port: int = 8765,
    token: str | None = None,
    open_browser: bool = True,
    out: str | Path = "rtcorr-data",
    project: str = "default",
    config: str | Path | None = None,
    stream: IO[str] | None = None,
) -> int:
    """Run the live measurement app until Ctrl-C.

    Parameters
    ----------
    source : str, optional
        What to look at (see ``rtcorr measure``); the simulated specimen by default.
    host, port : str, int
        Where to listen; port 0 takes any free port. Any other address than the loopback
        requires a token.
    token : str, optional
        The token every request must carry; one is made and printed when the address is
        not the loopback and none is given.
    open_browser : bool, optional
        Open the page in the default browser, where there is one.
    out : path, optional
        Where projects are kept.
    project : str, optional
        The project to start in.
    config : path, optional
        A TOML config to start with.
    stream : file, optional
        Where the address and messages go (standard output).

    Returns
    -------
    int
        0 after Ctrl-C or SIGTERM (a running measurement is ended first); 2 for bad
        input, with the reason on standard error.
    """
    from rtcorr.app.web.server import is_loopback, serve
    from rtcorr.io.config import load_config
    from rtcorr.io.sources.errors import SourceError

    out_stream = stream or sys.stdout
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(18)
    try:
        initial = load_config(config) if config is not None else None
        controller = Controller(
            source or DEFAULT_SOURCE, out=out, config=initial, settings=Settings(project=project)
        )
    except (RtcorrError, SourceError, OSError) as error:
        print(f"rtcorr gui: {error}", file=sys.stderr)
        return 2

    def ready(url: str) -> None:
        print(f"rtcorr gui: {controller.source_info()['description']}", file=out_stream)
        print(f"rtcorr gui: open {url}  (Ctrl-C to quit)", file=out_stream)
        if token:
            print(f"rtcorr gui: token {token}", file=out_stream)
        out_stream.flush()
        if open_browser and _graphical():
            threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()

    with controller, _terminate_as_interrupt():
        try:
            serve(controller, host=host, port=port, token=token, on_ready=ready)
        except GuiError as error:
            print(f"rtcorr gui: {error}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            pass
    status = controller.measurement_status()
    if status.get("folder"):
        print(f"rtcorr gui: last measurement in {status['folder']}", file=out_stream)
    return 0
