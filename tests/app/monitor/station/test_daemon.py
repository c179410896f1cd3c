"""``rtcorr station daemon`` and ``install-systemd``: the schedule, sd_notify, the units.

The daemon runs for real in a subprocess against a real server (`start_monitor`'s), with a
real unix datagram socket as ``NOTIFY_SOCKET`` and a SIGTERM to stop it; the schedule's
clock jumps run the daemon's loop on fake clocks; the units are checked with
``systemd-analyze verify`` where it exists, and read with `configparser` always.
"""

from __future__ import annotations

import configparser
import datetime
import io
import itertools
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zoneinfo
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from rtcorr.app.cli import app
from rtcorr.app.monitor.station import daemon as station_daemon
from rtcorr.app.monitor.station import systemd
from rtcorr.app.monitor.station.config import StationConfigError, load_config, parse_every
from rtcorr.app.monitor.station.daemon import Every, Notifier, Times, daemon, next_time

UTC = datetime.UTC
T = datetime.time


def write_config(folder: Path, extra: str = "", url: str = "http://127.0.0.1:9") -> Path:
    # As test_station.py writes it, with a schedule.
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "station.toml"
    path.write_text(
        f'[station]\nname = "massif-1"\noutbox = "outbox"\n'
        f'[server]\nurl = "{url}"\ntoken = "t0ken"\nattempts = 2\nbackoff_s = 0.05\n'
        '[camera]\nsource = "synthetic:?frames=2&size=640x480"\nshots = 2\n'
        f"{extra}"
    )
    return path


# -- the configuration -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("1h", 3600),
        ("30min", 1800),
        ("15m", 900),
        ("2h", 7200),
        ("1d", 86400),
        ("2s", 2),
        ("90 seconds", 90),
        ("1.5h", 5400),
        (90, 90),
        (2.5, 2.5),
    ],
)
def test_every_parses(text: str | float, seconds: float) -> None:
    assert parse_every(text) == seconds


def test_schedule_and_outbox_keys_load(tmp_path: Path) -> None:
    config = load_config(
        write_config(
            tmp_path,
            '[schedule]\ntimes = ["18:00", "06:00"]\n',
        ).parent.joinpath("station.toml")
    )
    assert config.times == (T(6, 0), T(18, 0))
    assert config.every_s is None
    assert config.scheduled
    path = tmp_path / "b" / "station.toml"
    write_config(path.parent, '[schedule]\nevery = "30min"\n')
    text = path.read_text().replace('outbox = "outbox"\n', 'outbox = "o"\nmax_outbox_mb = 500\n')
    path.write_text(text.replace("max_outbox_mb = 500\n", "max_outbox_mb = 500\nkeep_days = 7.5\n"))
    config = load_config(path)
    assert (config.every_s, config.max_outbox_mb, config.keep_days) == (1800.0, 500.0, 7.5)
    plain = load_config(write_config(tmp_path / "c"))
    assert not plain.scheduled
    assert plain.max_outbox_mb is None
    assert plain.keep_days is None


@pytest.mark.parametrize(
    ("extra", "reason"),
    [
        ("", "[schedule] is missing"),
        ("[schedule]\n", "one of them"),
        ('[schedule]\nevery = "1h"\ntimes = ["06:00"]\n', "one of them"),
        ('[schedule]\nevery = "fast"\n', "is not a duration"),
        ('[schedule]\nevery = "90"\n', "is not a duration"),
        ('[schedule]\nevery = "0.5s"\n', "1 second or more"),
        ("[schedule]\nevery = 0\n", "1 second or more"),
        ("[schedule]\nevery = true\n", "is not a string or integer or number"),
        ("[schedule]\ntimes = []\n", "is empty"),
        ('[schedule]\ntimes = "06:00"\n', "is not a list"),
        ('[schedule]\ntimes = ["25:00"]\n', "is not a time of day"),
        ('[schedule]\ntimes = ["6h"]\n', "is not a time of day"),
        ('[schedule]\ntimes = ["06:00", "06:00"]\n', "is there twice"),
        ('[schedule]\nat = "06:00"\n', "unknown key [schedule] at"),
    ],
)
def test_bad_schedule_exits_2_with_the_reason(tmp_path: Path, extra: str, reason: str) -> None:
    config = write_config(tmp_path, extra)
    for command in (["daemon"], ["install-systemd", "--folder", str(tmp_path / "units")]):
        result = CliRunner().invoke(app, ["station", *command, "--config", str(config)])
        assert result.exit_code == 2, (command, result.output)
        assert reason in result.output, (command, result.output)
    assert not (tmp_path / "units").exists()


