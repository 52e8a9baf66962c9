"""Two `ida-study serve` nodes on one PostgreSQL database behind a real nginx (Debian's), bots
playing through nginx; one node serving a bot gets SIGKILL mid-episode. Every bot completes, and
the data are complete and consistent: the interrupted episode is stored as aborted with its steps,
the block's episodes are all there once, no step is duplicated, and the dead node shows as stale.

Real parts only: a private PostgreSQL cluster (pg_support), the nodes and the bots as the
commands a lab runs, nginx from `/usr/sbin/nginx` with the configuration `ida-study deploy nginx
--standalone` writes. Without nginx the test skips, except under CI, where it fails.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import httpx
import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, require_chromium, sign_in, wait_until
from ida_study.commands.deploy import render_nginx
from ida_study.store.db import make_engine
from live_support import pilot_protocol
from sqlalchemy import text

REPO = Path(__file__).resolve().parents[1]
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
TOKEN = "multinode-admin-token-0123456789abcdef"
HEARTBEAT_S = 2.0  # the default: stale after 6 s (robust on a loaded machine)
N_BOTS = 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    env.update(IDA_STUDY_INFERENCE="thread", IDA_STUDY_ADMIN_TOKEN=TOKEN,
               IDA_STUDY_SALT="multinode-test-salt-shared-by-every-node")
    return env


def _wait_port(port: int, proc: subprocess.Popen, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"{what} exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"{what} did not listen on {port} within {timeout} s")


class Node:
    def __init__(self, tmp_path: Path, name: str, db: str, protocol: Path) -> None:
        self.name, self.port = name, _free_port()
        self.dir = tmp_path / name  # a working directory of its own: nothing shared but the database
        self.dir.mkdir()
        self.log = (self.dir / "serve.log").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(protocol), "--db", db,
             "--port", str(self.port), "--node", name, "--heartbeat", str(HEARTBEAT_S), "--log-level", "info"],
            stdout=self.log, stderr=subprocess.STDOUT, text=True, env=_env(), cwd=self.dir)

    @property
    def output(self) -> str:
        self.log.flush()
        return (self.dir / "serve.log").read_text()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


class Nginx:
    def __init__(self, tmp_path: Path, nodes: list[Node]) -> None:
        self.dir = tmp_path / "nginx"
        self.dir.mkdir()
        self.port = _free_port()
        # started as root (CI), nginx's workers would switch to `nobody`; keep them the current user
        user = "root" if os.geteuid() == 0 else None
        conf = self.dir / "nginx.conf"
        conf.write_text(render_nginx([f"127.0.0.1:{n.port}" for n in nodes], listen=f"127.0.0.1:{self.port}",
                                     standalone=self.dir, user=user, fail_timeout=10))
        self.log = (self.dir / "stderr.log").open("w")
        self.proc = subprocess.Popen([NGINX, "-p", str(self.dir), "-c", str(conf), "-e", str(self.dir / "error.log"),
                                      "-g", f"daemon off; pid {self.dir / 'nginx.pid'};"],
                                     stdout=self.log, stderr=subprocess.STDOUT)
        _wait_port(self.port, self.proc, "nginx", timeout=30)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGQUIT)  # graceful
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


def _dashboard_shows_the_nodes(url: str, dead: str, alive: str) -> None:
    """The dashboard in Chromium, through nginx (its polls reach either node; the sign-in is a
    database session, good on both): the servers panel lists both nodes, the dead one stale.
    Without Chromium only this part is left out (under CI it fails, as every browser check)."""
    if shutil.which(CHROMIUM) is None and not os.environ.get("CI"):
        print(f"\n{CHROMIUM} not installed: the dashboard's servers panel was not checked in a browser")
        return
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            sign_in(page, url, TOKEN)
            wait_until(page, "document.querySelectorAll('#nodes tbody tr').length === 2", timeout_s=20)
            rows = page.locator("#nodes tbody tr")
            status = {rows.nth(i).get_attribute("data-node"): rows.nth(i).get_attribute("data-status")
                      for i in range(2)}
            assert status == {dead: "stale", alive: "alive"}, status
            assert "stale" in page.locator(f"#nodes tbody tr[data-node='{dead}']").inner_text()
            assert "1 of 2 alive" in page.locator("#nodes-summary").inner_text()
        finally:
            browser.close()


@pytest.fixture
def nginx_bin():
    if NGINX is None:
        if os.environ.get("CI"):
            pytest.fail("nginx is missing; .ci/run installs it (apt-get install nginx)")
        pytest.skip("nginx is not installed (apt-get install nginx)")
    return NGINX


def _serving_now(engine) -> tuple[int, int] | None:
    """(node id, participant id) of a game running on a node with at least 20 steps of its
    episode stored, when every unfinished participant is in a game (so no page POST is in flight)."""
    with engine.connect() as conn:
        unfinished = conn.scalar(text("SELECT count(*) FROM participants WHERE status = 'active'"))
        playing = conn.execute(text(
            "SELECT c.node_id, c.participant_id, count(s.id) FROM connections c "
            "JOIN episodes e ON e.participant_id = c.participant_id AND e.outcome IS NULL AND e.node_id = c.node_id "
            "LEFT JOIN steps s ON s.episode_id = e.id "
            "WHERE c.closed_at IS NULL GROUP BY c.node_id, c.participant_id")).all()
    if unfinished < 2 or len(playing) < unfinished:
        return None
    ready = [(node, pid) for node, pid, n in playing if n >= 20]
    return ready[0] if ready else None


def test_two_nodes_behind_nginx_survive_a_node_killed_mid_episode(tmp_path, pg_url, nginx_bin):
    # the demo, pilot-only (no weights needed), 100 steps/s, 2 s episodes, two per block
    protocol = pilot_protocol(tmp_path, no_waits=True, name="multinode.yaml", steps_per_second=100, step_limit=200,
                              episodes_per_block=2)
    nodes = [Node(tmp_path, name, pg_url, protocol) for name in ("node-a", "node-b")]  # started at once
    proxy = None
    bots = None
    try:
        for n in nodes:
            _wait_port(n.port, n.proc, f"ida-study serve {n.name}")
        proxy = Nginx(tmp_path, nodes)
        link = re.search(r"open participant link: (\S+)", nodes[0].output).group(1)
        link = re.sub(r"^http://127\.0\.0\.1:\d+", proxy.url, link)
        assert re.search(r"open participant link: (\S+)", nodes[1].output).group(1).endswith(
            link.split("/", 3)[3]), "the nodes made two open links"
        admin = httpx.Client(base_url=proxy.url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)
        names = {n["name"]: n for n in admin.get("/api/admin/nodes").json()["nodes"]}
        assert set(names) == {"node-a", "node-b"} and {n["status"] for n in names.values()} == {"alive"}

        t0 = time.monotonic()
        bots = subprocess.Popen([sys.executable, "-m", "ida_study.cli", "bots", "--url", link, "--n", str(N_BOTS),
                                 "--seed", "5", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=_env(), cwd=tmp_path)
        engine = make_engine(pg_url)
        with engine.connect() as conn:
            node_ids = dict(conn.execute(text("SELECT name, id FROM nodes")).all())
        victim = None
        deadline = time.monotonic() + 120
        while victim is None:
            assert time.monotonic() < deadline and bots.poll() is None, "no game ran on a node in time"
            victim = _serving_now(engine)
            time.sleep(0.05)
        dead_id, hit_participant = victim
        dead = next(n for n in nodes if node_ids[n.name] == dead_id)
        alive = next(n for n in nodes if n is not dead)
        dead.proc.send_signal(signal.SIGKILL)
        dead.proc.wait(10)
        killed_at = time.monotonic() - t0

        out, err = bots.communicate(timeout=300)
        finished_at = time.monotonic() - t0
        assert bots.returncode == 0, f"{out}\n{err}\n--- {alive.name}:\n{alive.output[-4000:]}"
        reports = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
        assert len(reports) == N_BOTS and all(r["error"] is None and r["completion_code"] for r in reports), out

        with engine.connect() as conn:
            # every participant completed, each block with all its episodes once
            assert conn.execute(text("SELECT status, count(*) FROM participants GROUP BY status")).all() == [
                ("completed", N_BOTS)]
            blocks = conn.execute(text("SELECT id, participant_id, kind, n_episodes, ended_at FROM blocks")).all()
            assert len(blocks) == N_BOTS * 4 and all(b.ended_at is not None for b in blocks)
            episodes = conn.execute(text(
                "SELECT id, block_id, participant_id, index_in_block, outcome, steps, node_id, ended_at "
                "FROM episodes ORDER BY id")).all()
            assert all(e.outcome is not None and e.ended_at is not None for e in episodes)
            done = Counter((e.block_id, e.index_in_block) for e in episodes if e.outcome != "aborted")
            for b in blocks:
                assert [done[(b.id, i)] for i in range(b.n_episodes)] == [1] * b.n_episodes, (b, done)
            assert sum(done.values()) == sum(b.n_episodes for b in blocks)
            # the interrupted episode(s): aborted, on the dead node, with their stored steps; the
            # episode was played again from its start on the surviving node
            aborted = [e for e in episodes if e.outcome == "aborted"]
            assert aborted and {e.node_id for e in aborted} == {dead_id}, aborted
            assert hit_participant in {e.participant_id for e in aborted}
            steps = dict(conn.execute(text("SELECT episode_id, count(*) FROM steps GROUP BY episode_id")).all())
            for e in episodes:
                assert steps.get(e.id, 0) == e.steps, e  # every stored step counted, and no more
            assert any(e.steps >= 20 for e in aborted)
            for e in aborted:
                redo = [x for x in episodes if (x.block_id, x.index_in_block) == (e.block_id, e.index_in_block)
                        and x.outcome != "aborted"]
                assert redo and redo[0].id > e.id and redo[0].node_id == node_ids[alive.name]
            # no duplicated step, and each episode's steps are t = 0..steps-1
            dup = conn.scalar(text("SELECT count(*) FROM (SELECT episode_id, t FROM steps GROUP BY episode_id, t "
                                   "HAVING count(*) > 1) d"))
            assert dup == 0
            gaps = conn.scalar(text("SELECT count(*) FROM (SELECT episode_id FROM steps GROUP BY episode_id "
                                    "HAVING min(t) <> 0 OR max(t) <> count(*) - 1) g"))
            assert gaps == 0
            # every connection closed; the dead node's were closed by the survivor
            conns = conn.execute(text("SELECT node_id, closed_at, close_reason FROM connections")).all()
            assert all(c.closed_at is not None for c in conns)
            taken = [c for c in conns if c.node_id == dead_id and "stopped answering" in (c.close_reason or "")]
            assert taken, conns
            # nginx sent each participant's games to one node: the hit ones moved once, to the survivor
            route = defaultdict(list)
            for pid, node in conn.execute(text("SELECT participant_id, node_id FROM connections ORDER BY id")):
                if not route[pid] or route[pid][-1] != node:
                    route[pid].append(node)
            assert all(r in ([dead_id], [node_ids[alive.name]], [dead_id, node_ids[alive.name]])
                       for r in route.values()), route
            pages = conn.execute(text("SELECT DISTINCT participant_id, questionnaire, block_index FROM answers")).all()
            per = Counter(p.participant_id for p in pages)  # every questionnaire page answered by everyone
            assert len(per) == N_BOTS and len(set(per.values())) == 1, per
        engine.dispose()

        # the dashboard of the surviving node (through nginx: any node answers) shows both, the dead one stale
        view = admin.get("/api/admin/nodes").json()
        by_name = {n["name"]: n for n in view["nodes"]}
        assert by_name[dead.name]["status"] == "stale" and by_name[alive.name]["status"] == "alive"
        assert by_name[dead.name]["heartbeat_age_s"] > 3 * HEARTBEAT_S
        assert by_name[dead.name]["participants_connected"] == 0
        assert by_name[alive.name]["health"]["ticks"] > 0
        overview = admin.get("/api/admin/overview").json()
        assert {n["name"] for n in overview["nodes"]} == {"node-a", "node-b"}
        _dashboard_shows_the_nodes(proxy.url, dead.name, alive.name)
        reconnects = sum(b["reconnects"] for r in reports for b in r["blocks"])
        assert reconnects >= 1
        print(f"\nkilled {dead.name} at {killed_at:.1f} s (participant {hit_participant} mid-episode); "
              f"{N_BOTS} bots completed at {finished_at:.1f} s; {len(aborted)} episode(s) aborted, "
              f"{reconnects} reconnect(s)")
    finally:
        if bots is not None and bots.poll() is None:
            bots.kill()
            bots.wait(10)
        if proxy is not None:
            proxy.stop()
        for n in nodes:
            n.stop()
