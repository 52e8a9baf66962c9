"""`ida-study db upgrade|current|history`: the study database's schema (Alembic migrations)."""

from __future__ import annotations

import argparse
import os
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("db", help="the database schema: upgrade, current revision, history",
                       description="Manage the study database's schema. `ida-study serve` upgrades an older "
                       "schema by itself at start; these commands do it (or look) without starting a server.")
    dsub = p.add_subparsers(dest="db_command", required=True)
    for name, helptext in (("upgrade", "create the tables of a new database, or upgrade an older one to the newest "
                            "revision (a SQLite file is copied first)"),
                           ("current", "print the database's schema revision, and whether it is the newest"),
                           ("history", "list the migrations, oldest first")):
        q = dsub.add_parser(name, help=helptext, description=helptext)
        if name != "history":
            q.add_argument("--db", default=os.environ.get("IDA_STUDY_DB"),
                           help="SQLAlchemy database URL (default: $IDA_STUDY_DB, else sqlite:///ida_study.db)")
        if name == "upgrade":
            q.add_argument("--revision", default="head", help="upgrade to this revision (default: the newest)")
            q.add_argument("--no-backup", action="store_true", help="do not copy a SQLite file before upgrading")
        q.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # loaded when this command runs: cli.py imports every command module to build its parser
    from ida_study.store import migrations as m

    if args.db_command == "history":
        head = m.head_revision()
        for rev, down, msg in m.history():
            print(f"{down or '(base)'} -> {rev}{' (head)' if rev == head else ''}: {msg.splitlines()[0]}")
        return 0
    from sqlalchemy.exc import ArgumentError, OperationalError

    # loaded when this command runs: cli.py imports every command module to build its parser
    from ida_study.store.db import make_engine

    url = args.db or "sqlite:///ida_study.db"
    try:
        engine = make_engine(url)
    except (ArgumentError, ImportError) as exc:
        print(f"ida-study db: cannot use the database URL {url!r}: {exc}", file=sys.stderr)
        return 2
    try:
        if args.db_command == "upgrade":
            change = m.ensure_schema(engine, args.revision, backup=not args.no_backup, report=print)
            if not change.changed and not change.stamped:
                print(change.describe(engine.url.render_as_string(hide_password=True)))
            return 0
        if m.sqlite_file_missing(engine):
            print(f"ida-study db: no database at {url} (nothing to read; `ida-study db upgrade` creates one)",
                  file=sys.stderr)
            return 1
        with engine.connect() as conn:
            rev = m.current_revision(conn)
            has_tables = bool(m.table_names(conn))
        head = m.head_revision()
        if rev is None:
            what = ("tables but no alembic_version (made before migrations existed: `ida-study db upgrade` "
                    "stamps and upgrades it)" if has_tables else "empty (`ida-study db upgrade` creates the tables)")
            print(f"(none): {what}")
            return 1
        m.check_revision(rev)
        print(f"{rev}{' (head)' if rev == head else f' (older than head {head}: run `ida-study db upgrade`)'}")
        return 0
    except m.SchemaError as exc:
        print(f"ida-study db: {exc}", file=sys.stderr)
        return 2
    except OperationalError as exc:
        print(f"ida-study db: cannot open the database {url}: {exc.orig}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
