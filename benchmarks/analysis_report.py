"""How long `ida-study analyze` takes, and how much memory it needs, on a paper-sized study.

Builds a study database like the paper's (24 completed participants, 3 conditions, 10 episodes a
block, 1000-step limit; episodes played in the real physics by the scripted pilots of
tests/analysis_support.py), then times loading the measures, the tests and writing the report.

    python benchmarks/analysis_report.py [--participants 24] [--episodes 10] [--keep DB]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from analysis_support import build_study_db  # noqa: E402
from ida_analysis import analyze, measures_from_db, write_report  # noqa: E402
from ida_study.store.db import make_engine  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=24)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per block")
    parser.add_argument("--step-limit", type=int, default=1000)
    parser.add_argument("--keep", type=Path, help="write the database here and keep it")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = args.keep or Path(tmp) / "bench.db"
        t0 = time.perf_counter()
        build_study_db(db, n_completed=args.participants, episodes=args.episodes, step_limit=args.step_limit)
        t_build = time.perf_counter() - t0
        engine = make_engine(f"sqlite:///{db}")
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t1 = time.perf_counter()
        data = measures_from_db(engine)
        t2 = time.perf_counter()
        result = analyze(data)
        t3 = time.perf_counter()
        files = write_report(result, Path(tmp) / "report")
        t4 = time.perf_counter()
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        n_steps = len(data.steps) if data.steps is not None else 0
        print(f"study: {args.participants} completed participants (+1 excluded, +1 abandoned), "
              f"{args.episodes} episodes/block, step limit {args.step_limit}; "
              f"database {db.stat().st_size / 1e6:.1f} MB, {n_steps} IDA steps loaded for the plots "
              f"(built in {t_build:.0f} s)")
        print("| stage | seconds |")
        print("| --- | --- |")
        print(f"| load measures (measures_from_db) | {t2 - t1:.2f} |")
        extra = ", position tests, episode GEE" if result.episodes is not None else ""
        print(f"| tests (analyze: {len(result.tests)} pairwise, {len(result.friedman)} Friedman{extra}) "
              f"| {t3 - t2:.2f} |")
        n_plots = sum(name.endswith(".png") for name in files)
        print(f"| write report (CSV, Markdown, HTML, {n_plots} plots) | {t4 - t3:.2f} |")
        print(f"| total | {t4 - t1:.2f} |")
        print(f"peak RSS: {rss1 / 1024:.0f} MB (before loading: {rss0 / 1024:.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
