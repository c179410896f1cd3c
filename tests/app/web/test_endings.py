"""Nothing lost, nothing misreported: every START ends in a folder that says how it ended."""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from rtcorr.app.web.controller import Controller
from rtcorr.io.recorders import read_results
from rtcorr.io.sources import FrameSource, open_source

STREAM = "synthetic:?motion=translation&velocity_u=4&size=320x240&fps=25&noise=0.5"


def _wait(predicate, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _meta(folder: str | Path) -> dict:
    return json.loads((Path(folder) / "meta.json").read_text())


@pytest.fixture
def controller(tmp_path: Path):
    with Controller(STREAM, out=tmp_path) as made:
        made.wait_for_frame()
        made.add_point(160, 120)
        yield made


@pytest.fixture
def http(web_extra: None, controller: Controller):
    import httpx

    from rtcorr.app.web.server import LiveServer

    with (
        LiveServer(controller, port=0) as server,
        httpx.Client(base_url=server.url, timeout=60) as client,
    ):
        yield client


def test_twenty_quick_start_stops_each_leave_a_complete_folder(http, tmp_path: Path) -> None:
    # STOP at once after START: the measuring process had not its first frame yet, and 6
    # in 20 failed with "holds no readable frame", no folder, while STOP answered 200.
    answers = []
    for _ in range(20):
        started = http.post("/api/measurement/start")
        assert started.status_code == 201, started.text
        stopped = http.post("/api/measurement/stop")
        assert stopped.status_code == 200, stopped.text
        answers.append(stopped.json())
    assert [a["state"] for a in answers] == ["idle"] * 20
    folders = {a["folder"] for a in answers}
    assert len(folders) == 20
    for folder in folders:
        meta = _meta(folder)
        assert meta["status"] == "complete", meta
        assert meta["frames"] >= 1
        assert len(read_results(folder)) == meta["frames"]
    assert len(list((tmp_path / "default").iterdir())) == 20


def test_stop_says_closing_until_the_folder_is_complete(
    http, controller: Controller, monkeypatch: pytest.MonkeyPatch
) -> None:
    from rtcorr.app.web import controller as module

    assert http.post("/api/measurement/start").status_code == 201
    _wait(lambda: controller.progress()[1] >= 3)
    monkeypatch.setattr(module, "STOP_WAIT", 0.0)
    stopped = http.post("/api/measurement/stop")
    if stopped.json()["state"] != "idle":  # the process was quicker than the answer
        assert stopped.status_code == 202
        assert stopped.json()["state"] == "closing"
    _wait(lambda: http.get("/api/measurement").json()["state"] == "idle")
    status = http.get("/api/measurement").json()
    assert status["status"] == "complete"
    assert _meta(status["folder"])["status"] == "complete"


def test_stop_answers_closing_not_measuring(controller: Controller) -> None:
    controller.start_measurement()
    _wait(lambda: controller.progress()[1] >= 3)
    answer = controller.stop_measurement(wait=0.0)
    assert answer["state"] in ("closing", "idle")
    assert answer["state"] != "measuring"
    _wait(lambda: controller.measurement_status()["state"] == "idle")
    assert _meta(controller.measurement_status()["folder"])["status"] == "complete"


def test_a_killed_measuring_process_is_recorded_as_failed(controller: Controller) -> None:
    status = controller.start_measurement()
    _wait(lambda: controller.progress()[1] >= 5)
    os.kill(status["pid"], signal.SIGKILL)
    _wait(lambda: controller.measurement_status()["state"] == "idle")
    status = controller.measurement_status()
    assert status["status"] == "failed"
    assert "exit code -9" in status["error"]
    meta = _meta(status["folder"])
    assert meta["status"] == "failed"  # not "running" for ever
    assert "exit code -9" in meta["error"]
    assert meta["frames"] == len(read_results(status["folder"])) >= 5
    assert "finished" in meta


class _Failing(FrameSource):
    """A camera that fails (the cable pulled) after some frames."""

    format_name = "failing-camera"

    def __init__(self, frames: int, readable: int | None = None) -> None:
        self._inner = open_source("synthetic:?motion=translation&u=0.5&size=320x240&fps=50")
        self._source = "camera:failing"
        self._shape = self._inner.shape
        self._dtype = self._inner.dtype
        self._frame_rate = 50.0
        self._extra = {}
        self.frames = frames
        self.readable = readable

    @classmethod
    def probe(cls, source: str) -> str | None:
        return "made in the test"

    def __iter__(self):
        for k, frame in enumerate(self._inner):
            if k >= self.frames:
                raise OSError("the camera's cable is out")
            time.sleep(0.02)
            if self.readable is not None and k >= self.readable:
                frame = frame.__class__(frame.index, frame.time, None, error="no image")
            yield frame


def test_a_stream_that_fails_ends_failed_with_its_error(tmp_path: Path) -> None:
    with Controller(_Failing(frames=60), out=tmp_path) as controller:
        controller.wait_for_frame()
        controller.add_point(160, 120)
        controller.start_measurement()
        _wait(lambda: controller.measurement_status()["state"] == "idle", timeout=60)
        status = controller.measurement_status()
    assert status["status"] == "failed"
    assert "cable is out" in status["error"]
    meta = _meta(status["folder"])
    assert meta["status"] == "failed"
    assert "OSError: the camera's cable is out" in meta["error"]
    assert meta["frames"] >= 1


def test_a_measurement_with_no_readable_frame_still_gets_a_folder(tmp_path: Path) -> None:
    # The live view has its frame, but every frame the measurement gets is unreadable:
    # START was answered 201, so a folder says why it failed.
    with Controller(_Failing(frames=10**6, readable=1), out=tmp_path) as controller:
        controller.wait_for_frame()
        controller.add_point(160, 120)
        controller.start_measurement()
        time.sleep(0.5)
        answer = controller.stop_measurement(wait=5.0)
        _wait(lambda: controller.measurement_status()["state"] == "idle")
        status = controller.measurement_status()
    assert answer["state"] in ("closing", "idle")
    assert status["status"] == "failed"
    assert "no readable frame" in status["error"]
    meta = _meta(status["folder"])
    assert meta["status"] == "failed"
    assert "no readable frame" in meta["error"]
    assert meta["frames"] == 0
    assert meta["config"]["points"][0]["name"] == "p1"


def test_unreadable_frames_are_counted_in_meta(tmp_path: Path) -> None:
    tifffile = pytest.importorskip("tifffile")
    source = open_source("synthetic:?motion=translation&velocity_u=2&size=320x240&frames=40")
    folder = tmp_path / "images"
    folder.mkdir()
    broken = {5, 6, 20, 33}
    for frame in source:
        path = folder / f"frame{frame.index:03d}.tif"
        if frame.index in broken:
            path.write_bytes(b"not a TIFF")  # as a file removed under the measurement
        else:
            tifffile.imwrite(path, frame.image)
    with Controller(str(folder), out=tmp_path / "out") as controller:
        controller.wait_for_frame()
        controller.add_point(160, 120)
        controller.start_measurement()
        _wait(lambda: controller.measurement_status()["state"] == "idle", timeout=60)
        status = controller.measurement_status()
    meta = _meta(status["folder"])
    assert meta["status"] == "complete"
    assert meta["frames"] == 40
    results = read_results(status["folder"])
    nan_rows = int(np.sum(~np.isfinite(results["p1_u"])))
    assert meta["unreadable_frames"] == len(broken) == nan_rows
    assert status["unreadable"] == len(broken)
    assert all(math.isnan(results["p1_u"][k]) for k in broken)
