"""``rtcorr measure``: a whole measurement from the command line.

It builds the configuration (a TOML file and/or inline options), opens the source, runs a
:class:`~rtcorr.app.session.Session` with a progress display, stops cleanly on Ctrl-C or
SIGTERM, then prints a summary table and draws ``plot.png`` in the results folder.
"""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from rtcorr.app.report import Progress, plot_results, summary_lines
from rtcorr.app.session import Limits, Session
from rtcorr.core.errors import RtcorrError
from rtcorr.io.config import load_config, merge, parse_extensometer, parse_point
from rtcorr.io.recorders import read_results
from rtcorr.io.sources import open_source

__all__ = ["run_measure"]


def run_measure(
    source: str,
    *,
    config: Path | None = None,
    out: Path = Path("results"),
    points: Sequence[str] = (),
    extensometers: Sequence[str] = (),
    reference_point: str | None = None,
    subset: int | None = None,
    upsample: int | None = None,
    mode: str | None = None,
    px_per_mm: float | None = None,
    frames: int | None = None,
    duration: float | None = None,
    rate: float | None = None,
    fps: float | None = None,
    save_frames: bool = False,
    realtime: bool = False,
    plot: bool = True,
) -> int:
    """Run ``rtcorr measure``; return the exit code (0 done, 2 bad input, 130 interrupted).

    Parameters are those of the command; see ``rtcorr measure --help``.
    """
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    logger = logging.getLogger("rtcorr")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        return _run(
            source,
            config=config,
            out=out,
            points=points,
            extensometers=extensometers,
            reference_point=reference_point,
            subset=subset,
            upsample=upsample,
            mode=mode,
            px_per_mm=px_per_mm,
            frames=frames,
            duration=duration,
            rate=rate,
            fps=fps,
            save_frames=save_frames,
            realtime=realtime,
            plot=plot,
        )
    finally:
        logger.removeHandler(handler)


def _run(
    source: str,
    *,
    config: Path | None,
    out: Path,
    points: Sequence[str],
    extensometers: Sequence[str],
    reference_point: str | None,
    subset: int | None,
    upsample: int | None,
    mode: str | None,
    px_per_mm: float | None,
    frames: int | None,
    duration: float | None,
    rate: float | None,
    fps: float | None,
    save_frames: bool,
    realtime: bool,
    plot: bool,
) -> int:
    try:
        settings = merge(
            load_config(config) if config is not None else None,
            points=tuple(parse_point(text) for text in points),
            extensometers=tuple(parse_extensometer(text) for text in extensometers),
            reference_point=reference_point,
            subset=subset,
            upsample=upsample,
            mode=mode,
            px_per_mm=px_per_mm,
        )
        if not settings.points:
            raise RtcorrError(
                "no points to measure: give --point NAME=X,Y (repeatable) or a --config file"
            )
        limits = Limits(frames=frames, duration=duration, rate=rate)
        opened = open_source(source) if fps is None else open_source(source, fps=fps)
    except (RtcorrError, OSError) as error:
        sys.stderr.write(f"rtcorr measure: {error}\n")
        return 2
    progress = Progress()
    session = Session(
        opened,
        settings,
        out,
        limits=limits,
        save_frames=save_frames,
        paced=realtime,
        listeners=[progress],
    )

    def stop(signum: int, _frame: FrameType | None) -> None:
        session.stop()

    previous: dict[int, Any] = {}
    for number in (signal.SIGINT, signal.SIGTERM):
        previous[number] = signal.signal(number, stop)
    try:
        summary = session.run()
    except (RtcorrError, OSError) as error:
        sys.stderr.write(f"rtcorr measure: {error}\n")
        return 2
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        progress.finish()
    results = read_results(summary.folder)
    for line in summary_lines(summary, results):
        sys.stdout.write(line + "\n")
    if plot and len(results):
        try:
            path = plot_results(results, summary.folder / "plot.png")
            sys.stdout.write(f"plot: {path}\n")
        except ImportError as error:
            sys.stderr.write(f"rtcorr measure: no plot: {error}\n")
    return 130 if summary.status == "interrupted" else 0
