"""Helpers of the study tests: a real SQLite study app (participant + admin routes) and a stand-in
for the game's writes when a test is about the journey, not the game (the browser test plays the
real game)."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import yaml
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi.testclient import TestClient
from ida_study.app.main import install_study
from ida_study.store.db import make_engine
from ida_study.store.models import Block, Episode, Participant
from ida_study.store.settings import Settings
from ida_study.study import journey
from ida_study.study.setup import StudyContext, open_study
from sqlalchemy import select

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "study_protocols" / "demo.yaml"
PAPER = ROOT / "study_protocols" / "paper_study.yaml"
SHOWCASE = ROOT / "study_protocols" / "showcase.yaml"
LEGACY = ROOT / "tests" / "protocols" / "legacy_demo.yaml"  # the demo without flow: (derived)
ADMIN = "test-admin-token"
AUTH = {"Authorization": f"Bearer {ADMIN}"}


def write_protocol(tmp_path: Path, base: Path = DEMO, name: str = "study.yaml", **changes) -> Path:
    """A copy of ``base`` with top-level ``changes`` applied."""
    data = yaml.safe_load(base.read_text())
    data.update(changes)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def edit_protocol(tmp_path: Path, base: Path, edit, name: str = "edited.yaml") -> Path:
    """A copy of ``base`` changed by ``edit(data)`` (the parsed YAML, changed in place)."""
    data = yaml.safe_load(base.read_text())
    edit(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def page_of(data: dict, page_id: str) -> dict:
    """The flow page with this id in parsed protocol YAML."""
    return next(p for p in data["flow"] if p.get("id", p["kind"]) == page_id)


def no_waits(data: dict) -> None:
    """Drop min_seconds and timeouts (tests that walk a protocol do not wait for the clock)."""
    for page in data["flow"]:
        page.pop("min_seconds", None)
        page.pop("timeout_seconds", None)


def fast_paper(tmp_path: Path) -> Path:
    """paper_study.yaml without its 10 s reading time (the same pages otherwise)."""
    return edit_protocol(tmp_path, PAPER, no_waits, "paper.yaml")


def make_app(tmp_path: Path, protocol: Path = DEMO, db: str | None = None, **settings) -> tuple[FastAPI, StudyContext]:
    """The study routes on a real SQLite file, or the database ``db`` (a URL, e.g. the ``db_url``
    fixture's; no game: tests that need it use create_app)."""
    s = Settings(db=db or f"sqlite:///{tmp_path / 'study.db'}", protocol=protocol, admin_token=ADMIN, **settings)
    engine = make_engine(s.db)
    study = open_study(s, engine)
    app = FastAPI()
    install_study(app, study)
    app.mount("/static", StaticFiles(directory=s.web_dir), name="static")
    return app, study


def client_for(app: FastAPI) -> TestClient:
    return TestClient(app, follow_redirects=False)


def enrol(client: TestClient, study: StudyContext, pid: str | None = None) -> str:
    """Open the study's open link (with a recruiting-site id) and return the participant token."""
    with study.sessions() as session:
        from ida_study.study.links import open_link_for

        link = open_link_for(session, study.current_version(session))
        session.commit()
        token = link.token
    url = f"/s/{token}" + (f"?PROLIFIC_PID={pid}" if pid else "")
    r = client.get(url)
    assert r.status_code == 303, r.text
    return r.headers["location"].rsplit("/", 1)[1]


def play_block(study: StudyContext, token: str, outcomes: list[str] | None = None) -> None:
    """Write what the game writes for the current block (a Block row, its episodes), then finish it."""
    with study.sessions() as session, session.begin():
        p = session.scalars(select(Participant).where(Participant.token == token)).one()
        spec = journey.current_block(session, p)
        assert spec is not None, f"participant is at {p.state}, not in a block"
        block = Block(participant_id=p.id, kind=spec.kind, index=spec.block_index, condition_id=spec.condition_id,
                      label=spec.label, n_episodes=spec.n_episodes)
        session.add(block)
        session.flush()
        outs = outcomes or ["timeout"] * spec.n_episodes
        for i, outcome in enumerate(outs):
            session.add(Episode(participant_id=p.id, block_id=block.id, index_in_block=i,
                                is_practice=spec.kind == "practice", condition_id=spec.condition_id, mode=spec.mode,
                                gamma=spec.gamma, goal_space=spec.goal_space, seed=spec.seed + i, pad_x=0.0,
                                outcome=outcome, total_return=-10.0, steps=spec.step_limit, interventions=0,
                                ended_at=datetime.now(UTC)))
        session.flush()
        journey.finish_block(session, p)


def answer_for(item: dict, value: int = 5) -> dict | None:
    """A valid answer to one item of a questionnaire view (attention checks aside)."""
    kind = item["kind"]
    if kind == "likert":
        return {"item_id": item["id"], "value": min(max(value, item["scale_min"]), item["scale_max"])}
    if kind == "slider":
        return {"item_id": item["id"], "value": 50}
    if kind == "number":
        return {"item_id": item["id"], "value": item["min"] if item["min"] is not None else 1}
    if kind == "choice":
        if item["multiple"]:
            return {"item_id": item["id"], "choices": item["options"][:1]}
        return {"item_id": item["id"], "choice": item["options"][0]}
    if kind == "ranking":
        return {"item_id": item["id"], "ranking": list(reversed(item["options"]))}
    return {"item_id": item["id"], "text": "fine"}


def answers_for(view: dict, value: int = 5, **overrides) -> dict:
    """A complete answer payload for the questionnaire page in ``view`` (``overrides``: item id -> answer)."""
    q = view["questionnaire"]
    answers = []
    for item in q["items"]:
        a = overrides.get(item["id"]) or answer_for(item, value)
        answers.append({"item_id": item["id"], **{k: v for k, v in a.items() if k != "item_id"}})
    return {"page": view["page"]["index"], "answers": answers}


INPUT_DETAIL = {"device": "keyboard", "passed": ["left", "right", "main"]}
# What a desktop browser reports to the device gate (a 1280x720 window, a mouse, no touch screen).
DESKTOP = {"width": 1280, "height": 720, "screen_width": 1920, "screen_height": 1080, "max_touch_points": 0,
           "fine_pointer": True, "hover": True, "mobile": False, "user_agent": "Mozilla/5.0 (X11; Linux x86_64)"}


def pass_gate(client: TestClient, token: str) -> dict:
    """Pass the device gate as a desktop browser; returns the new view."""
    r = client.post(f"/api/p/{token}/device", json=DESKTOP)
    assert r.status_code == 200 and r.json()["device_ok"], r.text
    return r.json()["view"]


def step(client: TestClient, study: StudyContext, token: str, view: dict):
    """Do what the current page asks (the stand-in game plays a block); returns the response or None."""
    state = view["state"]
    page = view.get("page", {}).get("index")
    if view.get("device_gate") and state not in journey.TERMINAL:
        return client.post(f"/api/p/{token}/device", json=DESKTOP)
    if state == "consent":
        return client.post(f"/api/p/{token}/consent", json={"agree": True})
    if state == "text":
        return client.post(f"/api/p/{token}/advance", json={"page": page})
    if state == "input_check":
        return client.post(f"/api/p/{token}/advance", json={"page": page, "detail": INPUT_DETAIL})
    if state in ("practice", "block"):
        play_block(study, token)
        return None
    return client.post(f"/api/p/{token}/answers", json=answers_for(view))


def walk(client: TestClient, study: StudyContext, token: str, until: str | None = None,
         until_page: str | None = None) -> dict:
    """Walk the journey through the API (and the stand-in game) until state ``until`` or the page
    with id ``until_page`` (or the end)."""
    view = client.get(f"/api/p/{token}/state").json()
    while (view["state"] != until and view["state"] not in journey.TERMINAL
           and (until_page is None or view["page"]["id"] != until_page)):
        r = step(client, study, token, view)
        if r is None:
            view = client.get(f"/api/p/{token}/state").json()
            continue
        assert r.status_code == 200, r.text
        view = r.json()["view"]
    return view