@pytest.mark.parametrize(
    ("key", "value", "reason"),
    [
        ("max_outbox_mb", "0", "must be positive"),
        ("max_outbox_mb", "-5", "must be positive"),
        ("keep_days", '"30"', "is not a integer or number"),
        ("keep_days", "0", "must be positive"),
    ],
)
def test_bad_outbox_keys(tmp_path: Path, key: str, value: str, reason: str) -> None:
    path = write_config(tmp_path)
    path.write_text(
        path.read_text().replace('outbox = "outbox"\n', f'outbox = "o"\n{key} = {value}\n')
    )
    with pytest.raises(StationConfigError, match=f"station\\] {key}.*{reason}"):
        load_config(path)


def test_daemon_without_a_source_exits_2(tmp_path: Path) -> None:
    path = write_config(tmp_path, '[schedule]\nevery = "1h"\n')
    path.write_text(
        path.read_text().replace(
            '[camera]\nsource = "synthetic:?frames=2&size=640x480"\nshots = 2\n', ""
        )
    )
    out = io.StringIO()
    assert daemon(path, out) == 2
    assert "[camera] source is missing" in out.getvalue()


# -- the schedule ------------------------------------------------------------------------


def test_next_time_utc_and_daylight_saving() -> None:
    times = [T(6, 0), T(18, 0)]
    at = datetime.datetime(2026, 3, 1, 5, 0, tzinfo=UTC)
    assert next_time(times, at, UTC) == datetime.datetime(2026, 3, 1, 6, 0, tzinfo=UTC)
    # Strictly after: a time is never "next" to itself (no double run at the same instant).
    six = datetime.datetime(2026, 3, 1, 6, 0, tzinfo=UTC)
    assert next_time(times, six, UTC) == datetime.datetime(2026, 3, 1, 18, 0, tzinfo=UTC)
    evening = datetime.datetime(2026, 3, 1, 19, 0, tzinfo=UTC)
    assert next_time(times, evening, UTC) == datetime.datetime(2026, 3, 2, 6, 0, tzinfo=UTC)
    # Local time: 06:00 in Zurich is 05:00 UTC in winter, 04:00 UTC from 29 March 2026.
    zurich = zoneinfo.ZoneInfo("Europe/Zurich")
    winter = next_time([T(6, 0)], datetime.datetime(2026, 3, 27, 12, 0, tzinfo=UTC), zurich)
    summer = next_time([T(6, 0)], winter, zurich)
    assert winter.astimezone(UTC).hour == 5
    assert summer.astimezone(UTC).hour == 4
    assert summer.astimezone(UTC) - winter.astimezone(UTC) == datetime.timedelta(hours=23)


class FakeClocks:
    """A monotonic and a wall clock that `sleep` and the sessions move, with scripted jumps."""

    def __init__(self, wall: datetime.datetime, session_s: float = 120.0) -> None:
        self.mono = 0.0
        self.wall = wall
        self.session_s = session_s
        self.jumps: list[tuple[float, datetime.timedelta]] = []  # (at mono, wall jump)
        self.runs: list[tuple[float, datetime.datetime]] = []
        self.stop = threading.Event()
        self.until = 0.0
        self.sleeps = 0

    def advance(self, seconds: float) -> None:
        self.mono += seconds
        self.wall += datetime.timedelta(seconds=seconds)
        while self.jumps and self.mono >= self.jumps[0][0]:
            self.wall += self.jumps.pop(0)[1]
        if self.mono >= self.until:
            self.stop.set()

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.advance(seconds)

    def run(self, config: Any, stdout: Any) -> int:
        self.runs.append((self.mono, self.wall))
        self.advance(self.session_s)
        if len(self.runs) == 2:
            raise RuntimeError("a session that raises: the loop goes on")
        return 0

    def daemon(self, config: Path, until: float) -> str:
        self.until = until
        out = io.StringIO()
        code = daemon(
            config,
            out,
            stop=self.stop,
            sleep=self.sleep,
            clock=lambda: self.mono,
            wall=lambda: self.wall,
            run=self.run,
            environ={},
        )
        assert code == 0
        return out.getvalue()


def local(*args: int) -> datetime.datetime:
    # The daemon reads [schedule] times in the system's zone: so do the fake wall clocks.
    return datetime.datetime(*args).astimezone()  # type: ignore[arg-type]


