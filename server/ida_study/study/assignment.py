"""Balanced assignment: each newcomer gets the least-filled row of the protocol's order table.

A row's fill counts participants who completed it plus those still active and seen recently
(within ``stale_after_s``, or with an open game connection). Participants who went quiet for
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

from sqlalchemy import select
from sqlalchemy.orm import Session

from ida_study.app.models import Connection, Participant, ProtocolVersion
from ida_study.study.counterbalance import block_sequence, order_table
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


def _as_utc(ts: datetime) -> datetime:
    # SQLite hands back naive datetimes even for timezone-aware columns.
    return ts if ts.tzinfo is not None else ts.replace(tzinfo=UTC)


def order_counts(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None, test: bool = False
) -> list[int]:
    """How many participants fill each row of ``protocol``'s order table (completed + recently
    active): real participants, or with ``test`` the bots."""
    now = now or datetime.now(UTC)
    cutoff = now - timedelta(seconds=stale_after_s)
    rows = [
        block_sequence(order, protocol.blocks_per_condition, protocol.block_repeat)
        for order in order_table(protocol)
    ]
    connected = set(
        session.scalars(select(Connection.participant_id).where(Connection.closed_at.is_(None)))
    )
    counts = [0] * len(rows)
    stmt = (
        select(Participant)
        .join(ProtocolVersion, Participant.protocol_version_id == ProtocolVersion.id)
        .where(ProtocolVersion.name == protocol.name, Participant.status.in_(("completed", "active")),
               Participant.test_kind == "bot" if test else Participant.test_kind.is_(None))
    )
    for p in session.scalars(stmt):
        if p.status == "active" and _as_utc(p.last_seen_at) < cutoff and p.id not in connected:
            continue  # stale: released
        try:
            counts[rows.index(list(p.condition_order))] += 1
        except ValueError:
            continue  # enrolled under a version with a different design
    return counts


def release_stale(
    session: Session, protocol: Protocol, stale_after_s: float, now: datetime | None = None
) -> list[int]:
    """Mark active participants of ``protocol`` idle past ``stale_after_s`` (and not connected) as
    abandoned; returns their ids. They become active again if they come back."""
    from ida_study.study.journey import mark_abandoned

    now = now or datetime.now(UTC)
    cutoff = now - timedelta(seconds=stale_after_s)
    connected = set(
        session.scalars(select(Connection.participant_id).where(Connection.closed_at.is_(None)))
    )
    stmt = (
        select(Participant)
        .join(ProtocolVersion, Participant.protocol_version_id == ProtocolVersion.id)
        .where(ProtocolVersion.name == protocol.name, Participant.status == "active")
    )
    released = []
    for p in session.scalars(stmt):
        seen = _as_utc(p.last_seen_at)
        if seen < cutoff and p.id not in connected:
            mark_abandoned(session, p, (now - seen).total_seconds())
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
