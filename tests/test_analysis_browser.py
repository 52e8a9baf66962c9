"""The HTML report opens in a real Chromium with every plot embedded and decoded."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from analysis_support import build_study_db
from ida_study.cli import main

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.mark.browser
def test_report_html_shows_every_plot(tmp_path):
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing and CI is set: browser tests must run")
        pytest.skip(f"{CHROMIUM} not installed")
    from playwright.sync_api import sync_playwright

    db = tmp_path / "study.db"
    build_study_db(db, n_completed=4, episodes=2)
    out = tmp_path / "report"
    assert main(["analyze", "--db", f"sqlite:///{db}", "--out", str(out)]) == 0
    # The HTML must stand alone: moved away from plots/, it still shows every image.
    alone = tmp_path / "alone.html"
    shutil.copy(out / "report.html", alone)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1200, "height": 900})
        page.goto(alone.as_uri())
        sizes = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth])")
        assert len(sizes) == 6 and all(done and width > 300 for done, width in sizes)
        assert page.locator("h1").inner_text() == "Study report"
        assert page.locator("table").count() >= 5
        ARTIFACTS.mkdir(exist_ok=True)
        page.locator("img").last.scroll_into_view_if_needed()
        page.screenshot(path=str(ARTIFACTS / "analysis_report_html.png"), full_page=False)
        browser.close()
