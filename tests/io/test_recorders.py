"""Results folders: results.csv, meta.json and frames/ written row by row, and read back."""

from __future__ import annotations

import datetime
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tifffile

import rtcorr
from rtcorr import Extensometer, InvalidInputError, Point, RtcorrError, Tracker
from rtcorr.core.synthetic import Specimen, Translation
from rtcorr.io import recorders
from rtcorr.io.config import MeasurementConfig
from rtcorr.io.recorders import Results, ResultsFormatError, ResultsRecorder, read_results

COLUMNS = ["frame", "time_s", "p1_u", "p1_v", "p1_quality", "p2_u", "p2_v", "p2_quality"]
COLUMNS += ["e1_dx", "e1_dy", "e1_extension", "e1_strain"]


def row(frame: int, value: float = 0.0) -> dict[str, float]:
    data = {name: value + k for k, name in enumerate(COLUMNS)}
    data["frame"] = frame
    return data


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    awkward = [0.1, 1 / 3, -0.0, 1e-300, 5e-324, 1.7976931348623157e308, math.nan, math.inf]
    rows = []
    for frame in range(50):
        values = {name: float(rng.normal() * 10.0 ** rng.integers(-8, 9)) for name in COLUMNS}
        values["frame"] = frame
        values[COLUMNS[2 + frame % (len(COLUMNS) - 2)]] = awkward[frame % len(awkward)]
        rows.append(values)
    rows[3]["p1_u"] = np.float32(0.1)  # NumPy scalars are accepted
    rows[4]["frame"] = np.int64(4)
    rows[5]["p1_v"] = -0.0
    with ResultsRecorder(tmp_path / "out", COLUMNS, {"source": "test"}) as recorder:
        for values in rows:
            recorder.put(values)
        assert recorder.rows == 50
    results = read_results(tmp_path / "out")
    assert isinstance(results, Results)
    assert list(results.columns) == COLUMNS
    assert list(results) == COLUMNS
    assert len(results) == 50
    assert results.frame.dtype == np.int64
    np.testing.assert_array_equal(results.frame, np.arange(50))
    for name in COLUMNS[1:]:
        expected = np.array([float(r[name]) for r in rows])
        assert results[name].dtype == np.float64
        # Bit for bit, NaN included (array_equal with equal_nan compares values exactly).
        np.testing.assert_array_equal(results[name], expected, strict=True)
    assert math.copysign(1.0, results["p1_v"][5]) == -1.0
    assert results.points == ("p1", "p2")
    assert results.extensometers == ("e1",)
    assert results.unit == "px"
    assert results.truncated is False
    assert results.status == "complete"
    np.testing.assert_array_equal(results.time, results["time_s"])
    assert "p1_u" in results
    with pytest.raises(KeyError, match="no column 'p3_u'"):
        results["p3_u"]
    # The file is plain CSV: the header is the columns, NaN is written "nan".
    lines = (recorder.folder / "results.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    assert "nan" in (recorder.folder / "results.csv").read_text()
    assert lines[1].split(",")[0] == "0"


def test_a_tracker_measurement(tmp_path: Path) -> None:
    specimen = Specimen((160, 200), motions=[Translation(u=0.5, v=-0.25)], noise=0.5)
    points = [Point("p1", 60, 80), Point("p2", 140, 80)]
    tracker = Tracker(
        specimen.reference(), points, [Extensometer("e1", "p1", "p2")], subset=32, scale=4.0
    )
    config = MeasurementConfig(subset=32, px_per_mm=4.0, points=tuple(points))
    samples = []
    with ResultsRecorder(
        tmp_path / "out", tracker.columns, {"config": config, "source": "synthetic:"}
    ) as recorder:
        for k in range(3):
            sample = tracker.update(specimen.frame(k), time=k / 100)
            samples.append(sample)
            recorder.put(sample.as_row())
    results = read_results(recorder.folder)
    assert results.unit == "mm"
    assert results.meta["unit"] == "mm"
    assert results.meta["config"] == config.as_dict()
    assert results.points == ("p1", "p2")
    assert results.extensometers == ("e1",)
    for k, sample in enumerate(samples):
        for name, value in sample.as_row().items():
            assert results[name][k] == value


def test_an_existing_folder_is_never_overwritten(tmp_path: Path) -> None:
    base = tmp_path / "deep" / "er" / "out"
    folders = []
    for _ in range(3):
        with ResultsRecorder(base, COLUMNS, {}) as recorder:
            recorder.put(row(0, len(folders)))
        folders.append(recorder.folder)
    assert folders == [base, base.with_name("out-2"), base.with_name("out-3")]
    for k, folder in enumerate(folders):
        assert read_results(folder)["time_s"][0] == k + 1
    # A folder that exists and is empty is not written into either.
    (tmp_path / "empty").mkdir()
    with ResultsRecorder(tmp_path / "empty", COLUMNS, {}) as recorder:
        pass
    assert recorder.folder == tmp_path / "empty-2"
    assert not any((tmp_path / "empty").iterdir())


def test_a_truncated_last_line_is_left_out(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        for frame in range(10):
            recorder.put(row(frame, 0.123456789))
    csv = recorder.folder / "results.csv"
    whole = csv.read_bytes()
    assert whole.endswith(b"\n")
    for cut in (1, 5, len(whole.splitlines()[-1])):
        csv.write_bytes(whole[:-cut])
        results = read_results(recorder.folder)  # no warning: filterwarnings=error
        assert len(results) == 9
        assert results.truncated
        np.testing.assert_array_equal(results.frame, np.arange(9))
    # Zero bytes that a power cut leaves at the end are ignored as well.
    csv.write_bytes(whole[:-7] + b"\0" * 4096)
    assert len(read_results(recorder.folder)) == 9
    csv.write_bytes(whole + b"\0" * 100)
    results = read_results(recorder.folder)
    assert len(results) == 10
    assert not results.truncated
    # A folder with the header only reads as empty columns.
    csv.write_bytes(whole.split(b"\n")[0] + b"\n12,3.4")
    results = read_results(recorder.folder)
    assert len(results) == 0
    assert results.columns["p1_u"].shape == (0,)


def test_meta(tmp_path: Path) -> None:
    meta: dict[str, Any] = {
        "config": MeasurementConfig(points=(Point("p1", 1, 2),)),
        "source": {"kind": "folder", "path": tmp_path / "images", "frames": np.int64(12)},
        "exposure_s": np.float32(0.5),
        "gain": math.nan,
    }
    before = datetime.datetime.now(datetime.UTC)
    recorder = ResultsRecorder(tmp_path / "out", COLUMNS, meta)
    running = json.loads((recorder.folder / "meta.json").read_text())
    assert running["status"] == "running"
    assert running["rtcorr_version"] == rtcorr.__version__
    started = datetime.datetime.fromisoformat(running["started"])
    assert started.utcoffset() == datetime.timedelta(0)
    assert before - datetime.timedelta(seconds=1) <= started <= datetime.datetime.now(datetime.UTC)
    assert running["config"] == meta["config"].as_dict()
    assert running["source"] == {"kind": "folder", "path": str(tmp_path / "images"), "frames": 12}
    assert running["exposure_s"] == 0.5
    assert running["gain"] is None  # strict JSON: no NaN
    assert running["unit"] == "px"
    assert "finished" not in running
    # A crashed measurement reads back with its status still "running".
    recorder.put(row(0))
    assert read_results(recorder.folder).status == "running"
    recorder.put(row(1))
    recorder.close(status="interrupted")
    recorder.close()  # a second close does nothing
    final = json.loads((recorder.folder / "meta.json").read_text())
    assert final["status"] == "interrupted"
    assert final["frames"] == 2
    finished = datetime.datetime.fromisoformat(final["finished"])
    assert started <= finished
    assert final["started"] == running["started"]
    assert not list(recorder.folder.glob(".*"))  # no temporary file is left
    assert recorder.closed
    assert recorder.meta["frames"] == 2


def test_meta_given_values_are_kept(tmp_path: Path) -> None:
    meta = {"rtcorr_version": "9.9", "started": "2020-01-01T00:00:00+00:00", "unit": "mm"}
    with ResultsRecorder(tmp_path / "out", COLUMNS, meta) as recorder:
        pass
    written = json.loads((recorder.folder / "meta.json").read_text())
    assert written["rtcorr_version"] == "9.9"
    assert written["started"] == "2020-01-01T00:00:00+00:00"
    assert read_results(recorder.folder).unit == "mm"
    assert written["frames"] == 0
    assert meta == {"rtcorr_version": "9.9", "started": "2020-01-01T00:00:00+00:00", "unit": "mm"}


def test_context_manager_records_how_it_ended(tmp_path: Path) -> None:
    def measure(recorder: ResultsRecorder, error: BaseException) -> None:
        with recorder:
            recorder.put(row(0))
            raise error

    failed = ResultsRecorder(tmp_path / "a", COLUMNS, {})
    with pytest.raises(ZeroDivisionError):
        measure(failed, ZeroDivisionError("division by zero"))
    meta = read_results(failed.folder).meta
    assert meta["status"] == "failed"
    assert meta["error"] == "ZeroDivisionError: division by zero"
    assert meta["frames"] == 1
    stopped = ResultsRecorder(tmp_path / "b", COLUMNS, {})
    with pytest.raises(KeyboardInterrupt):
        measure(stopped, KeyboardInterrupt())
    assert read_results(stopped.folder).status == "interrupted"


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_frames_are_saved_losslessly(tmp_path: Path, dtype: type) -> None:
    rng = np.random.default_rng(1)
    top = np.iinfo(dtype).max
    images = {}
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}, save_frames=True) as recorder:
        for frame in (0, 1, 42, 1234567):
            image = rng.integers(0, top, (48, 64), endpoint=True).astype(dtype)
            image[0, 0], image[0, 1] = 0, top
            images[frame] = image
            recorder.put(row(frame), image)
        recorder.put(row(7))  # a row without an image
    folder = recorder.folder / "frames"
    names = sorted(p.name for p in folder.iterdir())
    assert names == [
        "frame_000000.tif",
        "frame_000001.tif",
        "frame_000042.tif",
        "frame_1234567.tif",
    ]
    for frame, image in images.items():
        back = tifffile.imread(folder / recorders.FRAME_PATTERN.format(frame=frame))
        assert back.dtype == dtype
        np.testing.assert_array_equal(back, image)
    meta = read_results(recorder.folder).meta
    assert meta["saved_frames"] == {
        "folder": "frames",
        "pattern": "frame_{frame:06d}.tif",
        "count": 4,
    }
    assert len(read_results(recorder.folder)) == 5


