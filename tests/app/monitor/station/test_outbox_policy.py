"""`Outbox.enforce`, a full outbox: on a real outbox folder, real files, real removals.

The first image is kept, the newest ``keep_days`` too, the older ones are thinned evenly
(every other image of each day, oldest day first); every drop is said and journalled; a
power cut at any point of a drop leaves, after the repair of the next start, a sound
outbox where the drop happened whole or not at all.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

from rtcorr.app.monitor.station.outbox import SIDECAR, Outbox

# Late in the day: each day's images (6 h apart, the last at 23:00) share a date.
NOW = datetime.datetime(2026, 3, 10, 23, 0, tzinfo=datetime.UTC)
SIZE = 1000


def fill(root: Path, days: int = 4, per_day: int = 4) -> tuple[Outbox, list[str]]:
    """An outbox of `days` x `per_day` images of SIZE bytes (6 h apart), and a log each day."""
    outbox = Outbox.open(root)
    shas = []
    for day in range(days):
        for k in range(per_day):
            at = NOW - datetime.timedelta(days=days - 1 - day, hours=6 * (per_day - 1 - k))
            data = f"{day}-{k}".encode().ljust(SIZE, b".")
            shas.append(outbox.put(data, "image", ".png", {"captured_at": at.isoformat()}).sha256)
        outbox.put(f'{{"day": {day}}}'.encode(), "log", ".json", {"captured_at": at.isoformat()})
    return outbox, shas


def images(outbox: Outbox) -> list[str]:
    return [e.sha256 for e in outbox.entries() if e.kind == "image"]


def sound(root: Path) -> None:
    """Every data file hashes to its name and has a sidecar that reads; no sidecar alone."""
    names = {p.name for p in root.iterdir() if p.is_file()} - {"state.json", ".lock"}
    for name in names:
        path = root / name
        if name.endswith(SIDECAR):
            assert json.loads(path.read_text())["kind"], name
            assert any(n.startswith(name[:64]) and n != name for n in names), name
        else:
            assert hashlib.sha256(path.read_bytes()).hexdigest() == name[:64], name
            assert name[:64] + SIDECAR in names, name


def test_the_first_image_is_marked_and_under_the_limit_nothing_goes(tmp_path: Path) -> None:
    outbox, shas = fill(tmp_path / "outbox")
    assert outbox.first_image() == shas[0]
    assert outbox.state()["first_image"] == shas[0]
    assert outbox.entries()[0].meta["first_image"] is True
    assert sum(bool(e.meta.get("first_image")) for e in outbox.entries()) == 1
    assert outbox.enforce(None, 1, NOW) == []
    assert outbox.enforce(16 * SIZE, 1, NOW) == []  # exactly full is not over
    assert len(images(outbox)) == 16


def test_older_days_are_thinned_evenly_oldest_first(tmp_path: Path) -> None:
    outbox, shas = fill(tmp_path / "outbox")  # days 0..3, images 6 h apart
    # 16 images, 12 allowed, the last day (keep_days 0.9) kept whole.
    lines = outbox.enforce(12 * SIZE, 0.9, NOW)
    # Every other image of day 0, then of day 1: the second and fourth of each.
    assert [line.split()[1][:64] for line in lines] == [shas[1], shas[3], shas[5], shas[7]]
    assert all("thinned: every other image of 2026-03-0" in line for line in lines)
    assert all("exceed max_outbox_mb 0.012" in line for line in lines)
    assert "captured 2026-03-07T" in lines[0]
    left = images(outbox)
    assert left == [s for s in shas if s not in (shas[1], shas[3], shas[5], shas[7])]
    assert outbox.state()["dropped"] == lines  # journalled for the next health log
    assert len([e for e in outbox.entries() if e.kind == "log"]) == 4  # logs stay
    sound(outbox.root)

    # Tighter: day 0 halves again (the first image kept), day 1, then day 2's first round.
    lines = outbox.enforce(9 * SIZE, 0.9, NOW)
    assert [line.split()[1][:64] for line in lines] == [shas[2], shas[6], shas[9]]
    assert shas[0] in images(outbox)
    sound(outbox.root)


def test_the_first_newest_and_recent_images_are_never_dropped(tmp_path: Path) -> None:
    outbox, shas = fill(tmp_path / "outbox")
    lines = outbox.enforce(1, 0.9, NOW)  # one byte: everything that may go, goes
    left = images(outbox)
    assert shas[0] in left  # the first image
    assert shas[12:] == left[1:]  # the last day, whole
    assert len(lines) == 11 + 1
    assert lines[-1].startswith("the images waiting, 0.0 MB, still exceed max_outbox_mb")
    assert "the first image" in lines[-1]
    assert "keep_days 0.9" in lines[-1]
    # Without keep_days only the first and the newest are kept.
    lines = outbox.enforce(1, None, NOW)
    assert images(outbox) == [shas[0], shas[-1]]
    # The first image stays the first: a new image does not take its mark.
    outbox.put(b"new".ljust(SIZE, b"."), "image", ".png", {"captured_at": NOW.isoformat()})
    assert outbox.first_image() == shas[0]


def test_thinning_keeps_the_span_one_image_a_day_then_one_day_in_two(tmp_path: Path) -> None:
    outbox, shas = fill(tmp_path / "outbox", days=8, per_day=2)
    # 16 images over 8 days, no age kept: a day's second image goes (not the newest's).
    outbox.enforce(9 * SIZE, None, NOW)
    assert images(outbox) == [*shas[0:15:2], shas[15]]
    days = {e.meta["captured_at"][:10] for e in outbox.entries() if e.kind == "image"}
    assert len(days) == 8  # one image a day: the span whole, at a coarser step
    lines = outbox.enforce(5 * SIZE, None, NOW)
    assert all("one day in two kept" in line for line in lines), lines
    assert images(outbox) == [shas[0], shas[4], shas[8], shas[12], shas[15]]
    days = sorted({e.meta["captured_at"][:10] for e in outbox.entries() if e.kind == "image"})
    assert days[0] == "2026-03-03"  # the span kept
    assert days[-1] == "2026-03-10"


def test_an_upload_in_progress_dropped_is_said(tmp_path: Path) -> None:
    outbox, _ = fill(tmp_path / "outbox", days=2, per_day=2)
    second = outbox.entries()[1]
    outbox.update(second, upload_url="http://server/api/v1/uploads/abc")
    lines = outbox.enforce(3 * SIZE, 0.5, NOW)
    assert len(lines) == 1
    assert second.path.name in lines[0]
    assert "its upload in progress is abandoned" in lines[0]


def test_an_outbox_older_than_the_mark_marks_its_oldest_image(tmp_path: Path) -> None:
    outbox, shas = fill(tmp_path / "outbox", days=2, per_day=2)
    for entry in outbox.entries():  # an outbox written before first_image existed
        entry.meta.pop("first_image", None)
        outbox.update(entry)
    outbox.save_state({})
    outbox.put(b"later".ljust(SIZE, b"."), "image", ".png", {"captured_at": NOW.isoformat()})
    assert outbox.first_image() == shas[0]
    # state.json lost (another session's write, a cut): the sidecar's mark is found.
    outbox.save_state({"errors": []})
    assert outbox.first_image() == shas[0]
    assert outbox.state()["first_image"] == shas[0]


class PowerCut(BaseException):
    """The power goes: this and every later file operation fails."""


def _cut_at(at: int, calls: list[int], real: Any) -> Any:
    """`real` (os.replace, os.unlink), the power cut at the `at`-th of these calls."""

    def operation(*args: Any, **kwargs: Any) -> Any:
        calls[0] += 1
        if calls[0] >= at:
            raise PowerCut()
        return real(*args, **kwargs)

    return operation


def test_a_power_cut_at_any_point_of_a_drop_is_repaired(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pristine, shas = fill(tmp_path / "pristine")
    expected_lines = pristine.enforce(10 * SIZE, 0.9, NOW)
    dropped = {line.split()[1][:64] for line in expected_lines if line.startswith("dropped")}
    expected = images(pristine)
    assert len(dropped) == 6

    real_replace, real_unlink = os.replace, os.unlink
    cuts = 0
    for at in range(1, 100):
        root = tmp_path / f"cut{at}"
        fill(root)
        calls = [0]
        outbox = Outbox(root)
        monkeypatch.setattr(os, "replace", _cut_at(at, calls, real_replace))
        monkeypatch.setattr(os, "unlink", _cut_at(at, calls, real_unlink))
        try:
            outbox.enforce(10 * SIZE, 0.9, NOW)
        except PowerCut:
            cuts += 1
        else:
            monkeypatch.undo()
            shutil.rmtree(root)
            break  # past the last operation: the drop ran whole
        finally:
            monkeypatch.undo()
        again = Outbox(root)
        repaired = again.recover()  # the next start's repair
        sound(root)
        left = images(again)
        # All or nothing: the cut came before the journal, or the repair finished it.
        assert left in (shas, expected), (at, repaired)
        if left == expected:
            said = " ".join(again.state()["dropped"])
            assert all(sha in said for sha in dropped)  # the next health log says why
            assert again.state()["dropping"] == []
        # And the limit, enforced again, ends where an uncut drop ends.
        again.enforce(10 * SIZE, 0.9, NOW)
        assert images(again) == expected
        assert shas[0] in images(again)
        sound(root)
    assert cuts >= 6, cuts  # the journal and the 6 removals: every step was cut
