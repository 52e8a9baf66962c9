"""Balanced assignment: each newcomer gets the least-filled row of the protocol's order table.

A row's fill counts participants who completed it plus those still active and heard from recently
(within ``stale_after_s``, or with an open game connection: the one stale rule, `Presence`). Participants who went quiet for
longer are released (status abandoned; active again if they return), so dropouts do not leave
their rows looking full. Counting is by the actual
block sequence, across every version of the same protocol name, so fixing a typo in a consent
text (a new version) does not reset the balance.

Test participants are balanced apart: real participants' fill counts real participants only, and
`ida-study bots` fill theirs among bots, so a rehearsal never shifts the real study's balance.
Previews are never assigned (study/links.py) and never counted.
"""

from __future__ import annotations

import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ida_study.store.db import as_utc
from ida_study.store.models import Connection, Participant, ProtocolVersion
from ida_study.study.counterbalance import block_sequence, order_table
from ida_study.study.journey import mark_abandoned
from ida_study.study.protocol import Protocol


@dataclass(frozen=True)
class Assignment:
    order_index: int
    condition_order: list[str]  # condition id of each test block, in order
    seed: int


def least_filled(counts: Sequence[int]) -> int:
    """Index of the smallest count; ties go to the lowest index (deterministic, reproducible)."""
    if not counts:
        raise ValueError("the order table is empty")
    return min(range(len(counts)), key=lambda i: (counts[i], i))



@dataclass(frozen=True)
class Presence:
    """The one stale rule: who is still around for balanced assignment.

    A participant is *heard from* by a request or heartbeat (``last_seen_at``), while a game
    connection of theirs is open, and when it closed. An active participant not heard from for
    ``stale_after_s`` is stale: their order is released (`release_stale` marks them abandoned).
    """

    connected: frozenset[int]  # participants with an open game connection
    last_closed: dict[int, datetime]  # per participant: when their latest closed connection closed

    @classmethod
    def load(cls, session: Session) -> Presence:
        connected = frozenset(session.scalars(select(Connection.participant_id).where(Connection.closed_at.is_(None))))
        rows = session.execute(
            select(Connection.participant_id, func.max(Connection.closed_at))
            .where(Connection.closed_at.is_not(None)).group_by(Connection.participant_id)
        ).all()
        return cls(connected, {pid: as_utc(at) for pid, at in rows})

    def last_heard(self, p: Participant) -> datetime:
        seen = as_utc(p.last_seen_at)
        closed = self.last_closed.get(p.id)
        return seen if closed is None or closed < seen else closed

    def is_stale(self, p: Participant, cutoff: datetime) -> bool:
        """Active, no open game connection, and not heard from since ``cutoff``."""
        return p.status == "active" and p.id not in self.connected and self.last_heard(p) < cutoff


@dataclass
class OrderFill:
    """One row of the order table: who holds it."""

    completed: int = 0
    active: int = 0  # active and not stale
    stale: int = 0  # active but stale, or abandoned: released

    @property
    def filled(self) -> int:
        return self.completed + self.active


def order_fill(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None, test: bool = False
) -> list[OrderFill]:
    """Per row of ``protocol``'s order table, its completed, active and stale participants, counted
    by block sequence across every version of the protocol's name: real participants, or with
    ``test`` the bots."""
    now = now or datetime.now(UTC)
    cutoff = now - timedelta(seconds=stale_after_s)
    rows = [
        block_sequence(order, protocol.blocks_per_condition, protocol.block_repeat)
        for order in order_table(protocol)
    ]
    presence = Presence.load(session)
    fill = [OrderFill() for _ in rows]
    stmt = (
        select(Participant)
        .join(ProtocolVersion, Participant.protocol_version_id == ProtocolVersion.id)
        .where(ProtocolVersion.name == protocol.name,
               Participant.status.in_(("completed", "active", "abandoned")),
               Participant.test_kind == "bot" if test else Participant.test_kind.is_(None))
    )
    for p in session.scalars(stmt):
        try:
            row = fill[rows.index(list(p.condition_order))]
        except ValueError:
            continue  # enrolled under a version with a different design
        if p.status == "completed":
            row.completed += 1
        elif p.status == "abandoned" or presence.is_stale(p, cutoff):
            row.stale += 1
        else:
            row.active += 1
    return fill


def order_counts(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None, test: bool = False
) -> list[int]:
    """How many participants fill each row of ``protocol``'s order table (completed + recently
    active): real participants, or with ``test`` the bots."""
    return [row.filled for row in order_fill(session, protocol, stale_after_s, now, test=test)]


def release_stale(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None
) -> list[int]:
    """Mark active participants of ``protocol`` that are stale (`Presence.is_stale`) as abandoned;
    returns their ids. They become active again if they come back."""
    now = now or datetime.now(UTC)
    cutoff = now - timedelta(seconds=stale_after_s)
    presence = Presence.load(session)
    stmt = (
        select(Participant)
        .join(ProtocolVersion, Participant.protocol_version_id == ProtocolVersion.id)
        .where(ProtocolVersion.name == protocol.name, Participant.status == "active")
    )
    released = []
    for p in session.scalars(stmt):
        if presence.is_stale(p, cutoff):
            mark_abandoned(session, p, (now - presence.last_heard(p)).total_seconds())
            released.append(p.id)
    return released


def assign(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None, test: bool = False
) -> Assignment:
    """Choose the least-filled order for a newcomer, with a fresh random seed.

    Call it and insert the participant in one transaction under the server's assignment lock,
    so two arrivals at the same moment do not both see the same counts.
    """
    release_stale(session, protocol, stale_after_s, now)
    counts = order_counts(session, protocol, stale_after_s, now, test=test)
    idx = least_filled(counts)
    order = order_table(protocol)[idx]
    return Assignment(
        order_index=idx,
        condition_order=block_sequence(order, protocol.blocks_per_condition, protocol.block_repeat),
        seed=secrets.randbelow(2**31 - 1),
    )
