"""The study database's schema history: Alembic migrations shipped inside the package.

Revision ``0001`` is the schema of release 0.1.0; every later revision is one step of its history
(``versions/``). `ensure_schema(engine)` is what the server runs at start: it creates a new
database by running every migration, upgrades an older one (saying so, after a backup copy of a
SQLite file), stamps a database made before migrations existed (its tables compared column by
column with what a revision makes) and refuses a database newer than this software.
``ida-study db upgrade|current|history`` are the command-line face of the same functions.
How to add a migration: docs/database.md.
"""

from __future__ import annotations

import logging
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect, text
from sqlalchemy.engine import Connection, Engine

log = logging.getLogger("ida_study.db")

MIGRATIONS_DIR = Path(__file__).resolve().parent
VERSION_TABLE = "alembic_version"
# PostgreSQL advisory lock key held while migrating, so two servers starting at once on one
# database migrate it once, one after the other (any fixed 64-bit number; "ida-db" in ASCII).
_PG_LOCK_KEY = 0x6964612D6462


class SchemaError(RuntimeError):
    """The database's schema cannot be used by this software (newer, or not one we know)."""


def alembic_config(connection: Connection | None = None) -> Config:
    """Alembic's configuration for the shipped migrations (no alembic.ini needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("path_separator", "os")
    cfg.set_main_option("version_locations", str(MIGRATIONS_DIR / "versions"))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


@lru_cache(maxsize=1)
def script_directory() -> ScriptDirectory:
    """The shipped migrations (read once per process: they do not change while it runs)."""
    return ScriptDirectory.from_config(alembic_config())


def head_revision() -> str:
    head = script_directory().get_current_head()
    assert head is not None
    return head


def current_revision(conn: Connection) -> str | None:
    """The revision stamped in the database (None: no alembic_version table, or empty)."""
    return MigrationContext.configure(conn).get_current_revision()


def history() -> list[tuple[str, str | None, str]]:
    """(revision, down_revision, message) of every migration, oldest first."""
    out = []
    for script in reversed(list(script_directory().walk_revisions())):
        out.append((script.revision, script.down_revision, (script.doc or "").strip()))
    return out


def table_names(conn: Connection) -> list[str]:
    """The database's tables but alembic's own."""
    return [t for t in inspect(conn).get_table_names() if t != VERSION_TABLE]


def sqlite_file_missing(engine: Engine) -> bool:
    """A SQLite file URL whose file does not exist (opening it would create an empty file)."""
    path = _sqlite_file(engine)
    return path is not None and not path.exists()


def _columns(conn: Connection) -> dict[str, set[str]]:
    insp = inspect(conn)
    return {t: {c["name"] for c in insp.get_columns(t)} for t in insp.get_table_names() if t != VERSION_TABLE}


def columns_at(revision: str) -> dict[str, set[str]]:
    """The tables and their column names that the migrations up to ``revision`` make (on a
    scratch in-memory SQLite database)."""
    scratch = create_engine("sqlite://")
    with scratch.begin() as conn:
        command.upgrade(alembic_config(conn), revision)
        cols = _columns(conn)
    scratch.dispose()
    return cols


def _diff(have: dict[str, set[str]], want: dict[str, set[str]]) -> str:
    parts = []
    for t in sorted(set(want) - set(have)):
        parts.append(f"table {t} missing")
    for t in sorted(set(have) - set(want)):
        parts.append(f"unexpected table {t}")
    for t in sorted(set(have) & set(want)):
        if missing := sorted(want[t] - have[t]):
            parts.append(f"{t}: missing column(s) {', '.join(missing)}")
        if extra := sorted(have[t] - want[t]):
            parts.append(f"{t}: unexpected column(s) {', '.join(extra)}")
    return "; ".join(parts)


def _unstamped_revision(conn: Connection) -> str:
    """Which revision an unstamped database with tables is (made by create_all before migrations
    existed): the newest revision whose tables and columns it has exactly. SchemaError if none."""
    have = _columns(conn)
    closest = None
    for rev, _down, _msg in reversed(history()):
        want = columns_at(rev)
        if have == want:
            return rev
        if closest is None:
            closest = (rev, _diff(have, want))
    rev, diff = closest
    raise SchemaError(f"the database has tables but no {VERSION_TABLE} table, and they match no schema this "
                      f"software knows (compared with revision {rev}: {diff}). Is it a study database?")


def require_current(engine: Engine, url: str | None = None) -> None:
    """For commands that only read a study database (export, analyze): SchemaError unless its
    schema is the newest, saying what to run (they never upgrade it themselves)."""
    shown = url or engine.url.render_as_string(hide_password=True)
    with engine.connect() as conn:
        rev = current_revision(conn)
    check_revision(rev)
    if rev != head_revision():
        was = f"revision {rev}" if rev else "a schema from before migrations (release 0.1.0 or older)"
        raise SchemaError(f"{shown} has {was}, older than this software's {head_revision()}: run "
                          f"`ida-study db upgrade --db {shown}` first (a SQLite file is copied before)")


@dataclass
class SchemaChange:
    """What `ensure_schema` did: ``before`` None for a new database, ``stamped`` for one made
    before migrations existed, ``backup`` the copy of a SQLite file made before upgrading."""

    before: str | None
    after: str
    stamped: bool = False
    backup: Path | None = None

    @property
    def changed(self) -> bool:
        return self.before != self.after

    def describe(self, url: str) -> str:
        if self.before is None:
            return f"database {url}: new, created at schema revision {self.after}"
        if not self.changed:
            return f"database {url}: schema revision {self.after} (current)"
        how = " (made before migrations existed: stamped first)" if self.stamped else ""
        backup = f"; a copy of the old file is in {self.backup}" if self.backup else ""
        return f"database {url}: schema upgraded from revision {self.before}{how} to {self.after}{backup}"


def _sqlite_file(engine: Engine) -> Path | None:
    if engine.dialect.name != "sqlite":
        return None
    db = engine.url.database
    return Path(db) if db and db != ":memory:" and not db.startswith("file:") else None


def _backup(engine: Engine, revision: str) -> Path | None:
    path = _sqlite_file(engine)
    if path is None or not path.exists():
        return None
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    dest = path.with_name(f"{path.name}.before-{revision}-{stamp}")
    src = sqlite3.connect(path)
    try:
        with sqlite3.connect(dest) as out:
            src.backup(out)
        out.close()
    finally:
        src.close()
    return dest


def check_revision(revision: str | None) -> None:
    """SchemaError when ``revision`` is not one of this software's (a newer release wrote it)."""
    if revision is None:
        return
    known = {r for r, _d, _m in history()}
    if revision not in known:
        raise SchemaError(
            f"the database's schema revision {revision} is not one this software knows (newest known: "
            f"{head_revision()}): it was written by a newer release of ida-study. Upgrade ida-study "
            "(pip install -U ida-study) to use it; this version will not touch it.")


