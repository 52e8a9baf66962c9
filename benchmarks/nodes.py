"""Several nodes behind nginx: N bots through nginx on K `ida-study serve` nodes sharing one PostgreSQL
database, optionally killing (SIGKILL) a node that serves a bot mid-episode.

    python benchmarks/nodes.py --nodes 2 --bots 12 --kill --out docs/results/nodes.md

Everything is real and local: a private PostgreSQL cluster (tests/pg_support.py: initdb in a
temporary folder, durability off), the nodes as `ida-study serve --node ... --heartbeat 1`
subprocesses, Debian's nginx with the configuration `ida-study deploy nginx --standalone` writes,
and `ida-study bots` through nginx. The protocol is the demo with pilot-only conditions (no
inference workers: the nodes compete for this machine's cores with the bots already) at
``--steps-per-second`` with ``--step-limit`` steps per episode, two episodes per block. Reports:
the time for all bots to complete, the participants each node served, the episodes aborted by the
kill and how long the participant's game was interrupted, and each node's late ticks (from its
heartbeat's health). Results go to stdout, and with ``--out`` to a Markdown file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
from sqlalchemy import create_engine, text

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # pg_support: the suite's private PostgreSQL cluster; live_support
from ida_study.commands.deploy import render_nginx  # noqa: E402
from live_support import pilot_protocol  # noqa: E402
from pg_support import private_cluster  # noqa: E402

TOKEN = "nodes-benchmark-admin-token-0123456789"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, what: str, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"{what} exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise SystemExit(f"{what} did not listen on {port} within {timeout} s")


def _protocol(folder: Path, sps: int, step_limit: int) -> Path:
    return pilot_protocol(folder, no_waits=True, name="nodes-benchmark.yaml", steps_per_second=sps,
                          step_limit=step_limit, episodes_per_block=2)


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    env.update(IDA_STUDY_INFERENCE="thread", IDA_STUDY_ADMIN_TOKEN=TOKEN, IDA_STUDY_SALT="nodes-benchmark-salt")
    return env


def run(args: argparse.Namespace) -> dict:
    nginx = shutil.which("nginx") or "/usr/sbin/nginx"
    with private_cluster() as pg, tempfile.TemporaryDirectory(prefix="ida-nodes-") as tmp:
        tmp = Path(tmp)
        os.chmod(tmp, 0o755)
        with pg.admin() as conn:
            conn.execute('CREATE DATABASE "bench"')
        db = pg.url("bench")
        protocol = _protocol(tmp, args.steps_per_second, args.step_limit)
        nodes = []
        for i in range(args.nodes):
            name, port = f"node-{i + 1}", _free_port()
            (tmp / name).mkdir()
            log = (tmp / name / "serve.log").open("w")
            proc = subprocess.Popen([sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(protocol),
                                     "--db", db, "--port", str(port), "--node", name, "--heartbeat", "1",
                                     "--log-level", "warning"], stdout=log, stderr=subprocess.STDOUT,
                                    env=_env(), cwd=tmp / name)
            nodes.append({"name": name, "port": port, "proc": proc, "log": log})
        proxy = None
        try:
            for n in nodes:
                _wait_port(n["port"], n["proc"], n["name"])
            ndir = tmp / "nginx"
            ndir.mkdir()
            nport = _free_port()
            conf = ndir / "nginx.conf"
            conf.write_text(render_nginx([f"127.0.0.1:{n['port']}" for n in nodes], listen=f"127.0.0.1:{nport}",
                                         standalone=ndir, user="root" if os.geteuid() == 0 else None))
            proxy = subprocess.Popen([nginx, "-p", str(ndir), "-c", str(conf), "-e", str(ndir / "error.log"),
                                      "-g", f"daemon off; pid {ndir / 'nginx.pid'};"])
            _wait_port(nport, proxy, "nginx")
            text_out = (tmp / nodes[0]["name"] / "serve.log").read_text()
            link = re.search(r"open participant link: (\S+)", text_out).group(1)
            link = re.sub(r"^http://127\.0\.0\.1:\d+", f"http://127.0.0.1:{nport}", link)
            engine = create_engine(db)
            t0 = time.monotonic()
            bots = subprocess.Popen([sys.executable, "-m", "ida_study.cli", "bots", "--url", link, "--n",
                                     str(args.bots), "--seed", "11", "--json"], stdout=subprocess.PIPE,
                                    text=True, env=_env())  # its progress bar on stderr
            killed = None
            if args.kill:
                while killed is None and bots.poll() is None:
                    with engine.connect() as conn:
                        row = conn.execute(text(
                            "SELECT n.name FROM connections c JOIN nodes n ON n.id = c.node_id JOIN episodes e "
                            "ON e.participant_id = c.participant_id AND e.outcome IS NULL AND e.node_id = c.node_id "
                            "WHERE c.closed_at IS NULL AND (SELECT count(*) FROM steps s WHERE s.episode_id = e.id) "
                            ">= 20 LIMIT 1")).first()
                    if row is not None and time.monotonic() - t0 > args.kill_after:
                        victim = next(n for n in nodes if n["name"] == row[0])
                        victim["proc"].send_signal(signal.SIGKILL)
                        victim["proc"].wait(10)
                        killed = {"node": row[0], "at_s": round(time.monotonic() - t0, 1)}
                    time.sleep(0.05)
            out, _ = bots.communicate(timeout=1800)
            wall = time.monotonic() - t0
            reports = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
            with engine.connect() as conn:
                served = dict(conn.execute(text(
                    "SELECT n.name, count(DISTINCT c.participant_id) FROM connections c JOIN nodes n "
                    "ON n.id = c.node_id GROUP BY n.name")).all())
                aborted = conn.execute(text(
                    "SELECT e.id, e.steps, e.ended_at, (SELECT min(x.started_at) FROM episodes x WHERE x.block_id = "
                    "e.block_id AND x.id > e.id) FROM episodes e WHERE e.outcome = 'aborted'")).all()
                completed = conn.scalar(text("SELECT count(*) FROM participants WHERE status = 'completed'"))
                dup = conn.scalar(text("SELECT count(*) FROM (SELECT episode_id, t FROM steps GROUP BY episode_id, t "
                                       "HAVING count(*) > 1) d"))
            engine.dispose()
            view = httpx.get(f"http://127.0.0.1:{nport}/api/admin/nodes", timeout=30,
                             headers={"Authorization": f"Bearer {TOKEN}"}).json()["nodes"]
        finally:
            if proxy is not None and proxy.poll() is None:
                proxy.send_signal(signal.SIGQUIT)
                proxy.wait(15)
            for n in nodes:
                if n["proc"].poll() is None:
                    n["proc"].terminate()
                    n["proc"].wait(30)
                n["log"].close()
    gaps = [(later - ended).total_seconds() for _i, _s, ended, later in aborted if later is not None]
    return {
        "bots": args.bots, "nodes": args.nodes, "completed": completed,
        "bots_ok": sum(r["error"] is None and bool(r["completion_code"]) for r in reports),
        "wall_s": round(wall, 1), "loadavg_1min": round(os.getloadavg()[0], 2), "killed": killed, "served": served,
        "aborted": [{"episode": i, "steps": s} for i, s, _e, _l in aborted],
        "interrupted_s": [round(g, 1) for g in gaps], "duplicated_steps": dup,
        "reconnects": sum(b["reconnects"] for r in reports for b in r["blocks"]),
        "bot_seconds_max": max((r["seconds"] for r in reports), default=None),
        "node_health": {n["name"]: {"status": n["status"], **{k: (n["health"] or {}).get(k) for k in
                                                             ("ticks", "late_ticks", "late_fraction")}}
                        for n in view},
    }


def markdown(res: dict, command: str) -> str:
    lines = [f"# {res['bots']} bots through nginx on {res['nodes']} nodes (one PostgreSQL database)", "",
             f"Command: `{command}`", "",
             f"Run {datetime.now(UTC):%Y-%m-%d %H:%M} UTC on {platform.node()} ({os.cpu_count()} cores, "
             f"{platform.python_version()}); the nodes, nginx, PostgreSQL (durability off) and the bots all on "
             "this machine, shared with other work (see docs/deploy.md).", "",
             "| what | value |", "| --- | --- |",
             f"| bots completed | {res['bots_ok']} / {res['bots']} (participants completed in the database: "
             f"{res['completed']}) |",
             f"| `ida-study bots` start to exit (with its start-up) | {res['wall_s']} s (slowest bot {res['bot_seconds_max']} s) |",
             f"| machine load average (1 min) at the end | {res['loadavg_1min']} |",
             f"| participants served per node | {', '.join(f'{k}: {v}' for k, v in sorted(res['served'].items()))} |"]
    if res["killed"]:
        lines += [f"| node killed (SIGKILL, mid-episode) | {res['killed']['node']} at {res['killed']['at_s']} s |",
                  f"| episodes stored as aborted | {len(res['aborted'])} "
                  f"({', '.join(str(a['steps']) + ' steps' for a in res['aborted'])}) |",
                  f"| interrupted episode's end to its replay's start | {', '.join(f'{g} s' for g in res['interrupted_s'])} |",
                  f"| bot reconnects | {res['reconnects']} |"]
    lines.append(f"| duplicated step rows | {res['duplicated_steps']} |")
    for name, h in sorted(res["node_health"].items()):
        frac = h["late_fraction"]
        lines.append(f"| {name}: status, ticks, late ticks | {h['status']}, {h['ticks']}, "
                     f"{h['late_ticks']} ({'-' if frac is None else f'{100 * frac:.2f} %'}) |")
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nodes", type=int, default=2)
    p.add_argument("--bots", type=int, default=12)
    p.add_argument("--kill", action="store_true", help="SIGKILL a node serving a bot mid-episode")
    p.add_argument("--kill-after", type=float, default=5.0, help="not before this many seconds (default 5)")
    p.add_argument("--steps-per-second", type=int, default=50)
    p.add_argument("--step-limit", type=int, default=250)
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    res = run(args)
    print(json.dumps(res, indent=1))
    if args.out:
        args.out.write_text(markdown(res, "python " + " ".join(sys.argv)))


if __name__ == "__main__":
    main()
