"""Several servers on one database (app/nodes.py): a node closes only what cannot be live (rows
without a node, its own previous life's, stale nodes'), at start, at each heartbeat and when a
participant reconnects; it refuses a name a live server holds and a salt other nodes do not
share; the nginx configuration it ships is valid for Debian's nginx. On SQLite and PostgreSQL."""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from game_support import add_participants
from ida_study.app.game.recovery import UNCLEAN_STOP
from ida_study.app.game.writer import GameWriter
from ida_study.app.nodes import NodeError, NodeRegistry, db_now, nodes_view, participants_on_nodes
from ida_study.cli import main
from ida_study.commands.deploy import render_nginx
from ida_study.store.db import make_engine, session_factory, transaction
from ida_study.store.models import Block, Connection, Episode, Node
from sqlalchemy import select, update

REPO = Path(__file__).resolve().parents[1]
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


def _node(session, name: str, age_s: float, heartbeat_s: float = 1.0, host: str = "elsewhere", pid: int = 1) -> int:
    now = db_now(session)
    n = Node(name=name, host=host, pid=pid, port=8000, started_at=now - timedelta(hours=1),
             heartbeat_at=now - timedelta(seconds=age_s), heartbeat_s=heartbeat_s)
    session.add(n)
    session.flush()
    return n.id


def _open_game(session, participant_id: int, node_id: int | None) -> tuple[int, int]:
    """An open connection and an open episode of the participant on ``node_id``; (episode, connection)."""
    block = Block(participant_id=participant_id, kind="test", index=0, condition_id="c", label="A", n_episodes=2)
    session.add(block)
    session.flush()
    conn = Connection(participant_id=participant_id, node_id=node_id)
    ep = Episode(participant_id=participant_id, block_id=block.id, node_id=node_id, index_in_block=0,
                 condition_id="c", mode="pilot", seed=1, pad_x=0.0)
    session.add_all([conn, ep])
    session.flush()
    return ep.id, conn.id


def _state(engine, episode_id: int, connection_id: int) -> tuple[str | None, str | None]:
    with session_factory(engine)() as s:
        return s.get(Episode, episode_id).outcome, s.get(Connection, connection_id).close_reason


def test_a_node_closes_only_what_cannot_be_live(db_url):
    people = [pid for pid, _ in add_participants(db_url, 5)]
    engine = make_engine(db_url)
    with transaction(session_factory(engine)) as s:
        live = _node(s, "live", age_s=0.0, heartbeat_s=60.0)
        stale = _node(s, "stale", age_s=30.0, heartbeat_s=1.0)
        me = _node(s, "me", age_s=0.0, heartbeat_s=60.0, host=os.uname().nodename, pid=os.getpid())  # last life
        games = {"live": _open_game(s, people[0], live), "stale": _open_game(s, people[1], stale),
                 "mine": _open_game(s, people[2], me), "none": _open_game(s, people[3], None)}
    registry = NodeRegistry(engine, "me", 8000, heartbeat_s=60.0)
    assert registry.register() == me  # the same name takes its row over for the new life
    got = registry.recover_at_start()
    assert len(got.episodes) == 3 and len(got.connections) == 3
    assert _state(engine, *games["live"]) == (None, None)  # a live node's game is left alone
    with session_factory(engine)() as s:
        assert participants_on_nodes(s) == {people[0]: "live"}  # the dashboard's "on live"
    for which in ("stale", "mine", "none"):
        assert _state(engine, *games[which]) == ("aborted", UNCLEAN_STOP), which

    # the live node stops answering: the next heartbeat closes its game, saying who did
    with transaction(session_factory(engine)) as s:
        s.execute(update(Node).where(Node.id == live).values(heartbeat_at=db_now(s) - timedelta(seconds=200)))
    assert registry.beat({"sessions": 0}).episodes == [games["live"][0]]
    outcome, reason = _state(engine, *games["live"])
    assert outcome == "aborted" and reason == "server node 'live' stopped answering (closed by node 'me')"
    with session_factory(engine)() as s:
        view = {n["name"]: n for n in nodes_view(s)}
    assert {k: v["status"] for k, v in view.items()} == {"live": "stale", "stale": "stale", "me": "alive"}
    assert view["me"]["health"] == {"sessions": 0} and view["live"]["participants_connected"] == 0
    registry.stop()
    with session_factory(engine)() as s:
        assert {n["name"]: n["status"] for n in nodes_view(s)}["me"] == "stopped"
    engine.dispose()


