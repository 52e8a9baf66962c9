"""A participant walks the demo study end to end in a real Chromium (Playwright), playing the real
game over its websocket, while the admin dashboard in a second browser context shows their
progress. Screenshots go to test-artifacts/."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from browser_support import CHROMIUM, CHROMIUM_ARGS, require_chromium
from game_support import LiveServer, test_controller
from ida_study.app.main import create_app
from ida_study.store.models import Answer, Block, Episode, Participant, Transition
from ida_study.store.settings import Settings
from ida_study.study.links import link_path, open_link_for
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session
from study_support import DEMO

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "journey"
ADMIN = "browser-admin-token"

pytestmark = pytest.mark.browser



def _short_demo(tmp_path: Path) -> Path:
    """demo.yaml with 1-second episodes (the game really runs; episodes end by timeout or landing)."""
    doc = yaml.safe_load(DEMO.read_text())
    doc.update(step_limit=50, countdown_s=0.3)
    path = tmp_path / "demo-short.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _shot(page, name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def _admin_row(admin, pid: int):
    return admin.locator(f"#participants tbody tr[data-participant='{pid}']")


def _wait_admin(admin, pid: int, text: str, timeout_ms: int = 15_000) -> None:
    """The dashboard (polling, never reloaded) shows ``text`` in the participant's row."""
    row = _admin_row(admin, pid)
    row.filter(has_text=text).wait_for(timeout=timeout_ms)


def _hold(page, key: str, ms: int = 350) -> None:
    page.keyboard.down(key)
    page.wait_for_timeout(ms)
    page.keyboard.up(key)
    page.wait_for_timeout(100)


def _screen(page, name: str, timeout_ms: int = 60_000) -> None:
    page.wait_for_selector(f"#app[data-screen='{name}']", timeout=timeout_ms)


