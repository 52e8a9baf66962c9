"""Export speed and peak memory: streamed CSV export (`write_export`) against loading every table
into pandas (`export_tables`), on one synthetic study database, measured in the same run.

Builds a SQLite study with ``--steps`` step rows (spread over 1000-step episodes of fake
participants), then runs each export in a fresh subprocess and reports its wall time and peak
resident memory (ru_maxrss), and the ratio of the two peaks.

    python benchmarks/export_memory.py [--steps 1000000] [--out docs/results/export_memory.md]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
from ida_study.store.db import make_engine
from ida_study.export import export_tables, write_export
engine = make_engine(sys.argv[2])
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
if sys.argv[1] == "stream":
    write_export(engine, sys.argv[3])
else:
    tables = export_tables(engine)
    rows = sum(len(t) for t in tables.values())
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "base_kib": base}))
"""


def build(db: Path, n_steps: int) -> None:
    """A study database with n_steps step rows, 1000 per episode, 30 episodes per participant."""
    from ida_study.export import STEP_COLUMNS
    from ida_study.store.db import init_db, make_engine, session_factory
    from ida_study.store.models import Block, Episode, Participant, ProtocolVersion, Step
    from sqlalchemy import insert

    engine = make_engine(f"sqlite:///{db}")
    init_db(engine)
    per_episode = 1000
    n_episodes = max(1, n_steps // per_episode)
    with session_factory(engine)() as s:
        v = ProtocolVersion(name="bench", version="1", content_hash="0" * 64, snapshot="name: bench")
        s.add(v)
        s.flush()
        episode_ids = []
        for e in range(n_episodes):
            if e % 30 == 0:
                p = Participant(token=f"p{e}", protocol_version_id=v.id, order_index=0, condition_order=["a"], seed=e)
                s.add(p)
                s.flush()
                b = Block(participant_id=p.id, kind="test", index=0, condition_id="a", label="A", n_episodes=30)
                s.add(b)
                s.flush()
            ep = Episode(participant_id=p.id, block_id=b.id, index_in_block=e % 30, condition_id="a", mode="ida",
                         seed=e, pad_x=0.0, outcome="landed", steps=per_episode)
            s.add(ep)
            s.flush()
            episode_ids.append(ep.id)
        s.commit()
        for eid in episode_ids:
            rows = []
            for t in range(per_episode):
                row = {c: 0.001 * t for c in STEP_COLUMNS}
                row.update(episode_id=eid, t=t, intervened=t % 3 == 0, input_seq=t)
                rows.append(row)
            s.execute(insert(Step), rows)
        s.commit()
    engine.dispose()


def run_child(kind: str, db: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, kind, f"sqlite:///{db}", str(out)],
                         check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, help="also write the result table (Markdown) here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.db"
        t0 = time.perf_counter()
        build(db, args.steps)
        t_build = time.perf_counter() - t0
        stream = run_child("stream", db, Path(tmp) / "export")
        frames = run_child("frames", db, Path(tmp) / "unused")
        size_mib = db.stat().st_size / 2**20
    lines = [
        f"# Export: streamed CSV vs. all tables in memory ({args.steps:,} step rows)",
        "",
        f"Measured {datetime.now(UTC):%Y-%m-%d %H:%M} UTC on {platform.processor() or platform.machine()}, "
        f"Python {platform.python_version()}, database {size_mib:.0f} MiB (built in {t_build:.0f} s). Command:",
        "",
        f"    python benchmarks/export_memory.py --steps {args.steps}",
        "",
        "| export | wall time (s) | peak RSS (MiB) |",
        "| --- | --- | --- |",
        f"| `write_export` (CSV, steps streamed in chunks) | {stream['seconds']:.1f} | {stream['peak_kib'] / 1024:.0f} |",
        f"| `export_tables` (every table as a DataFrame) | {frames['seconds']:.1f} | {frames['peak_kib'] / 1024:.0f} |",
        "",
        f"Peak memory ratio, in-memory / streamed: {frames['peak_kib'] / stream['peak_kib']:.2f}. "
        f"Interpreter and imports before the export: {stream['base_kib'] / 1024:.0f} MiB.",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
