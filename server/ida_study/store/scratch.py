"""Rows that measured steps hang on: one protocol version, participant and block, and episodes.

For measurements on an empty database (the readiness check's bytes per step row, the store
writer's benchmark), never for a study's data.
"""

from __future__ import annotations

from sqlalchemy.engine import Engine

from ida_study.store.db import session_factory
from ida_study.store.models import Block, Episode, Participant, ProtocolVersion


def scratch_episodes(engine: Engine, name: str, n: int = 1) -> list[int]:
    """Make a protocol version and a participant named ``name`` with one block of ``n`` IDA
    episodes; returns the episodes' ids."""
    with session_factory(engine)() as s, s.begin():
        v = ProtocolVersion(name=name, version="1", content_hash="0" * 64, snapshot=f"name: {name}")
        s.add(v)
        s.flush()
        p = Participant(token=name, protocol_version_id=v.id, order_index=0, condition_order=["c"], seed=0)
        s.add(p)
        s.flush()
        b = Block(participant_id=p.id, kind="test", index=0, condition_id="c", label="A", n_episodes=n)
        s.add(b)
        s.flush()
        episodes = [Episode(participant_id=p.id, block_id=b.id, index_in_block=i, condition_id="c", mode="ida",
                            seed=i, pad_x=0.0) for i in range(n)]
        s.add_all(episodes)
        s.flush()
        return [e.id for e in episodes]
