"""The dashboard in a real Chromium: the token asked once, the sites, a site's plots and image.

The server is the ``monitor`` fixture's, with the data of test_routes.py's `seed`. The
page is opened as a viewer opens it: without a token, it asks for one; a wrong one is
refused; the viewer's opens the sites' table, a click opens the site ``bridge``: its
history plots, its last image with the points drawn, its alerts and deliveries, its
exports. A screenshot of it is kept in ``tests/artifacts/monitoring-dashboard.png``
(git-ignored; docs/figures holds a copy for docs/monitoring.md).
"""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path
from typing import Any

import pytest

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


def _seed() -> Any:
    """test_routes.py's `seed` (the suite is imported by path: tests/ is no package)."""
    name = "rtcorr_test_monitor_routes"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).with_name("test_routes.py")
        )
        assert spec is not None
        assert spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture
def page(chromium: Path, chromium_args: list[str]):
    from playwright.sync_api import sync_playwright

    playwright = sync_playwright().start()
    browser = playwright.chromium.launch(executable_path=str(chromium), args=chromium_args)
    context = browser.new_context(viewport={"width": 1440, "height": 1000}, accept_downloads=True)
    made = context.new_page()
    errors: list[str] = []
    made.on("pageerror", lambda error: errors.append(str(error)))

    def console(message: Any) -> None:
        # The browser logs each refused request; the test's wrong token is one, on purpose.
        if message.type == "error" and "status of 401" not in message.text:
            errors.append(message.text)

    made.on("console", console)
    yield made
    browser.close()
    playwright.stop()
    assert errors == [], errors


def test_a_viewer_opens_a_site_and_sees_its_history(
    monitor: Any, page: Any, tmp_path: Path
) -> None:
    seeded = _seed().seed(monitor.context, tmp_path / "uploads")
    asked: list[str] = []
    page.on("request", lambda request: asked.append(request.url))
    page.goto(monitor.url + "/")
    page.wait_for_selector("[data-testid=login]", state="visible")

    # A station's token reads nothing: refused, asked again.
    page.fill("[data-testid=token]", monitor.station_token)
    page.click("[data-testid=token-submit]")
    refused = "document.querySelector('[data-testid=login-error]').textContent"
    page.wait_for_function(f"() => {refused}.includes('no viewer')")
    assert page.evaluate("sessionStorage.length") == 0

    page.fill("[data-testid=token]", monitor.viewer_token)
    page.click("[data-testid=token-submit]")
    page.wait_for_selector("[data-testid=site-bridge]")
    assert page.is_hidden("[data-testid=login]")
    row = page.inner_text("[data-testid=site-bridge]")
    assert "cam1" in row
    assert "11.20 V" in row
    assert "battery low" in row
    assert "85.7 %" in row  # 6 of 7 images
    assert page.locator("[data-testid=sites] tbody tr").count() == 2

    page.click("[data-testid=site-bridge]")
    page.wait_for_function("() => document.body.dataset.site === 'bridge'", timeout=10_000)
    # One figure: each point's u and v, the extensometer's strain, the health below.
    traces = page.evaluate(
        "document.querySelector('#plots.js-plotly-plot').data.map((d) => [d.name, d.yaxis])"
    )
    names = [name for name, _ in traces]
    assert names[:7] == [
        "fixed u", "fixed v", "p1 u", "p1 v", "p2 u", "p2 v", "crack strain"
    ]  # fmt: skip
    assert {"battery_v", "cpu_temperature_c"} <= set(names)
    axes = dict(traces)
    assert axes["p1 u"] == "y"
    assert axes["crack strain"] == "y2"
    assert axes["battery_v"] == "y3"
    assert axes["cpu_temperature_c"] == "y4"
    assert page.locator("#plots .scatterlayer .trace").count() >= len(names) - 3
    assert page.evaluate("document.getElementById('plots').data[2].x.length") == 6

    # The last image, fetched with the token, shown through a blob: URL, the marks on it.
    src = page.get_attribute("[data-testid=latest-image]", "src")
    assert src.startswith("blob:")
    assert page.evaluate("document.getElementById('latest-image').naturalWidth") == 640
    page.wait_for_function("() => document.getElementById('latest-marks').dataset.marks === '4'")
    painted = page.evaluate(
        """() => {
            const c = document.getElementById('latest-marks');
            const data = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let k = 3; k < data.length; k += 4) if (data[k] > 0) n += 1;
            return n;
        }"""
    )
    assert painted > 500  # three subsets, three dots and a line, drawn
    assert page.evaluate("dash.image.sha256") == seeded.shas[-1]
    assert "cam1" in page.inner_text("[data-testid=latest-caption]")

    assert page.inner_text("[data-testid=reanalysing]") == "re-analysing 1 image"
    assert "battery low" in page.inner_text("[data-testid=active-alerts]")
    history = page.inner_text("[data-testid=alerts] tbody")
    assert "battery low" in history
    assert "raised" in history
    deliveries = page.locator("[data-testid=deliveries] tbody tr")
    assert deliveries.count() == 3
    assert deliveries.nth(0).inner_text().startswith("failed")
    assert "ConnectError" in deliveries.nth(0).inner_text()
    assert "secret" not in page.inner_text("[data-testid=deliveries]")

    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "monitoring-dashboard.png"), full_page=True)

    # The exports: fetched with the token, saved from a blob: URL.
    with page.expect_download() as download:
        page.click("[data-testid=export-csv]")
    assert download.value.suggested_filename == "bridge-series.csv"
    with Path(download.value.path()).open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 6
    assert float(rows[-2]["crack_strain"]) == pytest.approx(0.003)
    with page.expect_download() as download:
        page.click("[data-testid=export-h5]")
    assert download.value.suggested_filename == "bridge-series.h5"
    assert Path(download.value.path()).read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"

    # The token is kept for the tab: a reload opens the site again without asking.
    page.reload()
    page.wait_for_function("() => document.body.dataset.site === 'bridge'", timeout=10_000)
    assert page.is_hidden("[data-testid=login]")
    assert page.evaluate("Object.keys(sessionStorage)") == ["rtcorr.monitor.viewer-token"]
    # No token in any address the page asked for.
    assert len(asked) > 10
    assert not any(monitor.viewer_token in url for url in asked)

    page.click("[data-testid=forget]")
    page.wait_for_selector("[data-testid=login]", state="visible")
    assert page.evaluate("sessionStorage.length") == 0
