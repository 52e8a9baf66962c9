"""A real PostgreSQL server for the tests: Debian's binaries, a private cluster made with initdb in
a temporary folder, listening on a free loopback port (and a unix socket in that folder).

``pg_server`` (session scope) starts it once; ``pg_url`` makes a fresh, empty database on it for
one test. ``db_url`` is parametrized over SQLite and PostgreSQL: a test that takes it runs on
both. initdb refuses to run as root, so under root (CI) the cluster belongs to ``nobody`` and
its commands run through ``runuser``. Without PostgreSQL's binaries the PostgreSQL cases skip,
except under CI, where they fail.
"""

from __future__ import annotations

import glob
import os
import secrets
import shutil
import socket
import subprocess
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest


def _pg_bindir() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    return Path(found[-1]).parent if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class PgServer:
    bindir: Path
    root: Path
    port: int
    user: str = "ida"

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{database}"

    def admin(self):
        import psycopg

        return psycopg.connect(host="127.0.0.1", port=self.port, user=self.user, dbname="postgres", autocommit=True)


def _as_owner(cmd: list[str], owner: str | None) -> list[str]:
    return ["runuser", "-u", owner, "--", *cmd] if owner else cmd


@contextmanager
def private_cluster():
    """Start a private PostgreSQL cluster (initdb in a temp folder, a free loopback port); yields a
    `PgServer`, stops and removes it after. RuntimeError when the binaries are missing."""
    bindir = _pg_bindir()
    if bindir is None:
        raise RuntimeError("PostgreSQL's binaries (/usr/lib/postgresql/*/bin) are missing: apt-get install postgresql")
    root = Path(tempfile.mkdtemp(prefix="ida-pg-"))
    owner = "nobody" if os.geteuid() == 0 else None  # initdb refuses root
    data, sock, log = root / "data", root / "sock", root / "server.log"
    for d in (data, sock):
        d.mkdir()
    log.touch()
    if owner:
        import pwd

        ent = pwd.getpwnam(owner)
        os.chmod(root, 0o755)
        for path in (data, sock, log):
            os.chown(path, ent.pw_uid, ent.pw_gid)
    os.chmod(data, 0o700)
    server = PgServer(bindir=bindir, root=root, port=_free_port())
    env = {**os.environ, "LC_ALL": "C.UTF-8", "TZ": "UTC"}
    try:
        subprocess.run(_as_owner([str(bindir / "initdb"), "-D", str(data), "-U", server.user, "--auth=trust",
                                  "-E", "UTF8", "--no-sync"], owner),
                       check=True, capture_output=True, env=env, cwd=root)
        # durability off: a test cluster is thrown away (the benchmark says so in its results)
        opts = (f"-p {server.port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off "
                "-c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
        start = subprocess.run(_as_owner([str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", opts,
                                          "-w", "-t", "60", "start"], owner),
                               capture_output=True, text=True, env=env, cwd=root)
        if start.returncode != 0:
            raise RuntimeError(f"PostgreSQL did not start: {start.stdout}{start.stderr}\n{log.read_text()}")
        yield server
    finally:
        subprocess.run(_as_owner([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"], owner),
                       capture_output=True, env=env, cwd=root)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server():
    if _pg_bindir() is None:
        if os.environ.get("CI"):
            pytest.fail("PostgreSQL's binaries (/usr/lib/postgresql/*/bin) are missing; .ci/run installs them")
        pytest.skip("PostgreSQL is not installed (apt-get install postgresql)")
    with private_cluster() as server:
        yield server


@pytest.fixture
def pg_url(pg_server: PgServer):
    """A new empty database on the test server (dropped after the test)."""
    name = f"t_{secrets.token_hex(6)}"
    with pg_server.admin() as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    yield pg_server.url(name)
    with pg_server.admin() as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """A fresh empty database: a SQLite file, or a database on the test's PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'study.db'}"
    return request.getfixturevalue("pg_url")