def test_images_are_ignored_without_save_frames(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        recorder.put(row(0), np.zeros((8, 8), np.uint8))
    assert not (recorder.folder / "frames").exists()
    assert "saved_frames" not in read_results(recorder.folder).meta


@pytest.mark.parametrize("interval", [0, 0.01, None])
def test_fsync_intervals(tmp_path: Path, interval: float | None) -> None:
    with ResultsRecorder(
        tmp_path / "out", COLUMNS, {}, fsync_interval=interval, save_frames=True
    ) as recorder:
        for frame in range(5):
            recorder.put(row(frame), np.full((4, 4), frame, np.uint8))
            time.sleep(0.005)
        recorder.sync()
    assert len(read_results(recorder.folder)) == 5


def test_a_failed_fsync_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recorder = ResultsRecorder(tmp_path / "out", COLUMNS, {}, fsync_interval=0.01)

    def broken(fd: int) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(recorders.os, "fsync", broken)
    recorder.put(row(0))
    deadline = time.monotonic() + 5
    while recorder._syncer.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(RtcorrError, match=r"could not be made durable: .*Input/output error"):
        recorder.put(row(1))
    with pytest.raises(OSError, match="Input/output error"):
        recorder.close()
    monkeypatch.undo()
    assert read_results(recorder.folder).status == "running"
    assert len(read_results(recorder.folder)) == 1


def test_bad_rows_write_nothing(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}, save_frames=True) as recorder:
        missing = row(0)
        del missing["p2_v"]
        with pytest.raises(InvalidInputError, match=r"lacks the columns \['p2_v'\]"):
            recorder.put(missing)
        with pytest.raises(InvalidInputError, match=r"does not know: \['p3_u'\]"):
            recorder.put({**row(0), "p3_u": 1.0})
        with pytest.raises(InvalidInputError, match="column 'p1_v': 'x' is not a number"):
            recorder.put({**row(0), "p1_v": "x"})
        with pytest.raises(InvalidInputError, match="column 'e1_dx': None is not a number"):
            recorder.put({**row(0), "e1_dx": None})
        for frame in (-1, 1.5, math.nan, "3", True):
            with pytest.raises(InvalidInputError, match="frame must be an integer ≥ 0"):
                recorder.put({**row(0), "frame": frame})
        with pytest.raises(InvalidInputError, match="2-D grey image"):
            recorder.put(row(0), np.zeros((4, 4, 3), np.uint8))
        recorder.put({**row(0), "frame": 2.0})  # an integral float is a frame index
    assert recorder.rows == 1
    results = read_results(recorder.folder)
    np.testing.assert_array_equal(results.frame, [2])
    assert not any((recorder.folder / "frames").iterdir())
    with pytest.raises(RtcorrError, match="is closed"):
        recorder.put(row(1))


