"""Database engine and sessions (SQLAlchemy 2). SQLite runs in WAL mode with foreign keys on.

The tables are made and upgraded by the migrations (`init_db`; docs/database.md), never by
``create_all``; `begin_write` makes a read-then-write transaction safe across processes."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker

from ida_study.store.migrations import SchemaChange, ensure_schema


class Base(DeclarativeBase):
    pass


def make_engine(url: str) -> Engine:
    """Engine for ``url``; SQLite files get WAL journaling, NORMAL sync and foreign keys."""
    kwargs = {}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"check_same_thread": False}
    engine = create_engine(url, **kwargs)
    if engine.dialect.name == "sqlite":

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):  # pragma: no cover - trivial
            cur = dbapi_conn.cursor()
            if ":memory:" not in url:
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=5000")
            cur.close()

    return engine


def init_db(engine: Engine) -> SchemaChange:
    """Create or upgrade the database's tables by the shipped migrations (never ``create_all``).

    Returns the `SchemaChange`; raises `SchemaError` for a database newer than this software or
    one that is not a study database. See `ida_study.store.migrations.ensure_schema`.
    """
    return ensure_schema(engine)


def begin_write(session: Session) -> None:
    """Make the session's transaction a writer from here on, before it reads what it will change.

    For read-then-write work across processes (assignment, single-use links, a participant's
    step). SQLite: ``BEGIN IMMEDIATE`` takes the database's write lock now (others wait, up to
    busy_timeout), so nothing read below can change before this transaction commits; pysqlite
    opens no transaction for reads, so this is the transaction's first statement unless it has
    written already (then it holds the lock anyway). PostgreSQL: nothing here; the reads that
    matter take row locks (``select(...).with_for_update()``, which SQLite's compiler omits).
    """
    conn = session.connection()
    if conn.dialect.name == "sqlite" and not conn.connection.driver_connection.in_transaction:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits on success and rolls back on error."""
    with factory() as session, session.begin():
        yield session


def as_utc(ts: datetime) -> datetime:
    """``ts`` as an aware UTC datetime (SQLite hands back naive datetimes even for timezone-aware columns)."""
    return ts if ts.tzinfo is not None else ts.replace(tzinfo=UTC)
