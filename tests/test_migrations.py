"""The schema's history: a release-0.1.0 database upgrades with every row intact and its
participants carry on; a new database is made by the migrations; the migrations make exactly the
models' schema (the test that catches a model change without a migration); a newer schema is
refused. On SQLite and on a real PostgreSQL server (pg_support)."""

from __future__ import annotations

import shutil
from datetime import UTC, datetime
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from ida_study.cli import main
from ida_study.store import migrations as m
from ida_study.store.db import Base, init_db, make_engine
from sqlalchemy import MetaData, insert, inspect, select, text
from study_support import DEMO, client_for, make_app, walk

FIXTURE = Path(__file__).parent / "data" / "v0_1_0_study.db"  # made by tests/data/make_v0_1_0_db.py
RENAMED = {"instructions": "text", "final_questionnaire": "questionnaire"}


def _rows(engine, tables: MetaData) -> dict[str, list[dict]]:
    with engine.connect() as conn:
        return {t.name: [dict(r._mapping) for r in conn.execute(select(t).order_by(t.c.id))]
                for t in tables.sorted_tables}


def _plain(row: dict) -> dict:
    """The row with datetimes as naive UTC (SQLite hands back naive ones, PostgreSQL aware ones)."""
    return {k: v.astimezone(UTC).replace(tzinfo=None) if isinstance(v, datetime) and v.tzinfo else v
            for k, v in row.items()}


def _v010(db_url: str, tmp_path: Path) -> tuple[MetaData, dict[str, list[dict]]]:
    """The fixture's 0.1.0 database at ``db_url`` (a copy of the file, or its rows loaded into
    PostgreSQL tables made by revision 0001), with its tables (as 0.1.0 had them) and rows."""
    src = make_engine(f"sqlite:///{FIXTURE}")
    old = MetaData()
    old.reflect(src)
    rows = _rows(src, old)
    src.dispose()
    if db_url.startswith("sqlite"):
        shutil.copy(FIXTURE, db_url.removeprefix("sqlite:///"))
        return old, rows
    engine = make_engine(db_url)
    with engine.begin() as conn:
        command.upgrade(m.alembic_config(conn), "0001")
        conn.execute(text("DROP TABLE alembic_version"))  # as 0.1.0 left it: no alembic_version
        target = MetaData()
        target.reflect(conn)
        for t in old.sorted_tables:
            if rows[t.name]:
                conn.execute(insert(target.tables[t.name]), rows[t.name])
        for t in old.sorted_tables:  # the ids were given: move the sequences past them
            conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{t.name}', 'id'), "
                              f"coalesce((SELECT max(id) FROM {t.name}), 0) + 1, false)"))
    engine.dispose()
    return old, rows


def test_fixture_is_release_0_1_0():
    engine = make_engine(f"sqlite:///{FIXTURE}")
    with engine.connect() as conn:
        assert m.current_revision(conn) is None
        assert m._columns(conn) == m.columns_at("0001")
        states = set(conn.scalars(text("SELECT state FROM participants")))
    engine.dispose()
    assert {"consent", "instructions", "input_check", "practice", "block", "questionnaire",
            "final_questionnaire", "completed", "declined", "excluded"} <= states


def test_v010_database_upgrades_with_every_row_intact(db_url, tmp_path):
    old, before = _v010(db_url, tmp_path)
    engine = make_engine(db_url)
    change = init_db(engine)
    assert (change.before, change.after, change.stamped) == ("0001", m.head_revision(), True)
    if db_url.startswith("sqlite"):
        assert change.backup is not None and change.backup.exists()
    new = MetaData()
    new.reflect(engine)
    with engine.connect() as conn:
        assert m.current_revision(conn) == m.head_revision()
        for t in old.sorted_tables:
            cols = [new.tables[t.name].c[c.name] for c in t.columns]
            after = [dict(r._mapping) for r in conn.execute(select(*cols).order_by(cols[0].table.c.id))]
            want = before[t.name]
            if t.name == "participants":
                want = [{**r, "state": RENAMED.get(r["state"], r["state"])} for r in want]
            if t.name == "transitions":
                want = [{**r, "from_state": RENAMED.get(r["from_state"], r["from_state"]),
                         "to_state": RENAMED.get(r["to_state"], r["to_state"])} for r in want]
            assert len(after) == len(want) > 0 or t.name == "connections", t.name
            for a, w in zip(after, want, strict=True):
                assert _plain(a) == _plain(w), (t.name, a, w)
        # every participant is on the page their old state meant; answers and visits are placed
        placed = conn.execute(text("SELECT state, page_id FROM participants ORDER BY id")).all()
        assert all(page_id is not None for _s, page_id in placed)
        assert ("questionnaire", "final") in placed and ("questionnaire", "block[0]") in placed
        assert ("text", "instructions") in placed and ("block", "blocks[1]") in placed
        assert conn.scalar(text("SELECT count(*) FROM answers WHERE page_index IS NULL")) == 0
        assert conn.scalar(text("SELECT count(*) FROM page_visits")) > 0
        assert conn.scalar(text("SELECT count(*) FROM participants WHERE status = 'excluded' "
                                "AND excluded_reason LIKE 'schema upgrade%'")) == 0
    engine.dispose()


