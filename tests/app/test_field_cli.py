"""``rtcorr field`` as a user types it: the file, the maps, the movie."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
from typer.testing import CliRunner

from rtcorr.app.cli import app
from rtcorr.io.fields import read_field

SOURCE = "synthetic:?motion=strain&exx_rate=0.2&eyy_rate=-0.08&frames=5&size=320x240&noise=0"


def test_field_writes_strains_maps_and_a_movie(tmp_path: Path) -> None:
    out = tmp_path / "field"
    result = CliRunner().invoke(
        app,
        [
            "field",
            SOURCE,
            "--subset",
            "32",
            "--step",
            "16",
            "--out",
            str(out),
            "--workers",
            "1",
            "--maps",
            "0,-1",
            "--movie",
            "exx",
            "--csv",
        ],
    )
    assert result.exit_code == 0, result.output
    field = read_field(out)
    assert len(field) == 5
    strain = 0.2 * 4 / 100  # exx_rate × the time of the last frame
    assert abs(np.nanmean(field.exx[-1]) / (strain + strain**2 / 2) - 1) < 0.02
    assert abs(np.nanmean(field.exx[0])) < 1e-6
    assert (out / "map_frame_000000.png").stat().st_size > 1000
    assert (out / "map_frame_000004.png").stat().st_size > 1000
    with av.open(str(out / "exx.mp4")) as movie:
        assert sum(1 for _ in movie.decode(video=0)) == 5
    assert (out / "field.csv").read_text().startswith("frame,time_s,x,y,u,v")


def test_field_refuses_bad_settings(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app, ["field", SOURCE, "--subset", "32", "--step", "0", "--out", str(tmp_path / "f")]
    )
    assert result.exit_code == 2
    assert "step" in result.output