def test_daemon_times_with_clock_jumps(tmp_path: Path) -> None:
    config = write_config(tmp_path, '[schedule]\ntimes = ["06:00", "18:00"]\n')
    clocks = FakeClocks(local(2026, 3, 2, 5, 0))
    hour = datetime.timedelta(hours=1)
    clocks.jumps = [
        (3600 + 600, -hour),  # 06:12 back to 05:12, after the first session: no rerun
        (15 * 3600, 30 * hour),  # 19:00 forward to 01:00 two days on: one session, no storm
    ]
    out = clocks.daemon(config, until=2 * 86400)
    walls = [wall.replace(tzinfo=None) for _, wall in clocks.runs]
    assert walls[0] == datetime.datetime(2026, 3, 2, 6, 0)
    # 06:00 came again after the jump back: skipped, not run twice; no storm after the
    # jump forward over 18:00, 06:00 and 18:00: one session at once, then on schedule.
    assert walls[1] == datetime.datetime(2026, 3, 2, 18, 0)
    assert walls[2] == datetime.datetime(2026, 3, 4, 1, 0)
    # Then on schedule again: a clock set forwards does not make the next time a repeat.
    assert walls[3:] == [
        datetime.datetime(2026, 3, 4, 6, 0),
        datetime.datetime(2026, 3, 4, 18, 0),
        datetime.datetime(2026, 3, 5, 6, 0),
    ]
    assert "1 times skipped" in out
    assert "raised" in out
    assert "RuntimeError" in out
    monos = [mono for mono, _ in clocks.runs]
    # No storm: the session after the jump forwards came an hour (real time) after the last.
    assert all(b - a >= 3000 for a, b in itertools.pairwise(monos))
    # The waits were slices of at most a minute, not a busy loop.
    assert clocks.sleeps < 2 * 86400 / 60 * 1.1


def test_daemon_every_ignores_the_wall_clock(tmp_path: Path) -> None:
    config = write_config(tmp_path, '[schedule]\nevery = "1h"\n')
    clocks = FakeClocks(local(2026, 3, 2, 5, 0))
    day = datetime.timedelta(days=1)
    clocks.jumps = [(1800, -day), (5000, 2 * day)]
    out = clocks.daemon(config, until=5 * 3600)
    assert [mono for mono, _ in clocks.runs] == [0, 3600, 7200, 10800, 14400]
    # A session longer than the interval: the slots it covered are one session after it.
    clocks = FakeClocks(local(2026, 3, 2, 5, 0), session_s=2.5 * 3600)
    clocks.daemon(config, until=8 * 3600)
    assert [mono for mono, _ in clocks.runs] == [0, 2.5 * 3600, 5 * 3600, 7.5 * 3600]
    assert "sessions every 3600 s (monotonic clock)" in out


def test_times_guard_and_every_units() -> None:
    start = datetime.datetime(2026, 3, 2, 5, 0, tzinfo=UTC)
    schedule = Times([T(6, 0), T(18, 0)], start, UTC)
    assert schedule.guard_s == 6 * 3600
    assert Times([T(23, 50), T(0, 10)], start, UTC).guard_s == 10 * 60
    assert not schedule.due(0, start)
    assert schedule.wait_s(0, start) == 3600
    six = start + datetime.timedelta(hours=1)
    assert schedule.due(3600, six)
    assert not schedule.due(3601, six)
    every = Every(60)
    assert every.due(10, start)
    assert not every.due(69, start)
    assert every.due(70, start)


# -- sd_notify and a real run ------------------------------------------------------------


def test_notifier_abstract_address_and_watchdog_pid() -> None:
    notifier = Notifier({"NOTIFY_SOCKET": "@rtcorr-test", "WATCHDOG_USEC": "2000000"})
    assert notifier.address == "\0rtcorr-test"
    assert notifier.watchdog_s == 2.0
    other = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None  # meant for another process
    Notifier({}).send("READY=1")  # no socket: nothing, no error


def test_daemon_runs_sessions_notifies_and_stops_on_sigterm(tmp_path: Path, monitor: Any) -> None:
    pytest.importorskip("sqlalchemy", reason="the monitoring server needs the 'server' extra")
    from sqlalchemy import select

    from rtcorr.app.monitor.server.schema import images, logs

    def stored(table: Any) -> int:
        with monitor.context.db.begin() as connection:
            return len(list(connection.execute(select(table.c.sha256))))

    config = write_config(tmp_path / "station", '[schedule]\nevery = "2s"\n', monitor.url)
    config.write_text(config.read_text().replace("t0ken", monitor.station_token))
    address = tmp_path / "notify.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(address))
    listener.settimeout(0.5)
    messages: list[str] = []

    def receive_until(condition: Any, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while not condition() and time.monotonic() < deadline:
            try:
                messages.extend(listener.recv(4096).decode().splitlines())
            except TimeoutError:
                continue

    environment = {**os.environ, "NOTIFY_SOCKET": str(address), "WATCHDOG_USEC": "400000"}
    environment.pop("WATCHDOG_PID", None)
    process = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from rtcorr.app.cli import main; main()",
            "station",
            "daemon",
            "--config",
            str(config),
        ],
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        receive_until(
            lambda: (
                len([m for m in messages if "exit 0" in m]) >= 2
                and messages.count("WATCHDOG=1") >= 3
            ),
            20,
        )
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=15)
        receive_until(lambda: "STOPPING=1" in messages, 2)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        listener.close()
    assert process.returncode == 0, output
    assert messages[0] == "READY=1", messages
    assert messages.count("WATCHDOG=1") >= 3, messages
    assert len([m for m in messages if m.startswith("STATUS=session") and "exit 0" in m]) >= 2
    assert messages[-2:] == ["STOPPING=1", messages[-1]]
    assert messages[-1].startswith("STATUS=stopped")
    assert "daemon: stopped after" in output
    # Each session delivered its health log to the server, and its two frames (the same
    # two synthetic frames each time: the server keeps one of each).
    sessions = len([m for m in messages if m.startswith("STATUS=session") and "exit " in m])
    assert stored(images) == 2
    assert stored(logs) == sessions