@pytest.mark.parametrize(
    ("columns", "message"),
    [
        (["time_s", "p_u"], "must include 'frame'"),
        (["frame", "a,b"], "without commas"),
        (["frame", ""], "non-empty"),
        (["frame", "a", "a"], "column 'a' is given twice"),
    ],
)
def test_bad_columns(tmp_path: Path, columns: list[str], message: str) -> None:
    with pytest.raises(InvalidInputError, match=message):
        ResultsRecorder(tmp_path / "out", columns, {})
    assert not (tmp_path / "out").exists()


def test_bad_arguments(tmp_path: Path) -> None:
    for interval in (-1, math.inf, "1", True):
        with pytest.raises(InvalidInputError, match="fsync_interval must be"):
            ResultsRecorder(tmp_path / "out", COLUMNS, {}, fsync_interval=interval)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"cannot be written to meta\.json"):
        ResultsRecorder(tmp_path / "out", COLUMNS, {"when": object()})
    with pytest.raises(InvalidInputError, match="meta must be a mapping"):
        ResultsRecorder(tmp_path / "out", COLUMNS, [("a", 1)])  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="'px' or 'mm'"):
        ResultsRecorder(tmp_path / "out", COLUMNS, {"unit": "inch"})
    assert not (tmp_path / "out").exists()


