"""Closing what an unclean stop left open: episodes without an outcome, connections never closed.

A server killed with SIGKILL (or a power cut) leaves the rows of its live games open. `recover`
closes them from what was stored: every open episode becomes ``aborted`` with the step count,
return and interventions of its stored step rows and the time of its last stored step; every open
connection is closed at its participant's last stored activity on it, with the reason
`UNCLEAN_STOP`. Counterbalancing then counts those participants by the ordinary stale rule
(`ida_study.study.assignment.Presence`).

Several servers (*nodes*, app/nodes.py) may share one database, each owning the connections and
episodes it runs (``node_id``). So a node closes only what cannot be live: at its start (before
the first connection), rows without a node (made before revision 0005), its own previous life's
and those of stale nodes; while it runs, stale nodes' rows, every heartbeat and when a
participant of one reconnects to it. ``recover(engine)`` without ``node_ids`` closes every open
row (one server, no registry: the tests and tools that want the old behaviour).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import Integer, cast, func, or_, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from ida_study.store.db import as_utc, session_factory, transaction
from ida_study.store.models import Connection, Episode, Step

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


def close_open_connections(session: Session, reason: str = UNCLEAN_STOP, *where) -> list[int]:
    """Close every open connection matching ``where`` (all without) at the last activity stored
    while it was open (the latest start or end of its participant's episodes between its opening
    and the participant's next connection), else at its opening. Run after `close_open_episodes`,
    so aborted episodes have their end."""
    open_conns = session.scalars(select(Connection).where(Connection.closed_at.is_(None), *where)).all()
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


def owned_by(model, node_ids: Sequence[int] | None, unowned: bool = False):
    """The where-clauses for rows of ``model`` (Episode or Connection) run by ``node_ids`` (and
    those without a node, when ``unowned``); none at all when ``node_ids`` is None (every row)."""
    if node_ids is None:
        return ()
    clauses = [model.node_id.in_(list(node_ids))] if node_ids else []
    if unowned:
        clauses.append(model.node_id.is_(None))
    return (or_(*clauses),) if clauses else (model.id.is_(None),)  # nothing matches


def close_rows(session: Session, node_ids: Sequence[int] | None, *, unowned: bool = False,
               reason: str = UNCLEAN_STOP, where_episodes=(), where_connections=()) -> Recovered:
    """In ``session``: close the open episodes (as aborted) and then connections of ``node_ids``
    (see `owned_by`), narrowed by the extra where-clauses."""
    episodes = close_open_episodes(session, *owned_by(Episode, node_ids, unowned), *where_episodes)
    session.flush()
    connections = close_open_connections(session, reason, *owned_by(Connection, node_ids, unowned),
                                         *where_connections)
    return Recovered(episodes, connections)


def recover(engine: Engine, node_ids: Sequence[int] | None = None, *, unowned: bool = True,
            reason: str = UNCLEAN_STOP) -> Recovered:
    """Close what uncleanly stopped servers left open: the rows of ``node_ids`` and (``unowned``)
    those without a node; every open row when ``node_ids`` is None (see the module docstring)."""
    with transaction(session_factory(engine)) as session:
        got = close_rows(session, node_ids, unowned=unowned, reason=reason)
    if got.episodes or got.connections:
        log.warning("the last stop was unclean: closed %d open connection(s) and %d open episode(s) "
                    "(stored as aborted with their stored steps)", len(got.connections), len(got.episodes))
    return got
