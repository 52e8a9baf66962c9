"""When a node (one ``ida-study serve`` on a shared database, the ``nodes`` table) counts as alive.

One rule, used by the node registry (app/nodes.py: which nodes' open games another node may close)
and by the readiness check (readiness.py: how many servers share this database). A node is *alive*
when it has not stopped cleanly and was heard from within `STALE_AFTER_BEATS` of its own heartbeat
intervals, by the database's clock on PostgreSQL (one clock for every node), else this machine's.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from sqlalchemy import func, inspect, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from ida_study.store.db import as_utc
from ida_study.store.models import Node

STALE_AFTER_BEATS = 3  # a node whose heartbeat is older than this many of its intervals is stale


def db_now(session: Session) -> datetime:
    """Now by the database's clock on PostgreSQL (one clock for every node), else this machine's."""
    if session.get_bind().dialect.name == "postgresql":
        return as_utc(session.scalar(select(func.clock_timestamp())))
    return datetime.now(UTC)


def stale_window(node: Node) -> timedelta:
    return timedelta(seconds=STALE_AFTER_BEATS * node.heartbeat_s)


def is_alive(node: Node, now: datetime) -> bool:
    """Not stopped, and heard from within its stale window."""
    return node.stopped_at is None and now - as_utc(node.heartbeat_at) <= stale_window(node)


def node_status(node: Node, now: datetime) -> str:
    """``alive``, ``stale`` (stopped answering: killed, hung or cut off) or ``stopped`` (cleanly)."""
    if node.stopped_at is not None:
        return "stopped"
    return "alive" if is_alive(node, now) else "stale"


def live_node_names(engine: Engine) -> list[str]:
    """The names of the nodes alive on this database now; [] where it has no nodes table yet (a new
    file, or a schema before migration 0005). Reads only."""
    if not inspect(engine).has_table(Node.__tablename__):
        return []
    with Session(engine) as session:
        now = db_now(session)
        return sorted(n.name for n in session.scalars(select(Node)) if is_alive(n, now))
