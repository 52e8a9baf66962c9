"""Replays: a stored episode re-simulated from its seed and stored actions is the flight that was played."""

from __future__ import annotations

from pathlib import Path

import pytest
from browser_support import sign_in, wait_until
from fastapi.testclient import TestClient
from game_support import FixedBlocks, LiveServer, add_participants, run_episode_over, spec, test_controller
from ida_study.app.main import create_app
from ida_study.store.models import Episode, Step
from ida_study.store.settings import Settings
from sqlalchemy import create_engine, select, update
from sqlalchemy.orm import Session

DEMO = Path(__file__).resolve().parents[1] / "study_protocols" / "demo.yaml"
AUTH = {"Authorization": "Bearer test-admin"}


def _app(tmp_path, mode="ida"):
    settings = Settings(db=f"sqlite:///{tmp_path / 'replay.db'}", protocol=DEMO, admin_token="test-admin")
    app = create_app(settings, controller=test_controller(), study=True, outcome_s=0.0,
                     blocks=FixedBlocks(spec(mode, n_episodes=1, steps_per_second=500, step_limit=200)))
    return settings, app


def test_replay_reproduces_the_played_frames_and_catches_tampering(tmp_path):
    settings, app = _app(tmp_path)
    (_pid, token), = add_participants(settings.db, 1)
    with TestClient(app) as client:
        with client.websocket_connect(f"/ws/game/{token}") as ws:
            ws.receive_json()
            played = run_episode_over(ws, main=0.4, side=0.3)
        ep_id = Session(create_engine(settings.db)).scalars(select(Episode.id)).one()
        assert client.get(f"/api/admin/episodes/{ep_id}/replay").status_code == 401
        assert client.get("/api/admin/episodes/999/replay", headers=AUTH).status_code == 404
        body = client.get(f"/api/admin/episodes/{ep_id}/replay", headers=AUTH).json()
        assert body["matches"] is True and body["max_obs_error"] < 1e-6
        assert body["episode"]["terrain"] == played["episode"]["terrain"]
        assert [f["obs"] for f in body["frames"]] == [f["obs"] for f in played["frames"]]
        assert [f["lander"] for f in body["frames"]] == [f["lander"] for f in played["frames"]]

        with Session(create_engine(settings.db)) as s, s.begin():  # a corrupted action in the store
            s.execute(update(Step).where(Step.episode_id == ep_id, Step.t == 10).values(exec_side=-1.0, exec_main=1.0))
        tampered = client.get(f"/api/admin/episodes/{ep_id}/replay", headers=AUTH).json()
        assert tampered["matches"] is False and tampered["max_obs_error"] > 1e-3


@pytest.mark.browser
def test_replay_page_draws_the_episode(tmp_path):
    from browser_support import CHROMIUM, CHROMIUM_ARGS, require_chromium
    from test_browser_game import ARTIFACTS

    require_chromium()
    from playwright.sync_api import sync_playwright

    settings, app = _app(tmp_path, mode="pilot")
    (_pid, token), = add_participants(settings.db, 1)
    with TestClient(app) as client, client.websocket_connect(f"/ws/game/{token}") as ws:
        ws.receive_json()
        run_episode_over(ws, main=0.3)
    ARTIFACTS.mkdir(exist_ok=True)
    app2 = create_app(settings, controller=test_controller(), study=True)  # the same database, served live
    with LiveServer(app2) as server, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page()
        sign_in(page, server.url, "test-admin")
        page.goto(f"{server.url}/static/replay.html?episode=1")
        wait_until(page, "window.replayReady === true")
        assert page.locator("#info").inner_text().startswith("stored steps reproduce the flight.")
        page.locator("#scrub").fill("40")
        page.screenshot(path=str(ARTIFACTS / "replay_step40.png"))
        browser.close()