def test_read_results_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no results folder at"):
        read_results(tmp_path / "absent")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(FileNotFoundError, match="is a file, not a results folder"):
        read_results(tmp_path / "file.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"holds no results\.csv"):
        read_results(tmp_path / "empty")
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        for frame in range(3):
            recorder.put(row(frame))
    folder = recorder.folder
    assert len(read_results(folder / "results.csv")) == 3  # the file itself is accepted
    csv = folder / "results.csv"
    good = csv.read_text()
    lines = good.splitlines(keepends=True)
    csv.write_text(lines[0] + lines[1] + "1,2,3\n" + lines[3])
    with pytest.raises(ResultsFormatError, match="line 3: 3 fields where the header has 12"):
        read_results(folder)
    fields = lines[1].split(",")
    fields[1] = "abc"
    csv.write_text(lines[0] + ",".join(fields) + lines[2])
    with pytest.raises(ResultsFormatError, match="line 2: 'abc' is not a number"):
        read_results(folder)
    csv.write_text("")
    with pytest.raises(ResultsFormatError, match="has no header line"):
        read_results(folder)
    csv.write_text(good)
    (folder / "meta.json").write_text("{")
    with pytest.raises(ResultsFormatError, match=r"meta\.json is not valid JSON"):
        read_results(folder)
    (folder / "meta.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"holds no meta\.json"):
        read_results(folder)


# -- a real crash: kill -9 in the middle of a measurement -------------------------------

CHILD = textwrap.dedent(
    """
    import os, sys, time

    # Log the start and end of every fsync (line-buffered: it survives the kill).
    log = open(sys.argv[2], "a", buffering=1)
    real_fsync = os.fsync

    def traced_fsync(fd):
        start = time.time()
        real_fsync(fd)
        log.write(f"{start!r} {time.time()!r}\\n")

    os.fsync = traced_fsync

    from rtcorr.io.recorders import ResultsRecorder

    columns = ["frame", "time_s", "p1_u", "p1_v", "p1_quality"]
    recorder = ResultsRecorder(sys.argv[1], columns, {"source": "crash test"})
    print(recorder.folder, flush=True)
    frame, due = 0, time.monotonic()
    while True:  # about 200 rows/s until killed
        recorder.put({"frame": frame, "time_s": time.time(), "p1_u": frame / 100,
                      "p1_v": -frame / 100, "p1_quality": 1.0})
        frame += 1
        due += 0.005
        time.sleep(max(0.0, due - time.monotonic()))
    """
)


@pytest.mark.slow
def test_kill_9_loses_at_most_the_last_second(tmp_path: Path) -> None:
    log = tmp_path / "fsync.log"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path / "out"), str(log)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        folder = Path(child.stdout.readline().strip())  # type: ignore[union-attr]
        time.sleep(2.5)
        assert child.poll() is None, "the recording process ended before it was killed"
        killed = time.time()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:  # pragma: no cover - only when the test itself fails
            child.kill()
            child.wait()
        child.stdout.close()  # type: ignore[union-attr]
    assert child.returncode == -signal.SIGKILL
    results = read_results(folder)
    assert results.status == "running"
    # Rows are contiguous from frame 0, in time order, at about 200 rows/s.
    np.testing.assert_array_equal(results.frame, np.arange(len(results)))
    assert np.all(np.diff(results.time) > 0)
    assert len(results) > 300
    # Every row older than a second before the kill is there: here the newest row is
    # within a second of the kill (nothing is lost to a crash, as rows are flushed).
    assert results.time[-1] > killed - 1.0
    assert results.time[0] < killed - 2.0
    # And against a power cut: the file was fsync'd at least once a second, so that
    # every row older than a second (plus scheduling slack) was on the disk.
    syncs = np.array([[float(x) for x in line.split()] for line in log.read_text().splitlines()])
    running = syncs[syncs[:, 0] > results.time[0]]
    assert len(running) >= 2
    starts = np.concatenate([[results.time[0]], running[:, 0], [killed]])
    assert np.max(np.diff(starts)) < 1.0 + 0.25
    durable = results.time < running[-1, 0]
    assert durable.sum() > 0
    assert np.all(results.time[~durable] > killed - 1.25)


@pytest.mark.parametrize(
    ("meta", "unit"),
    [
        ({}, "px"),
        ({"units": {"length": "mm"}}, "mm"),
        ({"config": {"px_per_mm": 22.89}}, "mm"),
        ({"config": {"subset": 64}}, "px"),
        ({"unit": "px", "config": {"px_per_mm": 22.89}}, "px"),
    ],
)
def test_unit(tmp_path: Path, meta: dict[str, Any], unit: str) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, meta) as recorder:
        pass
    results = read_results(recorder.folder)
    assert results.unit == unit
    assert results.meta["unit"] == unit


