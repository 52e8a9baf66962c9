"""`ida-study check`: the readiness check before a real study (ida_study/readiness.py).

Exit status: 0 when every check is ok, 1 when the worst is a warning, 2 when any is an error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _participants(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 1_000_000:
        raise argparse.ArgumentTypeError(f"expected a whole number from 1 to 1000000, got {text!r}")
    return int(text)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check",
        help="is this installation ready for a real study? (https, admin token, database, migrations, "
             "weights, disk, clock)",
        description="Check what a real study needs: https in front (with --url: asks the server through the proxy "
        "what it saw), an admin token of at least 128 bits, the database kind, its migrations, the weights the "
        "protocol needs, free disk for the step rows the protocol can make, and the clock. Reads the same "
        "settings as `ida-study serve` (flags, else IDA_STUDY_* variables) and changes nothing. Exit status: 0 "
        "all ok, 1 warnings, 2 errors.",
    )
    p.add_argument("--db", help="SQLAlchemy database URL (default: as serve, sqlite:///ida_study.db)")
    p.add_argument("--protocol", type=Path, help="study protocol YAML (default: as serve)")
    p.add_argument("--weights", type=Path, help="folder with the weights (default: the shipped ones)")
    p.add_argument("--url", help="the study's public address (https://...): GET <url>/api/health through the "
                   "proxy shows whether the server sees https")
    p.add_argument("--cafile", type=Path, help="with --url: a CA certificate to trust (a private or self-signed "
                   "certificate; by default the system's CAs)")
    p.add_argument("--participants", type=_participants,
                   help="participants to plan disk for (default: readiness.DEFAULT_PARTICIPANTS, 200)")
    p.add_argument("--json", action="store_true", help="print the checks as JSON (a list of {name, level, message, "
                   "fix})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # loaded when this command runs: cli.py imports every command module to build its parser
    from ida_study.readiness import DEFAULT_PARTICIPANTS, exit_code, fetch_health, render, run_checks
    from ida_study.store.settings import Settings
    from ida_study.study.protocol import ProtocolError, load_protocol

    overrides = {k: v for k, v in dict(db=args.db, protocol=args.protocol, weights_dir=args.weights).items()
                 if v is not None}
    settings = Settings(**overrides)
    try:
        protocol, _text, _digest = load_protocol(settings.protocol)
    except (ProtocolError, OSError) as exc:
        print(f"ida-study check: cannot use the protocol: {exc}", file=sys.stderr)
        return 2
    if args.cafile is not None and not args.cafile.is_file():
        print(f"ida-study check: --cafile {args.cafile}: no such file", file=sys.stderr)
        return 2
    seen = https = None
    if args.url:
        seen, https = fetch_health(args.url, cafile=str(args.cafile) if args.cafile else None)
    checks = run_checks(settings, protocol, seen=seen, https=https, participants=args.participants or DEFAULT_PARTICIPANTS)
    if args.json:
        print(json.dumps([c.as_dict() for c in checks], indent=2))
    else:
        print(render(checks))
    return exit_code(checks)