def test_participant_walks_demo_while_admin_watches(tmp_path: Path) -> None:
    require_chromium()
    from playwright.sync_api import expect, sync_playwright

    settings = Settings(db=f"sqlite:///{tmp_path / 'journey.db'}", protocol=_short_demo(tmp_path), admin_token=ADMIN)
    app = create_app(settings, controller=test_controller(), outcome_s=0.3)
    study = app.state.study
    with study.sessions() as s:
        path = link_path(open_link_for(s, study.current_version(s)), study.protocol)
        s.commit()
    open_url = path.replace("{{%PROLIFIC_PID%}}", "BROWSER-P1")

    with LiveServer(app) as server, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            admin = browser.new_context(viewport={"width": 1400, "height": 1000}).new_page()
            page = browser.new_context(viewport={"width": 1100, "height": 900}).new_page()

            # Admin signs in; the dashboard is empty.
            admin.goto(server.url + "/admin")
            expect(admin.locator("h1")).to_have_text("IDA Study admin")
            admin.fill("#token", ADMIN)
            admin.click("button[type=submit]")
            expect(admin.locator("#protocol-name")).to_have_text("demo v1.0")
            expect(admin.locator("#open-link")).to_have_value(server.url + path)

            # Consent.
            page.goto(server.url + open_url)
            _screen(page, "consent")
            assert "/p/" in page.url
            token = page.url.rsplit("/", 1)[1]
            with Session(create_engine(settings.db)) as s:
                pid = s.scalars(select(Participant.id).where(Participant.token == token)).one()
            _shot(page, "01-consent")
            _wait_admin(admin, pid, "consent")
            expect(_admin_row(admin, pid)).to_contain_text("BROWSER-P1")
            _shot(admin, "01-admin-enrolled")
            page.click("#consent-agree")

            # Instructions; a reload lands on the same screen.
            _screen(page, "text")
            expect(page.locator("#progress")).to_have_text("Page 2 of 12")
            page.reload()
            _screen(page, "text")
            _shot(page, "02-instructions")
            page.click("#continue")

            # Input check: Continue stays disabled until left, right and main reached the server.
            _screen(page, "input_check")
            expect(page.locator("#continue")).to_be_disabled()
            page.wait_for_selector(".ida-input-check")
            for key in ("ArrowLeft", "ArrowRight", "ArrowUp"):
                _hold(page, key)
            expect(page.locator("#continue")).to_be_enabled(timeout=10_000)
            expect(page.locator(".ida-check.ida-passed")).to_have_count(3)
            _shot(page, "03-input-check")
            page.click("#continue")

            # Practice: the real game, one episode.
            _screen(page, "practice")
            _wait_admin(admin, pid, "practice")
            page.click("#start-block")
            page.wait_for_selector("canvas.ida-canvas")
            page.keyboard.down("ArrowUp")  # fly a little: the main engine on for a moment
            page.wait_for_timeout(300)
            _shot(page, "04-practice-playing")
            page.keyboard.up("ArrowUp")

            for block in range(3):
                _screen(page, "block")
                expect(page.locator("h1")).to_contain_text(f"Round {block + 1} of 3")
                _wait_admin(admin, pid, "block")
                _shot(page, f"05-block{block + 1}-intro")
                page.click("#start-block")
                page.wait_for_selector("canvas.ida-canvas")
                if block == 0:
                    _shot(page, "06-block1-playing")
                _screen(page, "questionnaire")
                _wait_admin(admin, pid, f"questionnaire block[{block}]")
                if block == 0:
                    _shot(admin, "06-admin-questionnaire1")
                # Only the first item answered: Continue is blocked and names the rest as missing.
                first, second = page.locator("fieldset.item").all()[:2]
                expect(first.locator("input[type=radio]:checked")).to_have_count(0)  # nothing pre-selected
                first.locator("label.point").nth(4).click()
                if block == 0:  # a reload keeps the answer not yet submitted
                    page.reload()
                    _screen(page, "questionnaire")
                    first, second = page.locator("fieldset.item").all()[:2]
                    expect(first.locator("input[type=radio]:checked")).to_have_value("5")
                    expect(second.locator("input[type=radio]:checked")).to_have_count(0)
                page.click("#continue")
                expect(page.locator("#form-error")).to_contain_text("Please answer")
                expect(second).to_have_class("item likert missing")
                _screen(page, "questionnaire", timeout_ms=1000)
                if block == 0:
                    _shot(page, "07-questionnaire-blocked")
                second.locator("label.point").nth(2).click()
                page.click("#continue")

            # Final questionnaire: the ranking must be touched before Continue works.
            _screen(page, "questionnaire")
            expect(page.locator("#app")).to_have_attribute("data-page", "final")
            page.click("#continue")
            expect(page.locator("#form-error")).to_contain_text("Please answer")
            expect(page.locator("fieldset.ranking-item")).to_have_class("item ranking-item missing")
            page.locator("fieldset.ranking-item li").nth(1).locator("button[aria-label^='Move'][aria-label$='up']").click()
            page.fill("fieldset.text textarea", "The browser flew well.")
            _shot(page, "08-final-ranking")
            page.click("#continue")

            # Completion code, only now.
            _screen(page, "completed")
            expect(page.locator("#completion-code")).to_have_text("DEMO-DONE")
            _shot(page, "09-completed")
            _wait_admin(admin, pid, "completed")
            _shot(admin, "09-admin-completed")
            page.reload()
            _screen(page, "completed")
        finally:
            browser.close()

    with Session(create_engine(settings.db)) as s:
        p = s.get(Participant, pid)
        assert (p.status, p.state, p.completion_code, p.external_id) == ("completed", "completed", "DEMO-DONE", "BROWSER-P1")
        blocks = s.scalars(select(Block).where(Block.participant_id == pid).order_by(Block.id)).all()
        assert [b.kind for b in blocks] == ["practice", "test", "test", "test"]
        assert [b.condition_id for b in blocks[1:]] == p.condition_order
        episodes = s.scalars(select(Episode).where(Episode.participant_id == pid, Episode.outcome != "aborted")).all()
        assert len(episodes) == 1 + 3 * 2
        answers = s.scalars(select(Answer).where(Answer.participant_id == pid)).all()
        block_answers = [a for a in answers if a.questionnaire == "block"]
        assert len(block_answers) == 6 and {a.value for a in block_answers if a.item_id == "ease"} == {5.0}
        assert {a.value for a in block_answers if a.item_id == "control"} == {3.0}
        ranking = sorted((a.value, a.text) for a in answers if a.kind == "ranking")
        assert [r for r, _ in ranking] == [1.0, 2.0, 3.0]
        assert [a.text for a in answers if a.kind == "text"] == ["The browser flew well."]
        states = [t.to_state for t in s.scalars(select(Transition).where(Transition.participant_id == pid).order_by(Transition.id))]
        assert states[:4] == ["consent", "text", "input_check", "practice"] and states[-1] == "completed"
        check = s.scalars(select(Transition).where(Transition.participant_id == pid, Transition.to_state == "practice")).one()
        assert check.detail["input_check"]["device"] == "keyboard"
        assert 0 < check.detail["input_check"]["latency_ms"] < 1000  # measured by the page over the websocket


