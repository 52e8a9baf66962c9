"""`ida-study serve` as a user starts it: a subprocess that prints working links and serves the game."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import yaml

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pilot_only_protocol(tmp_path: Path) -> Path:
    doc = yaml.safe_load((REPO / "study_protocols" / "demo.yaml").read_text())
    for cond in doc["conditions"]:
        cond["mode"] = "pilot"  # needs no weights, so the test runs before the expert is trained
        cond.pop("gamma", None)
    path = tmp_path / "pilot_only.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_serve_prints_links_that_work(tmp_path):
    port = _free_port()
    db = f"sqlite:///{tmp_path / 'serve.db'}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(_pilot_only_protocol(tmp_path)),
         "--db", db, "--port", str(port), "--log-level", "warning"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path,
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while not any(line.startswith("admin token") for line in lines):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            lines.append(proc.stdout.readline())
        text = "".join(lines)
        link = re.search(r"open participant link: (\S+)", text).group(1)
        token_file = Path(re.search(r"admin token: generated now and saved to (\S+)", text).group(1))
        token = token_file.read_text().strip()
        assert token and token not in text  # the token is in the private file, never printed
        assert f"admin dashboard: http://127.0.0.1:{port}/admin" in text
        url = link.replace("{{%PROLIFIC_PID%}}", "serve-test-1")
        for _ in range(100):  # uvicorn binds just after the links are printed
            try:
                r = httpx.get(url, follow_redirects=False, timeout=5)
                break
            except httpx.ConnectError:
                time.sleep(0.1)
        assert r.status_code == 303 and r.headers["location"].startswith("/p/")
        page = httpx.get(f"http://127.0.0.1:{port}{r.headers['location']}")
        assert page.status_code == 200 and "journey.js" in page.text
        assert httpx.get(f"http://127.0.0.1:{port}/static/game.js").status_code == 200
        admin = httpx.get(f"http://127.0.0.1:{port}/api/admin/overview", headers={"Authorization": f"Bearer {token}"})
        assert admin.status_code == 200, admin.text
        workers = _children(proc.pid)
        assert len(workers) == 2  # the game's inference worker processes (IDA_STUDY_INFERENCE_WORKERS)
    finally:
        proc.terminate()
        proc.wait(30)
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()], "worker processes outlived the server"


def _children(pid: int) -> list[int]:
    """Live worker processes (multiprocessing's spawned children) of ``pid``, from Linux /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z" and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return out


def test_serve_refuses_an_assisted_protocol_without_weights(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    out = subprocess.run(
        [sys.executable, "-m", "ida_study.cli", "serve", "--protocol", str(REPO / "study_protocols" / "demo.yaml"),
         "--db", f"sqlite:///{tmp_path / 'x.db'}", "--weights", str(tmp_path / "no-weights")],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert out.returncode == 2
    assert "copilot/ida conditions" in out.stderr and "no-weights" in out.stderr
