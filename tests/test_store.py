"""The study database as a user runs it: `ida-study serve` on PostgreSQL runs a study that bots
complete; `serve` upgrades an older schema at start saying so, and refuses a newer one."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ida_study.store.db import init_db, make_engine
from live_support import pilot_protocol
from sqlalchemy import text

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "data" / "v0_1_0_study.db"


def _fast_pilot_protocol(tmp_path: Path) -> Path:
    """The demo with pilot-only conditions (no weights needed by the server), 0.5 s episodes."""
    return pilot_protocol(tmp_path, no_waits=True, name="fast_pilot.yaml", steps_per_second=240, step_limit=120,
                          episodes_per_block=1)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    env["IDA_STUDY_INFERENCE"] = "thread"  # a pilot-only study: no worker processes needed
    return env


class Serve:
    """`ida-study serve` in a subprocess, until it has printed its start lines."""

    def __init__(self, tmp_path: Path, db: str, protocol: Path) -> None:
        self.port = _free_port()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(protocol), "--db", db,
             "--port", str(self.port), "--log-level", "warning"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=tmp_path)
        self.lines: list[str] = []

    def __enter__(self) -> Serve:
        deadline = time.monotonic() + 90
        while not any(line.startswith("game:") for line in self.lines):
            assert time.monotonic() < deadline and self.proc.poll() is None, "".join(self.lines)
            self.lines.append(self.proc.stdout.readline())
        self.text = "".join(self.lines)
        import httpx

        for _ in range(100):  # uvicorn binds just after the lines are printed
            try:
                httpx.get(f"http://127.0.0.1:{self.port}/static/game.js", timeout=5)
                break
            except httpx.ConnectError:
                time.sleep(0.1)
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def test_serve_on_postgresql_runs_a_study_that_bots_complete(tmp_path, pg_url):
    with Serve(tmp_path, pg_url, _fast_pilot_protocol(tmp_path)) as server:
        assert "database: postgresql+psycopg://" in server.text and "new, created at schema revision" in server.text
        link = re.search(r"open participant link: (\S+)", server.text).group(1)
        out = subprocess.run([sys.executable, "-m", "ida_study.cli", "bots", "--url", link, "--n", "3", "--seed", "2"],
                             capture_output=True, text=True, timeout=300, env=_env())
    assert out.returncode == 0, out.stdout + out.stderr
    assert "3/3 bots completed" in out.stdout, out.stdout
    engine = make_engine(pg_url)
    with engine.connect() as conn:
        assert conn.scalar(text("SELECT count(*) FROM participants WHERE status = 'completed'")) == 3
        episodes = conn.execute(text("SELECT id, steps, outcome FROM episodes")).all()
        assert episodes and all(outcome is not None and outcome != "aborted" for _i, _s, outcome in episodes)
        for eid, steps, _o in episodes:  # every step of every episode reached the database (COPY)
            assert conn.scalar(text(f"SELECT count(*) FROM steps WHERE episode_id = {eid}")) == steps
        assert conn.scalar(text("SELECT count(*) FROM answers")) > 0
        assert conn.scalar(text("SELECT version_num FROM alembic_version")) is not None
    engine.dispose()


def test_serve_upgrades_an_older_database_and_says_so(tmp_path):
    db = tmp_path / "old.db"
    shutil.copy(FIXTURE, db)
    with Serve(tmp_path, f"sqlite:///{db}", _fast_pilot_protocol(tmp_path)) as server:
        assert "schema upgraded from revision 0001" in server.text, server.text
        assert "a copy of the old file is in" in server.text
    assert list(tmp_path.glob("old.db.before-0001-*"))


def test_serve_refuses_a_newer_database(tmp_path):
    db = tmp_path / "new.db"
    engine = make_engine(f"sqlite:///{db}")
    init_db(engine)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0999'"))
    engine.dispose()
    out = subprocess.run([sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(_fast_pilot_protocol(tmp_path)),
                          "--db", f"sqlite:///{db}", "--port", str(_free_port())],
                         capture_output=True, text=True, env=_env(), timeout=120, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "0999" in out.stderr and "newer release" in out.stderr
