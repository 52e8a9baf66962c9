"""Free text stays text: HTML or script typed into a free-text answer, a recruiting-site id or an
exclusion reason shows as literal text on the dashboard (real Chromium, under the server's CSP)
and in the analysis report's HTML, and runs nowhere."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, require_chromium
from game_support import LiveServer
from ida_study.study import journey
from study_support import ADMIN, AUTH, answers_for, client_for, enrol, make_app, step

# (not wholly in <...>: an id like "<PROLIFIC_PID>" is an unfilled placeholder and enrols nobody)
ID_PAYLOAD = 'p1<img src=x onerror="window.__pwned=1">'
TEXT_PAYLOAD = "<script>window.__pwned=2</script><b>bold</b>"
REASON_PAYLOAD = '<iframe src="javascript:window.__pwned=3"></iframe>'


def _participant_with_payloads(client, study) -> int:
    """A participant with the payloads in their recruiting-site id and in every free-text answer."""
    token = enrol(client, study, quote(ID_PAYLOAD))
    view = client.get(f"/api/p/{token}/state").json()
    texts = 0
    while view["state"] not in journey.TERMINAL:
        q = view.get("questionnaire")
        text_items = [i["id"] for i in (q or {}).get("items", []) if i["kind"] == "text"]
        if text_items:
            texts += len(text_items)
            r = client.post(f"/api/p/{token}/answers",
                            json=answers_for(view, **{i: {"text": TEXT_PAYLOAD} for i in text_items}))
        else:
            r = step(client, study, token, view)
        if r is None:
            view = client.get(f"/api/p/{token}/state").json()
            continue
        assert r.status_code == 200, r.text
        view = r.json()["view"]
    assert texts >= 1 and view["state"] == "completed"
    return next(p["id"] for p in client.get("/api/admin/overview", headers=AUTH).json()["participants"])


@pytest.mark.browser
def test_the_dashboard_shows_html_in_ids_answers_and_reasons_as_text(tmp_path: Path) -> None:
    require_chromium()
    from playwright.sync_api import expect, sync_playwright

    app, study = make_app(tmp_path)
    client = client_for(app)
    pid = _participant_with_payloads(client, study)
    second = enrol(client, study, "OTHER")
    assert second
    other = max(p["id"] for p in client.get("/api/admin/overview", headers=AUTH).json()["participants"])
    assert client.post(f"/api/admin/participants/{other}/exclude", json={"reason": REASON_PAYLOAD},
                       headers=AUTH).status_code == 200
    with LiveServer(app) as server, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url + "/admin")
            page.fill("#token", ADMIN)
            page.click("button[type=submit]")
            row = page.locator(f"#participants tbody tr[data-participant='{pid}']")
            expect(row).to_contain_text(ID_PAYLOAD)  # the id, as the characters typed
            assert page.locator("#participants img, #participants iframe").count() == 0
            row.locator("a").first.click()
            expect(page.locator("#detail")).to_contain_text(TEXT_PAYLOAD)
            page.locator(f"#participants tbody tr[data-participant='{other}'] a").first.click()
            expect(page.locator("#detail")).to_contain_text(REASON_PAYLOAD)
            assert page.locator("#detail b, #detail script, #detail iframe").count() == 0
            assert page.evaluate("window.__pwned") is None
            assert not errors, errors
        finally:
            browser.close()


def test_the_report_html_shows_html_in_names_as_text(tmp_path: Path) -> None:
    rows = ["participant,condition,measure,value"]
    for i in range(6):  # a condition named with markup (a tidy CSV's names are free text)
        for cond, v in (("A", 3 + i % 3), (TEXT_PAYLOAD, 4 + i % 2)):
            rows.append(f"p{i},{cond},ease,{v}")
    csv = tmp_path / "values.csv"
    csv.write_text("\n".join(rows) + "\n")
    out = tmp_path / "report"
    done = subprocess.run([sys.executable, "-m", "ida_study.cli", "analyze", "--csv", str(csv), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    page = (out / "report.html").read_text()
    assert "&lt;script&gt;window.__pwned=2&lt;/script&gt;&lt;b&gt;bold&lt;/b&gt;" in page
    assert "<script" not in page and "<b>bold" not in page