def ensure_schema(engine: Engine, revision: str = "head", *, backup: bool = True,
                  report: Callable[[str], None] | None = None) -> SchemaChange:
    """Bring the database to ``revision`` (default: the newest); see the module docstring.

    ``report`` gets one line when something changed (default: logged; an upgrade as a warning).
    """
    target = head_revision() if revision == "head" else revision
    with engine.connect() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_LOCK_KEY})
            conn.commit()
        try:
            before = current_revision(conn)
            check_revision(before)
            stamped = False
            if before is None and _columns(conn):
                before = _unstamped_revision(conn)
                stamped = True
            change = SchemaChange(before=before, after=before or target, stamped=stamped)
            if stamped or before != target:
                if before is not None and before != target and backup:
                    change.backup = _backup(engine, before)
                # one transaction (alembic joins the one begun here); on SQLite the DDL itself
                # autocommits, hence the backup copy above
                cfg = alembic_config(conn)
                if stamped:
                    command.stamp(cfg, before)
                if before != target:
                    command.upgrade(cfg, target)
                change.after = current_revision(conn) or target
            conn.commit()
        except BaseException:
            conn.rollback()
            raise
        finally:
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_LOCK_KEY})
                conn.commit()
    if change.changed or change.stamped:
        say = report or (log.info if change.before is None else log.warning)
        say(change.describe(engine.url.render_as_string(hide_password=True)))
    return change