# -- the units ---------------------------------------------------------------------------


def read_unit(path: Path) -> configparser.RawConfigParser:
    parser = configparser.RawConfigParser(strict=False, delimiters=("=",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys keep their case
    parser.read_string(path.read_text())
    return parser


def rtcorr_executable() -> str:
    return str(Path(sys.executable).with_name("rtcorr"))


@pytest.mark.parametrize(
    ("schedule", "timer_keys"),
    [
        ('times = ["06:00", "18:30"]', ["*-*-* 06:00:00", "*-*-* 18:30:00"]),
        ('every = "1h"', ["3600s"]),
    ],
)
def test_install_systemd_writes_three_units(
    tmp_path: Path, schedule: str, timer_keys: list[str]
) -> None:
    config = write_config(tmp_path / "etc", f"[schedule]\n{schedule}\n")
    folder = tmp_path / "units"
    result = CliRunner().invoke(
        app,
        [
            "station",
            "install-systemd",
            "--config",
            str(config),
            "--folder",
            str(folder),
            "--user",
            "rtcorr",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "systemctl daemon-reload; systemctl enable --now rtcorr-station.timer" in result.output
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [systemd.SERVICE, systemd.TIMER, systemd.DAEMON]
    )
    service = read_unit(folder / systemd.SERVICE)["Service"]
    assert service["Type"] == "oneshot"
    assert service["User"] == "rtcorr"
    assert service["ExecStart"].endswith(f"station run --config {config.resolve()}")
    assert service["SuccessExitStatus"] == "3"
    timer_text = (folder / systemd.TIMER).read_text()
    timer = read_unit(folder / systemd.TIMER)["Timer"]
    assert timer["Persistent"] == "true"
    assert timer["Unit"] == systemd.SERVICE
    if schedule.startswith("times"):
        assert [f"OnCalendar={k}" for k in timer_keys] == [
            line for line in timer_text.splitlines() if line.startswith("OnCalendar=")
        ]
    else:
        assert timer["OnUnitActiveSec"] == "3600s"
        assert timer["OnBootSec"] == "1min"
        assert "OnCalendar" not in timer
    assert read_unit(folder / systemd.TIMER)["Install"]["WantedBy"] == "timers.target"
    unit = read_unit(folder / systemd.DAEMON)["Service"]
    assert unit["Type"] == "notify"
    assert unit["Restart"] == "on-failure"
    assert unit["WatchdogSec"] == str(systemd.WATCHDOG_S)
    assert unit["User"] == "rtcorr"
    assert unit["ExecStart"].endswith(f"station daemon --config {config.resolve()}")


def test_units_quote_a_path_with_a_space(tmp_path: Path) -> None:
    config = write_config(tmp_path / "my station", '[schedule]\nevery = "15m"\n')
    written = systemd.install_systemd(config, tmp_path / "u", user=None, executable="/opt/rt corr")
    text = written[0].read_text()
    assert f'ExecStart="/opt/rt corr" station run --config "{config.resolve()}"' in text
    assert "User=" not in text


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze is not installed: the units are checked with configparser only",
)
@pytest.mark.parametrize("schedule", ['times = ["06:00", "18:00"]', 'every = "2h"'])
def test_units_pass_systemd_analyze_verify(tmp_path: Path, schedule: str) -> None:
    config = write_config(tmp_path / "etc", f"[schedule]\n{schedule}\n")
    paths = systemd.install_systemd(
        config, tmp_path / "units", user=None, executable=rtcorr_executable()
    )
    result = subprocess.run(
        ["systemd-analyze", "verify", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # Warnings of the units written (not of the system's own units) are mistakes too.
    mine = [line for line in result.stderr.splitlines() if "rtcorr-station" in line]
    assert not mine, result.stderr


def test_slice_is_short_enough_for_a_clock_set_forwards() -> None:
    assert station_daemon.SLICE_S <= 60