def test_a_name_held_by_a_live_server_or_another_salt_is_refused(db_url):
    add_participants(db_url, 1)
    engine = make_engine(db_url)
    with transaction(session_factory(engine)) as s:
        _node(s, "busy", age_s=0.0, heartbeat_s=60.0, host="other-host", pid=4242)
        # same host, a process that no longer exists: a node killed a moment ago, restarting
        _node(s, "restarting", age_s=0.0, heartbeat_s=60.0, host=os.uname().nodename, pid=2**22 + 12345)
    with pytest.raises(NodeError, match="in use by a live server .*other-host.*--node"):
        NodeRegistry(engine, "busy", 8001).register()
    NodeRegistry(engine, "restarting", 8002).register()
    NodeRegistry(engine, "first", 8003, salt=b"one salt").register()
    with pytest.raises(NodeError, match="salt differs from the one of node.*first"):
        NodeRegistry(engine, "second", 8004, salt=b"another salt").register()
    NodeRegistry(engine, "third", 8005, salt=b"one salt").register()
    engine.dispose()


def test_a_reconnect_waits_for_a_live_node_and_takes_over_a_stale_one(db_url):
    (a, _), (b, _) = add_participants(db_url, 2)
    engine = make_engine(db_url)
    with transaction(session_factory(engine)) as s:
        live = _node(s, "live", age_s=0.0, heartbeat_s=0.5)
        stale = _node(s, "gone", age_s=60.0, heartbeat_s=0.5)
        live_game = _open_game(s, a, live)
        stale_game = _open_game(s, b, stale)
    registry = NodeRegistry(engine, "here", 8000, heartbeat_s=0.5)
    registry.register()
    writer = GameWriter(engine).start()

    async def scenario():
        # the stale node's participant: its rows closed at once, this node takes over
        assert await asyncio.wait_for(registry.take_over(b, writer), 5) is None
        # the live node's participant: wait until that node closes its connection (here: 0.3 s)
        async def release():
            await asyncio.sleep(0.3)
            await writer.call(lambda s: s.execute(update(Connection).where(Connection.id == live_game[1])
                                                  .values(closed_at=datetime.now(UTC), close_reason="client closed")))
        waited = asyncio.get_running_loop().time()
        result, _ = await asyncio.gather(registry.take_over(a, writer), release())
        return result, asyncio.get_running_loop().time() - waited

    try:
        result, waited = asyncio.run(scenario())
    finally:
        writer.stop()
    assert result is None and 0.3 <= waited < 1.5
    assert _state(engine, *stale_game)[0] == "aborted"
    assert "stopped answering" in _state(engine, *stale_game)[1]
    assert _state(engine, *live_game) == (None, "client closed")  # its episode was the live node's to close

    # a second tab on a live node that keeps its connection: refused after that node's stale window
    with transaction(session_factory(engine)) as s:
        s.add(Connection(participant_id=a, node_id=live))
        s.execute(update(Node).where(Node.id == live).values(heartbeat_at=db_now(s) + timedelta(seconds=60)))
    writer = GameWriter(engine).start()
    try:
        assert asyncio.run(asyncio.wait_for(registry.take_over(a, writer), 10)) == "live"
    finally:
        writer.stop()
    engine.dispose()