def test_untouched_slider_is_not_an_answer_and_declining_ends_politely(tmp_path: Path) -> None:
    """Sliders show no thumb and count as unanswered until touched; declining consent ends the study."""
    require_chromium()
    from playwright.sync_api import expect, sync_playwright
    from study_support import client_for, enrol, make_app, walk

    doc = yaml.safe_load(DEMO.read_text())
    blocks = next(page for page in doc["flow"] if page["kind"] == "blocks")
    for item in blocks["after_each_block"]["items"]:
        item["widget"] = "slider"
    protocol = tmp_path / "sliders.yaml"
    protocol.write_text(yaml.safe_dump(doc, sort_keys=False))
    app, study = make_app(tmp_path, protocol=protocol)
    api = client_for(app)
    token = enrol(api, study, "SLIDER")
    walk(api, study, token, until="questionnaire")  # the game's writes stood in for: this test is about the form
    refuser = enrol(api, study, "REFUSER")

    with LiveServer(app) as server, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(f"{server.url}/p/{token}")
            _screen(page, "questionnaire")
            sliders = page.locator("input[type=range]")
            expect(sliders).to_have_count(2)
            for i in range(2):
                expect(sliders.nth(i)).to_have_class("untouched")
            expect(page.locator(".slider-value").first).to_have_text("not answered yet")
            _shot(page, "10-sliders-untouched")
            page.click("#continue")
            expect(page.locator("#form-error")).to_contain_text("Please answer all 2 questions")
            _screen(page, "questionnaire", timeout_ms=1000)
            sliders.nth(0).focus()
            page.keyboard.press("ArrowRight")  # moving it by keyboard is a touch, too
            expect(sliders.nth(0)).not_to_have_class("untouched")
            page.click("#continue")
            expect(page.locator("#form-error")).to_contain_text("Please answer the question")
            box = sliders.nth(1).bounding_box()
            page.mouse.click(box["x"] + box["width"] * 0.95, box["y"] + box["height"] / 2)
            expect(page.locator(".slider-value").nth(1)).to_have_text("7")
            _shot(page, "11-sliders-answered")
            page.click("#continue")
            _screen(page, "block")

            page.goto(f"{server.url}/p/{refuser}")
            _screen(page, "consent")
            page.click("#consent-decline")
            _screen(page, "declined")
            expect(page.locator("#app")).to_contain_text("chose not to take part")
            _shot(page, "12-declined")
            page.reload()
            _screen(page, "declined")
        finally:
            browser.close()

    with Session(create_engine(study.settings.db)) as s:
        values = {a.item_id: a.value for a in s.scalars(select(Answer))}
        p = s.scalars(select(Participant).where(Participant.token == refuser)).one()
        assert (p.status, p.external_id, p.user_agent) == ("declined", None, None)
    assert values["control"] == 7.0 and values["ease"] == 5.0  # ArrowRight from the (hidden) midpoint 4


def test_admin_creates_links_excludes_and_downloads(tmp_path: Path) -> None:
    """The dashboard's forms: single-use links, exclusion with a reason, the export download."""
    require_chromium()
    import zipfile

    from playwright.sync_api import expect, sync_playwright
    from study_support import ADMIN as STUDY_ADMIN
    from study_support import client_for, make_app

    app, study = make_app(tmp_path)
    api = client_for(app)
    with LiveServer(app) as server, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(accept_downloads=True, viewport={"width": 1400, "height": 1000})
            admin = context.new_page()
            admin.goto(server.url + "/admin")
            admin.fill("#token", "wrong-token")
            admin.click("button[type=submit]")
            expect(admin.locator("main")).to_contain_text("not valid")
            admin.fill("#token", STUDY_ADMIN)
            admin.click("button[type=submit]")
            expect(admin.locator("#protocol-name")).to_have_text("demo v1.0")

            admin.fill("#n-links", "3")
            admin.fill("#links-note", "lab day 1")
            admin.click("#new-links button[type=submit]")
            expect(admin.locator("#links-message")).to_have_text("Created 3 link(s).")
            expect(admin.locator("#single-links tbody tr")).to_have_count(3)
            url = admin.locator("#single-links tbody tr td").first.inner_text()
            token = api.get(url.split(server.url, 1)[1]).headers["location"].rsplit("/", 1)[1]
            with study.sessions() as s:
                pid = s.scalars(select(Participant.id).where(Participant.token == token)).one()
            expect(admin.locator("#single-links tbody")).to_contain_text(f"#{pid}")
            _wait_admin(admin, pid, "consent")

            admin.fill("#exclude-id", str(pid))
            admin.click("#exclude-form button[type=submit]")  # the reason is required: the form refuses
            expect(admin.locator("#exclude-message")).to_have_text("")
            admin.fill("#exclude-reason", "researcher's own test run")
            admin.click("#exclude-form button[type=submit]")
            expect(admin.locator("#exclude-message")).to_have_text(f"Participant #{pid} excluded.")
            _wait_admin(admin, pid, "excluded")
            _shot(admin, "13-admin-excluded")

            with admin.expect_download() as info:
                admin.click("#export")
            saved = tmp_path / "download.zip"
            info.value.save_as(saved)
            names = zipfile.ZipFile(saved).namelist()
            assert "participants.csv" in names and "steps.csv" in names
        finally:
            browser.close()
    with study.sessions() as s:
        p = s.get(Participant, pid)
        assert (p.status, p.excluded_reason) == ("excluded", "researcher's own test run")
