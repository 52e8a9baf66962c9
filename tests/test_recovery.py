"""Recovery at start: rows an unclean stop left open are closed from what was stored, and the
stale rule (one definition, `Presence`) then releases their participants' orders."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from fastapi.testclient import TestClient
from game_support import add_participants, settings_for
from ida_study.app.game.recovery import UNCLEAN_STOP, close_open_episodes, recover
from ida_study.app.main import create_app
from ida_study.store.db import init_db, make_engine, session_factory
from ida_study.store.models import STEP_FIELDS, Block, Connection, Episode, Participant, Step
from ida_study.study.assignment import Presence
from sqlalchemy import select

T0 = datetime(2026, 3, 1, 12, 0, tzinfo=UTC)


def _step(episode_id: int, t: int, at: datetime, reward: float = -1.0, intervened: bool = False) -> Step:
    values = {name: 0.0 for name in STEP_FIELDS}
    values.update(t=t, intervened=intervened, reward=reward, input_seq=t, server_ts=at.timestamp())
    return Step(episode_id=episode_id, **values)


def _crashed_db(db_url: str) -> dict:
    """What kill -9 leaves: participant A mid-episode (37 steps stored) on an open connection after an
    earlier closed one; participant B's finished episode and open connection; an episode with no step."""
    (a, _), (b, _), (c, _) = add_participants(db_url, 3)
    engine = make_engine(db_url)
    with session_factory(engine)() as s, s.begin():
        blocks = {}
        for pid in (a, b, c):
            blocks[pid] = Block(participant_id=pid, kind="test", index=0, condition_id="c", label="B", n_episodes=3)
            s.add(blocks[pid])
        s.add(Connection(participant_id=a, opened_at=T0 - timedelta(minutes=5), closed_at=T0 - timedelta(minutes=4),
                         close_reason="client closed"))
        s.add(Connection(participant_id=a, opened_at=T0))
        s.add(Connection(participant_id=b, opened_at=T0))
        s.flush()
        common = dict(index_in_block=0, condition_id="c", mode="ida", seed=1, pad_x=0.0)
        open_a = Episode(participant_id=a, block_id=blocks[a].id, started_at=T0 + timedelta(seconds=1), **common)
        done_b = Episode(participant_id=b, block_id=blocks[b].id, started_at=T0 + timedelta(seconds=1),
                         outcome="landed", steps=5, ended_at=T0 + timedelta(seconds=9), **common)
        empty_c = Episode(participant_id=c, block_id=blocks[c].id, started_at=T0 + timedelta(seconds=2), **common)
        s.add_all([open_a, done_b, empty_c])
        s.flush()
        for t in range(37):
            s.add(_step(open_a.id, t, T0 + timedelta(seconds=2 + t / 50), intervened=t % 10 == 0))
        ids = dict(a=a, b=b, c=c, open_a=open_a.id, done_b=done_b.id, empty_c=empty_c.id)
    engine.dispose()
    return ids


def test_recover_closes_open_rows_from_what_was_stored(tmp_path):
    db = f"sqlite:///{tmp_path / 'crash.db'}"
    ids = _crashed_db(db)
    engine = make_engine(db)
    init_db(engine)
    got = recover(engine)
    assert sorted(got.episodes) == sorted([ids["open_a"], ids["empty_c"]]) and len(got.connections) == 2
    with session_factory(engine)() as s:
        ep = s.get(Episode, ids["open_a"])
        assert (ep.outcome, ep.steps, ep.interventions) == ("aborted", 37, 4)
        assert ep.total_return == -37.0
        last_step = T0 + timedelta(seconds=2 + 36 / 50)
        assert abs(ep.ended_at.replace(tzinfo=UTC) - last_step) < timedelta(milliseconds=1)
        empty = s.get(Episode, ids["empty_c"])
        assert (empty.outcome, empty.steps) == ("aborted", 0)
        assert empty.ended_at.replace(tzinfo=UTC) == T0 + timedelta(seconds=2)
        assert s.get(Episode, ids["done_b"]).outcome == "landed"  # finished episodes are untouched
        conns = {c.participant_id: c for c in s.scalars(select(Connection).where(Connection.close_reason == UNCLEAN_STOP))}
        assert abs(conns[ids["a"]].closed_at.replace(tzinfo=UTC) - last_step) < timedelta(milliseconds=1)
        assert conns[ids["b"]].closed_at.replace(tzinfo=UTC) == T0 + timedelta(seconds=9)  # its episode's end
        assert s.scalar(select(Connection).where(Connection.closed_at.is_(None))) is None
        presence = Presence.load(s)
        assert presence.connected == frozenset()
        a = s.get(Participant, ids["a"])
        a.last_seen_at = T0 - timedelta(hours=1)
        assert presence.last_heard(a) == conns[ids["a"]].closed_at.replace(tzinfo=UTC)
        assert not presence.is_stale(a, cutoff=T0)  # heard from on the game until its last step
        assert presence.is_stale(a, cutoff=T0 + timedelta(seconds=3))
    assert recover(engine).episodes == []  # nothing left to do


def test_the_app_recovers_at_start_before_the_first_connection(tmp_path):
    settings = settings_for(tmp_path)
    ids = _crashed_db(settings.db)
    app = create_app(settings, study=False)
    with TestClient(app):
        with session_factory(app.state.engine)() as s:
            assert s.scalar(select(Episode).where(Episode.outcome.is_(None))) is None
            assert s.scalar(select(Connection).where(Connection.closed_at.is_(None))) is None
            assert s.get(Episode, ids["open_a"]).steps == 37


def test_close_open_episodes_filters(tmp_path):
    db = f"sqlite:///{tmp_path / 'crash.db'}"
    ids = _crashed_db(db)
    engine = make_engine(db)
    with session_factory(engine)() as s, s.begin():
        assert close_open_episodes(s, Episode.participant_id == ids["c"]) == [ids["empty_c"]]
        assert s.get(Episode, ids["open_a"]).outcome is None
