"""The command line, run as a user runs it."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rtcorr import __version__
from rtcorr.app.cli import app


def test_demo_measures_the_specimen_against_the_truth() -> None:
    result = CliRunner().invoke(app, ["demo", "--frames", "30", "--every", "10"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].startswith("Simulated specimen 640 × 480 px")
    assert lines[1].split() == ["frame", "time_s", "true_v", "p1_v", "p2_v", "error", "e1_ext"]
    assert [line.split()[0] for line in lines[2:5]] == ["0", "10", "20"]
    rms = float(re.search(r"RMS error of v: ([0-9.]+) px", result.output).group(1))
    assert rms < 0.01


def test_demo_refuses_bad_options() -> None:
    result = CliRunner().invoke(app, ["demo", "--subset", "4"])
    assert result.exit_code != 0
    assert "subset" in result.output


def test_the_installed_command_runs() -> None:
    beside = Path(sys.executable).with_name("rtcorr")
    executable = str(beside) if beside.exists() else shutil.which("rtcorr")
    if executable is None:
        pytest.skip("the rtcorr command is not installed: run `make install`")
    done = subprocess.run(
        [executable, "version"], capture_output=True, text=True, check=True, timeout=60
    )
    assert done.stdout.strip() == __version__
