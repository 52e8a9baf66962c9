"""`ida-study export --db URL --out DIR`: the study's tidy CSV tables and protocol snapshots."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a study database as tidy CSV tables",
        description="Writes participants, episodes, steps, answers, transitions, blocks, connections, links "
        "and protocol_versions as CSV files (columns: docs/export.md), each protocol version's snapshot "
        "under protocols/, and manifest.json. With --zip, one zip file instead of a directory.",
    )
    p.add_argument("--db", help="SQLAlchemy URL of the study database, e.g. sqlite:///ida_study.db "
                   "(default: IDA_STUDY_DB, else sqlite:///ida_study.db)")
    p.add_argument("--out", required=True, type=Path, help="output directory (created), or zip file with --zip")
    p.add_argument("--zip", action="store_true", help="write one zip file at --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sqlalchemy import inspect
    from sqlalchemy.exc import ArgumentError, OperationalError

    from ida_study.app.config import Settings
    from ida_study.app.db import make_engine
    from ida_study.export import export_zip, write_export

    if args.db is None:
        args.db = Settings().db

    if args.db.startswith("sqlite:///") and ":memory:" not in args.db:
        db_path = Path(args.db.removeprefix("sqlite:///"))
        if not db_path.exists():
            print(f"export: no database file at {db_path} (from --db {args.db})", file=sys.stderr)
            return 2
    try:
        engine = make_engine(args.db)
        missing = {"participants", "episodes", "steps", "answers"} - set(inspect(engine).get_table_names())
    except (ArgumentError, OperationalError) as exc:
        print(f"export: cannot open --db {args.db}: {exc}", file=sys.stderr)
        return 2
    if missing:
        print(f"export: {args.db} is not an IDA Study database (no table {', '.join(sorted(missing))})", file=sys.stderr)
        return 2
    from ida_study.app.migrations import SchemaError, require_current

    try:
        require_current(engine)
    except SchemaError as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 2
    if args.zip:
        path = export_zip(engine, args.out)
        print(f"wrote {path}")
    else:
        files = write_export(engine, args.out)
        print(f"wrote {len(files)} files to {args.out}")
    return 0