def test_the_app_registers_beats_and_stops_as_a_node(tmp_path):
    from fastapi.testclient import TestClient
    from game_support import settings_for
    from ida_study.app.main import create_app

    settings = settings_for(tmp_path).model_copy(update={"node": "solo", "heartbeat_s": 0.2, "inference": "thread"})
    app = create_app(settings, study=False)
    with TestClient(app):
        import time

        deadline = time.monotonic() + 20
        while True:  # the first heartbeat brings the health
            with session_factory(app.state.engine)() as s:
                row = s.scalars(select(Node)).one()
            if row.health is not None or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert (row.name, row.stopped_at, row.pid) == ("solo", None, os.getpid())
        assert row.health is not None and row.health["lanes"] >= 1 and row.health["sessions"] == 0
    engine = make_engine(settings.db)
    with session_factory(engine)() as s:
        assert s.scalars(select(Node)).one().stopped_at is not None
    engine.dispose()


def test_nginx_config_is_generated_valid_and_shipped(tmp_path, capsys):
    nodes = ["127.0.0.1:8001", "127.0.0.1:8002"]
    text = render_nginx(nodes, command="ida-study deploy nginx --node 127.0.0.1:8001 --node 127.0.0.1:8002")
    assert (REPO / "deploy" / "nginx-nodes.conf").read_text() == text  # deploy/ is this command's output
    for want in ("hash $ida_participant consistent", "server 127.0.0.1:8001 max_fails=1", "proxy_next_upstream error timeout",
                 "proxy_set_header Upgrade $http_upgrade", "X-Forwarded-Proto $scheme", "proxy_read_timeout 1h",
                 "~^/(?:p|api/p|ws/game|ws/input-check)/(?<ida_token>[^/]+)"):
        assert want in text, want
    with pytest.raises(ValueError, match="not HOST:PORT"):
        render_nginx(["127.0.0.1"])
    with pytest.raises(ValueError, match="given twice"):
        render_nginx(nodes + nodes[:1])
    assert main(["deploy", "nginx", "--node", "bad node"]) == 2
    assert "is not HOST:PORT" in capsys.readouterr().err
    out = tmp_path / "nginx.conf"
    assert main(["deploy", "nginx", *[a for n in nodes for a in ("--node", n)], "--standalone", str(tmp_path),
                 "--listen", "127.0.0.1:18080", "--out", str(out)]) == 0
    if NGINX is None:
        if os.environ.get("CI"):
            pytest.fail("nginx is missing; .ci/run installs it")
        pytest.skip("nginx is not installed")
    check = subprocess.run([NGINX, "-t", "-p", str(tmp_path), "-c", str(out), "-e", str(tmp_path / "error.log"),
                            "-g", f"pid {tmp_path / 'nginx.pid'};"], capture_output=True, text=True, timeout=30)
    assert check.returncode == 0, check.stderr
    # the snippet for conf.d, inside a minimal http block
    (tmp_path / "snippet.conf").write_text(text)
    (tmp_path / "main.conf").write_text(f"events {{}}\nhttp {{\n include {tmp_path / 'snippet.conf'};\n}}\n")
    check = subprocess.run([NGINX, "-t", "-p", str(tmp_path), "-c", str(tmp_path / "main.conf"), "-e",
                            str(tmp_path / "error.log"), "-g", f"pid {tmp_path / 'nginx.pid'};"],
                           capture_output=True, text=True, timeout=30)
    assert check.returncode == 0, check.stderr


def test_serve_refuses_a_node_name_a_live_server_holds(tmp_path):
    import socket
    import sys

    db = f"sqlite:///{tmp_path / 'study.db'}"
    add_participants(db, 1)
    engine = make_engine(db)
    with transaction(session_factory(engine)) as s:
        _node(s, "taken", age_s=0.0, heartbeat_s=60.0, host="the-other-box", pid=77)
    engine.dispose()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    env["IDA_STUDY_INFERENCE"] = "thread"
    out = subprocess.run([sys.executable, "-m", "ida_study.cli", "serve", "--db", db, "--node", "taken", "--port",
                          str(port), "--protocol", str(REPO / "tests" / "protocols" / "legacy_demo.yaml")],
                         capture_output=True, text=True, timeout=180, env=env, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "cannot join the database's servers: the node name 'taken' is in use by a live server" in out.stderr
