"""Enrolment is race-free across processes (several servers on one database): processes enrolling
at the same moment keep the balanced assignment exact, a single-use link enrols one participant,
and one recruiting-site id one participant. On SQLite (BEGIN IMMEDIATE) and PostgreSQL (row locks)."""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from pathlib import Path

from ida_study.store.db import init_db, make_engine, session_factory
from ida_study.store.models import Link, Participant
from ida_study.study.counterbalance import order_table
from ida_study.study.links import create_single_links, enrol, open_link_for
from ida_study.study.setup import register_protocol
from sqlalchemy import select

PAPER = Path(__file__).resolve().parents[1] / "study_protocols" / "paper_study.yaml"
N_PROC, PER_PROC = 4, 6


def _worker(url: str, visits: list[tuple[str, str | None]], barrier, out) -> None:
    """Open each (link token, recruiting-site id) in turn, one transaction each, once every
    process is ready."""
    engine = make_engine(url)
    factory = session_factory(engine)
    barrier.wait()
    made = []
    for token, ext in visits:
        with factory() as session:
            link = session.scalars(select(Link).where(Link.token == token)).one()
            p, created = enrol(session, link, ext, "race-test", stale_after_s=3600)
            session.commit()
            made.append((p.id, created))
    engine.dispose()
    out.put(made)


def _race(url: str, plan) -> list[list[tuple[int, bool]]]:
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(len(plan)), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(url, visits, barrier, out)) for visits in plan]
    for p in procs:
        p.start()
    results = [out.get(timeout=180) for _ in procs]
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    return results


def test_processes_racing_enrolment_keep_assignment_balanced_and_links_single(db_url):
    engine = make_engine(db_url)
    init_db(engine)
    factory = session_factory(engine)
    with factory() as session, session.begin():
        version, protocol, _ = register_protocol(session, PAPER)
        open_token = open_link_for(session, version).token
        single = create_single_links(session, version, 1, "lab")[0].token
    # every process: the single-use link, then the open link with ids of its own, then the open
    # link with one id that every process brings
    plan = [[(single, None), *[(open_token, f"proc{k}-{i}") for i in range(PER_PROC)], (open_token, "shared")]
            for k in range(N_PROC)]
    results = _race(db_url, plan)
    assert len({made[0][0] for made in results}) == 1  # the single-use link: one participant...
    assert sum(made[0][1] for made in results) == 1  # ...created once
    assert len({made[-1][0] for made in results}) == 1 and sum(made[-1][1] for made in results) == 1
    with factory() as session:
        ps = list(session.scalars(select(Participant)))
    assert len(ps) == 1 + N_PROC * PER_PROC + 1
    counts = Counter(p.order_index for p in ps)
    n_rows = len(order_table(protocol))
    # least-filled assignment, when enrolments see each other, never lets a row get two ahead
    assert max(counts.values()) - min(counts.get(i, 0) for i in range(n_rows)) <= 1, counts
    engine.dispose()