def test_upgraded_participants_carry_on_to_completion(tmp_path):
    """The 0.1.0 participants in the middle of the study finish it on today's server."""
    shutil.copy(FIXTURE, tmp_path / "study.db")
    app, study = make_app(tmp_path, DEMO)
    client = client_for(app)
    with study.engine.connect() as conn:
        active = conn.execute(text("SELECT token, state FROM participants WHERE status = 'active'")).all()
    assert len(active) >= 8
    for token, _state in active:
        assert walk(client, study, token)["state"] == "completed", token
    with study.engine.connect() as conn:
        n_done = conn.scalar(text("SELECT count(*) FROM participants WHERE status = 'completed'"))
    assert n_done == len(active) + 2  # the two that had completed under 0.1.0


def test_new_database_is_made_by_the_migrations(db_url, capsys):
    assert main(["db", "current", "--db", db_url]) == 1  # no file yet / an empty database
    capsys.readouterr()
    assert main(["db", "upgrade", "--db", db_url]) == 0
    assert "new, created at schema revision" in capsys.readouterr().out
    engine = make_engine(db_url)
    with engine.connect() as conn:
        assert "alembic_version" in inspect(conn).get_table_names()
        assert m.current_revision(conn) == m.head_revision()
    engine.dispose()
    assert main(["db", "current", "--db", db_url]) == 0
    assert capsys.readouterr().out.strip() == f"{m.head_revision()} (head)"
    assert main(["db", "history"]) == 0
    assert "0001 -> 0002" in capsys.readouterr().out


def test_migrations_make_exactly_the_models(db_url):
    """Parity: autogenerate finds nothing to do after the migrations. Fails when a model changed
    without a migration (docs/database.md: adding a migration)."""
    engine = make_engine(db_url)
    init_db(engine)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        diff = compare_metadata(ctx, Base.metadata)
    engine.dispose()
    assert diff == [], f"the models differ from the migrations' schema: {diff}"


def test_newer_schema_is_refused(db_url, capsys):
    engine = make_engine(db_url)
    init_db(engine)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    with pytest.raises(m.SchemaError, match="newer release"):
        init_db(engine)
    engine.dispose()
    assert main(["db", "current", "--db", db_url]) == 2
    assert "9999" in capsys.readouterr().err


def test_a_database_of_something_else_is_refused(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'other.db'}")
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE participants (id INTEGER PRIMARY KEY, name TEXT)"))
    with pytest.raises(m.SchemaError, match="match no schema"):
        init_db(engine)
    engine.dispose()


def test_read_only_commands_ask_for_an_upgrade_first(tmp_path, capsys):
    db = tmp_path / "old.db"
    shutil.copy(FIXTURE, db)
    assert main(["export", "--db", f"sqlite:///{db}", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "older than this software's" in err and "ida-study db upgrade --db" in err
    assert not (tmp_path / "out").exists()
    assert main(["db", "upgrade", "--db", f"sqlite:///{db}"]) == 0
    assert main(["export", "--db", f"sqlite:///{db}", "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "page_visits.csv").exists()


def test_0005_adds_the_nodes_with_every_row_intact(db_url, tmp_path):
    """Revision 0005 (several servers): a 0004 study database with games in it upgrades with its
    connections and episodes intact and owned by no node; the next start closes those left open."""
    from ida_study.app.nodes import NodeRegistry

    old, _rows_010 = _v010(db_url, tmp_path)
    engine = make_engine(db_url)
    with engine.begin() as conn:
        if m.current_revision(conn) is None:
            command.stamp(m.alembic_config(conn), "0001")
        command.upgrade(m.alembic_config(conn), "0004")
        conn.execute(text("INSERT INTO connections (participant_id, opened_at) "
                          "SELECT id, created_at FROM participants WHERE status = 'active'"))
    tables = MetaData()
    tables.reflect(engine, only=["connections", "episodes", "steps"])
    before = _rows(engine, tables)
    assert before["connections"] and before["episodes"]
    change = init_db(engine)
    assert (change.before, change.after) == ("0004", m.head_revision())
    new = MetaData()
    new.reflect(engine, only=["connections", "episodes", "steps", "nodes"])
    with engine.connect() as conn:
        for name in ("connections", "episodes", "steps"):
            t = new.tables[name]
            cols = [t.c[c.name] for c in tables.tables[name].columns]
            after = [dict(r._mapping) for r in conn.execute(select(*cols).order_by(t.c.id))]
            assert [_plain(a) for a in after] == [_plain(b) for b in before[name]], name
        for name in ("connections", "episodes"):
            assert conn.scalar(text(f"SELECT count(*) FROM {name} WHERE node_id IS NOT NULL")) == 0
        assert conn.scalar(text("SELECT count(*) FROM nodes")) == 0
    registry = NodeRegistry(engine, "first", 8000)
    registry.register()
    got = registry.recover_at_start()  # rows of no node: left by a server before 0005, closed
    assert len(got.connections) == len(before["connections"])
    with engine.connect() as conn:
        assert conn.scalar(text("SELECT count(*) FROM connections WHERE closed_at IS NULL")) == 0
    if not db_url.startswith("sqlite"):  # downgrade where possible (SQLite: the backup copy)
        with engine.begin() as conn:
            command.downgrade(m.alembic_config(conn), "0004")
        with engine.connect() as conn:
            assert "nodes" not in inspect(conn).get_table_names()
            assert "node_id" not in {c["name"] for c in inspect(conn).get_columns("episodes")}
            assert conn.scalar(text("SELECT count(*) FROM episodes")) == len(before["episodes"])
    engine.dispose()
