"""Make ``v0_1_0_study.db``: a study database written by release 0.1.0's own code (commit 61c74d0).

The migration tests upgrade a copy of that file and check every row. It was made with:

    git archive 61c74d0 | tar -x -C /tmp/v010
    PYTHONPATH=/tmp/v010/server:/tmp/v010/tests python tests/data/make_v0_1_0_db.py tests/data/v0_1_0_study.db

The participants walk the 0.1.0 API (its study_support helpers, on its demo protocol, which has
no ``flow:``) and stop at every kind of place a live study has people: consent, instructions,
input check, practice, a test block (first and later), the after-block questionnaire, the final
questionnaire, completed, declined and excluded; one enrolled through a single-use link. Step rows
come from 0.1.0's GameWriter. Not run by the tests (it needs the 0.1.0 checkout).
"""

import shutil
import sys
import tempfile
from pathlib import Path

from ida_study.app.game.writer import EpisodeHandle, GameWriter
from ida_study.store.models import STEP_FIELDS, Episode, Participant
from ida_study.study import journey
from ida_study.study.links import create_single_links
from sqlalchemy import select
from study_support import AUTH, answers_for, client_for, enrol, make_app, walk


def main(out: Path) -> None:
    tmp = Path(tempfile.mkdtemp())
    app, study = make_app(tmp)
    client = client_for(app)
    stops = {"consent": "consent", "instructions": "instructions", "input_check": "input_check",
             "practice": "practice", "block": "block"}
    for i, until in enumerate(stops.values()):
        walk(client, study, enrol(client, study, f"pid-{until}-{i}"), until=until)
    # a later block, the after-block questionnaire, the final questionnaire
    t = enrol(client, study, "pid-block2")
    view = walk(client, study, t, until="questionnaire")
    r = client.post(f"/api/p/{t}/answers", json=answers_for(view))
    assert r.status_code == 200, r.text
    walk(client, study, enrol(client, study, "pid-questionnaire"), until="questionnaire")
    walk(client, study, enrol(client, study, "pid-final"), until="final_questionnaire")
    for k in range(2):
        assert walk(client, study, enrol(client, study, f"pid-done-{k}"))["state"] == "completed"
    t = enrol(client, study, "pid-declined")
    assert client.post(f"/api/p/{t}/consent", json={"agree": False}).status_code == 200
    t = enrol(client, study, "pid-excluded")
    walk(client, study, t, until="block")
    with study.sessions() as session:
        pid = session.scalars(select(Participant.id).where(Participant.token == t)).one()
    r = client.post(f"/api/admin/participants/{pid}/exclude", json={"reason": "failed the input check twice"},
                    headers=AUTH)
    assert r.status_code == 200, r.text
    # a single-use link, used by one participant who reached the instructions
    with study.sessions() as session, session.begin():
        link = create_single_links(session, study.current_version(session), 2, note="lab sessions")[0]
        token = link.token
    r = client.get(f"/s/{token}")
    assert r.status_code == 303, r.text
    walk(client, study, r.headers["location"].rsplit("/", 1)[1], until="instructions")
    # step rows through the game's own writer: 3 steps for each finished episode
    writer = GameWriter(study.engine).start()
    with study.sessions() as session:
        episodes = session.scalars(select(Episode).order_by(Episode.id)).all()
    for ep in episodes:
        handle = EpisodeHandle()
        handle.id = ep.id
        rows = []
        for t_ in range(3):
            row = {f: 0.1 * (t_ + 1) for f in STEP_FIELDS}
            row.update(t=t_, intervened=t_ == 1, input_seq=t_, copilot_main=None if ep.mode == "pilot" else 0.5)
            rows.append((handle, row))
        writer.add_steps(rows)
    writer.stop()
    study.engine.dispose()
    with study.sessions() as session:
        states = sorted(p.state for p in session.scalars(select(Participant)))
    print("participants:", states, "episodes:", len(episodes), "steps:", writer.rows_written)
    assert journey  # the 0.1.0 journey module made every state above
    shutil.copy(tmp / "study.db", out)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