def test_saving_frames_without_tifffile_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "tifffile", None)
    with pytest.raises(ImportError, match=r"pip install 'rtcorr\[io\]'"):
        ResultsRecorder(tmp_path / "out", COLUMNS, {}, save_frames=True)
    assert not (tmp_path / "out").exists()


def test_put_many_writes_what_put_writes(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    values = rng.normal(size=(30, len(COLUMNS) - 2)) * 10.0 ** rng.integers(-8, 9, size=(30, 1))
    values[4, 3] = math.nan
    values[5, 0] = -0.0
    frames, times = np.arange(30), np.linspace(0, 0.29, 30)
    times[7] = math.nan
    with ResultsRecorder(tmp_path / "one", COLUMNS, {}) as one:
        for k in range(30):
            one.put(
                {"frame": int(frames[k]), "time_s": times[k]}
                | dict(zip(COLUMNS[2:], values[k], strict=True))
            )
    with ResultsRecorder(tmp_path / "many", COLUMNS, {}) as many:
        many.put_many(frames[:10], times[:10], values[:10])
        many.put_many(frames[10:], times[10:], values[10:])
        many.put_many(frames[:0], times[:0], values[:0])
        assert many.rows == 30
    assert (one.folder / "results.csv").read_bytes() == (many.folder / "results.csv").read_bytes()


def test_put_many_refuses_what_does_not_fit(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        with pytest.raises(InvalidInputError, match=r"values of shape \(M, 10\)"):
            recorder.put_many([0], [0.0], np.zeros((1, 9)))
        with pytest.raises(InvalidInputError, match="integers ≥ 0"):
            recorder.put_many([-1], [0.0], np.zeros((1, 10)))
        with pytest.raises(InvalidInputError, match="integers ≥ 0"):
            recorder.put_many([0.5], [0.0], np.zeros((1, 10)))
        assert recorder.rows == 0
    recorder.close()
    with pytest.raises(RtcorrError, match="closed"):
        recorder.put_many([0], [0.0], np.zeros((1, 10)))


def test_append_goes_on_after_a_crash(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {"source": "first"}) as recorder:
        for k in range(5):
            recorder.put(row(k))
    # A crash cut the last line short, and a power cut left zero bytes after it.
    with open(recorder.folder / "results.csv", "ab") as file:
        file.write(b"5,0.1,2\0\0")
    with ResultsRecorder(recorder.folder, COLUMNS, {"source": "again"}, append=True) as again:
        assert again.folder == recorder.folder
        assert again.rows == 5
        for k in range(5, 8):
            again.put(row(k))
    results = read_results(recorder.folder)
    assert results.frame.tolist() == list(range(8))
    assert results.truncated is False
    assert results.meta["source"] == "again"
    assert results.meta["frames"] == 8
    assert results.meta["status"] == "complete"


def test_append_refuses_other_columns_or_no_results(tmp_path: Path) -> None:
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        recorder.put(row(0))
    with pytest.raises(InvalidInputError, match="its columns"):
        ResultsRecorder(recorder.folder, COLUMNS[:-1], {}, append=True)
    with pytest.raises(InvalidInputError, match="cannot append"):
        ResultsRecorder(tmp_path / "elsewhere", COLUMNS, {}, append=True)


def test_put_many_takes_rows_formatted_elsewhere(tmp_path: Path) -> None:
    values = np.arange(20.0).reshape(2, 10) / 3
    text = recorders.format_rows([0, 1], [0.0, 0.01], values)
    with ResultsRecorder(tmp_path / "out", COLUMNS, {}) as recorder:
        recorder.put_many([0, 1], [0.0, 0.01], values, text=text)
        with pytest.raises(InvalidInputError, match="holds 1 lines, not 2"):
            recorder.put_many([2, 3], [0.0, 0.01], values, text=text.splitlines(True)[0])
    results = read_results(recorder.folder)
    np.testing.assert_array_equal(results["p1_u"], values[:, 0])
    assert len(results) == 2


def test_a_folder_whose_writer_died_is_closed_as_failed(tmp_path: Path) -> None:
    # The writer is killed (kill -9): meta.json says "running" until whoever watched it
    # records the end; the rows stay, counted, a line cut short left out.
    from rtcorr.io.recorders import close_abandoned

    recorder = ResultsRecorder(tmp_path / "out", ["frame", "time_s"], {"source": "test"})
    for k in range(3):
        recorder.put({"frame": k, "time_s": k / 10})
    with open(recorder.folder / "results.csv", "a") as file:
        file.write("3,0.")  # cut short by the kill
    assert read_results(recorder.folder).meta["status"] == "running"
    assert close_abandoned(recorder.folder, error="exit code -9")
    meta = read_results(recorder.folder).meta
    assert (meta["status"], meta["error"], meta["frames"]) == ("failed", "exit code -9", 3)
    assert "finished" in meta
    assert not close_abandoned(recorder.folder, error="again")  # an end is told once
    recorder._syncer.stop()
    recorder._file.close()  # what the kill would have done
