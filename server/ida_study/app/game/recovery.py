"""Closing what an unclean stop left open: episodes without an outcome, connections never closed.

A server killed with SIGKILL (or a power cut) leaves the rows of its live games open. At the next
start, before the first connection, `recover` closes them from what was stored: every open episode
becomes ``aborted`` with the step count, return and interventions of its stored step rows and the
time of its last stored step; every open connection is closed at its participant's last stored
activity on it, with the reason `UNCLEAN_STOP`. Counterbalancing then counts those participants
by the ordinary stale rule (`ida_study.study.assignment.Presence`). One server per database: a
second server started on a database another one is serving would close that one's live rows.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import Integer, cast, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from ida_study.store.db import session_factory, transaction
from ida_study.store.models import Connection, Episode, Step
from ida_study.study.assignment import as_utc

log = logging.getLogger("ida_study.recovery")

ABORTED = "aborted"
UNCLEAN_STOP = "server stopped uncleanly (closed at the next start)"


def close_open_episodes(session: Session, *where) -> list[int]:
    """Close the open episodes matching ``where`` (all open ones without) as aborted, from their
    stored steps: steps = their rows, total_return and interventions summed from them, ended at the
    last stored step's server time (or the episode's start when none was stored). Returns their ids."""
    stmt = (
        select(Episode.id, Episode.started_at, func.count(Step.id), func.sum(Step.reward),
               func.sum(cast(Step.intervened, Integer)), func.max(Step.server_ts))
        .outerjoin(Step, Step.episode_id == Episode.id)
        .where(Episode.outcome.is_(None), *where)
        .group_by(Episode.id, Episode.started_at)
    )
    closed = []
    for episode_id, started_at, n, total, interventions, last_ts in session.execute(stmt).all():
        ended = datetime.fromtimestamp(last_ts, UTC) if last_ts is not None else as_utc(started_at)
        session.execute(
            update(Episode).where(Episode.id == episode_id, Episode.outcome.is_(None))
            .values(outcome=ABORTED, steps=int(n), total_return=float(total or 0.0),
                    interventions=int(interventions or 0), ended_at=ended)
        )
        closed.append(episode_id)
    return closed


def close_open_connections(session: Session, reason: str = UNCLEAN_STOP) -> list[int]:
    """Close every open connection at the last activity stored while it was open (the latest start
    or end of its participant's episodes between its opening and the participant's next connection),
    else at its opening. Run after `close_open_episodes`, so aborted episodes have their end."""
    open_conns = session.scalars(select(Connection).where(Connection.closed_at.is_(None))).all()
    closed = []
    for conn in open_conns:
        opened = as_utc(conn.opened_at)
        later = session.scalar(
            select(func.min(Connection.opened_at))
            .where(Connection.participant_id == conn.participant_id, Connection.opened_at > conn.opened_at)
        )
        episodes = select(func.max(func.coalesce(Episode.ended_at, Episode.started_at))).where(
            Episode.participant_id == conn.participant_id, Episode.started_at >= conn.opened_at)
        if later is not None:
            episodes = episodes.where(Episode.started_at < later)
        last = session.scalar(episodes)
        conn.closed_at = max(opened, as_utc(last)) if last is not None else opened
        conn.close_reason = reason
        closed.append(conn.id)
    return closed


@dataclass(frozen=True)
class Recovered:
    episodes: list[int]
    connections: list[int]


def recover(engine: Engine) -> Recovered:
    """Close what a previous, uncleanly stopped server left open (see the module docstring)."""
    with transaction(session_factory(engine)) as session:
        episodes = close_open_episodes(session)
        session.flush()
        connections = close_open_connections(session)
    if episodes or connections:
        log.warning("the last stop was unclean: closed %d open connection(s) and %d open episode(s) "
                    "(stored as aborted with their stored steps)", len(connections), len(episodes))
    return Recovered(episodes, connections)
