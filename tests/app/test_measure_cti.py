"""A config cannot make ``rtcorr measure camera:genicam`` load a library the user did not name.

A GenTL producer (``.cti``) is a native library: loading it runs its code. The test
builds a real shared library whose constructor leaves a marker file when it is loaded,
names it in a config's ``[camera] cti``, and runs the real ``rtcorr measure`` in a
process of its own: the library must not be loaded unless the user names it with
``--cti`` or it is an installed producer. The simulated camera of the ``genicam``
package (``viky.cti``) then opens through the producer the user chose and sends its
first frame (a black square on white: saturated, so the measurement itself refuses it,
which says that the frame came).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONSTRUCTOR = r"""
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void loaded(void) {
    const char *path = getenv("RTCORR_TEST_MARKER");
    FILE *marker = fopen(path ? path : "/tmp/rtcorr-test-marker", "w");
    if (marker) { fputs("loaded\n", marker); fclose(marker); }
}
"""


def _missing(message: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="module")
def viky() -> str:
    """The simulated GenTL producer of the genicam package."""
    try:
        import genicam
        import harvesters  # noqa: F401
    except ImportError as error:
        _missing(f"{error}: pip install 'rtcorr[genicam]'")
    path = Path(genicam.__file__).parent / "viky.cti"
    if not path.is_file():
        pytest.fail(f"the genicam package has no simulated producer at {path}")
    return str(path)


@pytest.fixture(scope="module")
def planted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real shared library, named like a producer, that leaves a marker when loaded."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        _missing("this test builds a shared library: it needs a C compiler (apt-get install gcc)")
    folder = tmp_path_factory.mktemp("planted")
    source = folder / "planted.c"
    source.write_text(CONSTRUCTOR)
    library = folder / "planted.cti"
    subprocess.run(
        [compiler, "-shared", "-fPIC", "-o", str(library), str(source)],
        check=True,
        capture_output=True,
    )
    return library


def _config(tmp_path: Path, cti: str) -> Path:
    path = tmp_path / "config.toml"
    path.write_text(
        'subset = 32\nupsample = 10\n\n[[points]]\nname = "p1"\nx = 16.0\ny = 48.0\n\n'
        f"[camera]\ncti = {cti!r}\npixel_format = 'Mono8'\nroi = [0, 0, 320, 240]\n".replace(
            "'", '"'
        )
    )
    return path


def _measure(tmp_path: Path, *args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    environment = {
        key: value
        for key, value in os.environ.items()
        if key not in ("RTCORR_GENTL_CTI", "GENICAM_GENTL64_PATH", "GENICAM_GENTL32_PATH")
    }
    environment.update(env)
    return subprocess.run(
        [str(Path(sys.executable).with_name("rtcorr")), "measure", "camera:genicam", *args,
         "--frames", "3", "--no-plot", "--out", str(tmp_path / "results")],
        capture_output=True, text=True, timeout=120, env=environment,
    )  # fmt: skip


def _came_through_viky(done: subprocess.CompletedProcess) -> None:
    """The camera opened and its first frame reached the measurement."""
    assert "not an installed one" not in done.stderr
    assert "the reference subsets of ['p1'] are featureless, saturated" in done.stderr, (
        done.stdout + done.stderr
    )


def test_a_configs_producer_is_not_loaded(tmp_path: Path, planted: Path, viky: str) -> None:
    marker = tmp_path / "marker"
    config = _config(tmp_path, str(planted))
    done = _measure(tmp_path, "--config", str(config), env={"RTCORR_TEST_MARKER": str(marker)})
    assert done.returncode == 2, done.stdout + done.stderr
    assert "not an installed one" in done.stderr
    assert f"--cti {planted}" in done.stderr
    assert not marker.exists(), "the config's library was loaded"
    assert not (tmp_path / "results").exists()


def test_the_producer_named_on_the_command_line_is_used(
    tmp_path: Path, planted: Path, viky: str
) -> None:
    marker = tmp_path / "marker"
    config = _config(tmp_path, str(planted))
    done = _measure(
        tmp_path, "--config", str(config), "--cti", viky, env={"RTCORR_TEST_MARKER": str(marker)}
    )
    _came_through_viky(done)
    assert not marker.exists()


def test_an_installed_producer_named_by_a_config_is_used(tmp_path: Path, viky: str) -> None:
    config = _config(tmp_path, viky)
    # Not installed: refused, though it is harmless.
    refused = _measure(tmp_path, "--config", str(config), env={})
    assert refused.returncode == 2
    assert "not an installed one" in refused.stderr
    # Installed (the folder the maker's installer names): used.
    folder = str(Path(viky).parent)
    done = _measure(tmp_path, "--config", str(config), env={"GENICAM_GENTL64_PATH": folder})
    _came_through_viky(done)
