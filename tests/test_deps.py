"""The routes' FastAPI dependencies (app/deps.py): the participant by token, the locks a change
holds and in which order, on a real SQLite file."""

from __future__ import annotations

import threading

from ida_study.app import deps
from ida_study.store.models import Participant
from sqlalchemy import select
from study_support import DESKTOP, client_for, enrol, make_app


class _Recording:
    """A lock that records, in ``events``, who took it while which other locks were held."""

    def __init__(self, name: str, events: list[tuple[str, str, frozenset[str]]], held: set[str]) -> None:
        self.name, self.events, self.held = name, events, held
        self._lock = threading.Lock()

    def __enter__(self):
        self._lock.acquire()
        self.events.append(("take", self.name, frozenset(self.held)))
        self.held.add(self.name)
        return self

    def __exit__(self, *exc) -> None:
        self.held.discard(self.name)
        self.events.append(("let go", self.name, frozenset(self.held)))
        self._lock.release()


def test_the_device_gate_takes_the_assignment_lock_before_the_participant_and_lets_go_before_answering(tmp_path):
    """Enrolment takes the assignment lock, then the database's write lock; the device gate (which may
    assign a reinstated participant afresh) must take them in the same order, or the two can wait on
    each other until SQLite's busy timeout fails one of them."""
    app, study = make_app(tmp_path)
    client = client_for(app)
    token = enrol(client, study, "pid-locks")
    events: list[tuple[str, str, frozenset[str]]] = []
    held: set[str] = set()
    study.assign_lock = _Recording("assign", events, held)
    participant_lock = _Recording("participant", events, held)
    study.participant_lock = lambda _token: participant_lock
    r = client.post(f"/api/p/{token}/device", json=DESKTOP)
    assert r.status_code == 200 and r.json()["device_ok"], r.text
    assert events == [("take", "assign", frozenset()), ("take", "participant", {"assign"}),
                      ("let go", "participant", {"assign"}), ("let go", "assign", frozenset())], events
    assert not held  # both let go by the time the answer came back


def test_an_unknown_or_overlong_token_is_a_404_with_the_participant_apis_error(tmp_path):
    app, study = make_app(tmp_path)
    client = client_for(app)
    for method, path, body in (("GET", "/api/p/{}/state", None), ("POST", "/api/p/{}/heartbeat", None),
                               ("POST", "/api/p/{}/consent", {"agree": True, "page": 0}),
                               ("POST", "/api/p/{}/quality", {"rtt_ms": [12.0]})):
        r = client.request(method, path.format("nobody"), json=body)
        assert r.status_code == 404 and r.json() == {"error": "no participant with token 'nobody'"}, (path, r.text)
        r = client.request(method, path.format("x" * 500), json=body)
        assert r.status_code == 404 and r.json() == {"error": "no participant with this token"}, (path, r.text)


def test_participant_for_change_locks_the_row_and_commits_nothing_itself(tmp_path):
    _app, study = make_app(tmp_path)
    with study.sessions() as session:
        p = Participant(token="tok-deps", protocol_version_id=study.protocol_version_id, condition_order=["A"],
                        order_index=0, seed=1, state="consent", status="active")
        session.add(p)
        session.commit()
    gen = deps.participant_for_change("tok-deps", study)
    session, p = next(gen)
    assert p.token == "tok-deps" and session.in_transaction()
    p.status = "changed-but-not-committed"
    gen.close()  # the route returned without committing
    with study.sessions() as fresh:
        assert fresh.scalars(select(Participant.status).where(Participant.token == "tok-deps")).one() == "active"
