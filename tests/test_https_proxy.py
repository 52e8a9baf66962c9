"""One box behind HTTPS: Debian's real nginx with deploy/nginx-https.conf and a self-signed
certificate (openssl, in a temp folder), in front of a real `ida-study serve`, all on loopback.

Bots take part over https and wss (trusting the certificate through --cafile), the dashboard's
cookie is Secure behind https (and not on the server's own plain-http port), and the readiness
check, from `ida-study check --url` and from the dashboard's panel in Chromium, reports https in
front. Runs as a normal user and as root (CI): nginx's workers then run as nobody.
"""

from __future__ import annotations

import grp
import json
import os
import pwd
import re
import shutil
import socket
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pytest
from browser_support import CHROMIUM, CHROMIUM_ARGS, require_chromium, sign_in, wait_until
from live_support import REPO, ServeProcess, free_port, pilot_protocol

NGINX = "/usr/sbin/nginx"
TEMPLATE = REPO / "deploy" / "nginx-https.conf"
ADMIN = "Xo3h2kQ0pL7vT9wZ1cR5bN8mF4dS6gJ2aE0yU3iO7qW"  # 43 letters and digits: 43 × log2(62) = 256 bits


def _require(tool: str) -> None:
    if shutil.which(tool) is None:
        if os.environ.get("CI"):
            pytest.fail(f"CI is set but {tool} is missing; .ci/run installs it")
        pytest.skip(f"{tool} not installed (apt-get install -y nginx openssl)")


def self_signed(folder: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 (subjectAltName IP), its own CA, valid for a day."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True)
    return cert, key


def render_site(values: dict[str, str]) -> str:
    """deploy/nginx-https.conf with its {{ NAME }} placeholders filled in; every one must be."""
    text = TEMPLATE.read_text()
    for name, value in values.items():
        text = text.replace("{{ " + name + " }}", value)
    left = re.findall(r"\{\{ *\w+ *\}\}", text)
    assert not left, f"placeholders left unfilled: {left}"
    return text


class Nginx:
    """Debian's nginx as a subprocess, in a prefix folder of its own (config, logs, temp files, pid)."""

    def __init__(self, site: str) -> None:
        # a folder of its own, not pytest's (0700): as root the workers run as nobody and must reach it
        self.root = Path(tempfile.mkdtemp(prefix="ida-nginx-"))
        os.chmod(self.root, 0o755)
        (self.root / "site.conf").write_text(site)
        user = ""
        if os.geteuid() == 0:
            nobody = pwd.getpwnam("nobody")
            user = f"user nobody {grp.getgrgid(nobody.pw_gid).gr_name};"
        temps = "\n".join(f"  {kind}_temp_path {self.root / kind};" for kind in
                          ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
        (self.root / "nginx.conf").write_text(f"""{user}
worker_processes 1;
events {{ worker_connections 256; }}
http {{
  access_log off;
{temps}
  include {self.root / 'site.conf'};
}}
""")
        self.proc: subprocess.Popen | None = None

    def start(self, port: int, timeout: float = 20.0) -> Nginx:
        log = self.root / "error.log"
        cmd = [NGINX, "-p", str(self.root), "-c", str(self.root / "nginx.conf"), "-e", str(log),
               "-g", f"daemon off; pid {self.root / 'nginx.pid'};"]
        test = subprocess.run([*cmd[:-2], "-t"], capture_output=True, text=True)
        assert test.returncode == 0, f"nginx -t refused the rendered configuration:\n{test.stderr}"
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"nginx exited ({self.proc.returncode}): {self.proc.stderr.read()}"
                                   f"\n{log.read_text() if log.exists() else ''}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return self
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("nginx did not listen within 20 s") from None
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(20)
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """`ida-study serve` on 127.0.0.1, nginx with TLS in front: (server, https base URL, cert)."""
    _require(NGINX)
    _require("openssl")
    tmp = tmp_path_factory.mktemp("https")
    cert, key = self_signed(tmp)
    server = ServeProcess(tmp, pilot_protocol(tmp, no_waits=True, name="proxy.yaml", steps_per_second=240, step_limit=240,
                                                     episodes_per_block=1), env={"IDA_STUDY_ADMIN_TOKEN": ADMIN,
                                                        "IDA_STUDY_INFERENCE": "thread"}).start()
    https_port, http_port = free_port(), free_port()
    nginx = Nginx(render_site({"SERVER_NAME": "127.0.0.1", "HTTPS_LISTEN": f"127.0.0.1:{https_port}",
                               "HTTP_LISTEN": f"127.0.0.1:{http_port}", "UPSTREAM": f"127.0.0.1:{server.port}",
                               "CERT": str(cert), "KEY": str(key)}))
    try:
        nginx.start(https_port)
        yield server, f"https://127.0.0.1:{https_port}", cert, http_port
    finally:
        nginx.stop()
        server.stop()


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IDA_STUDY_")}
    env["IDA_STUDY_ADMIN_TOKEN"] = ADMIN
    return subprocess.run([sys.executable, "-m", "ida_study.cli", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=600)


def test_bots_complete_over_https_and_wss_through_nginx(stack):
    server, base, cert, http_port = stack
    auth = {"Authorization": f"Bearer {ADMIN}"}
    with httpx.Client(verify=ssl.create_default_context(cafile=str(cert)), timeout=30) as http:
        link = http.get(base + "/api/admin/overview", headers=auth).json()["links"]["open"]
    assert link.startswith(base + "/s/"), link  # the server builds it from what the proxy passed on
    path = link.removeprefix(base)
    done = _cli("bots", "--url", link, "--n", "2", "--pilot", "noisy", "--cafile", str(cert), "--json",
                "--protocol", str(server.protocol), cwd=server.tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    reports = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(reports) == 2 and all(r["completion_code"] and r["error"] is None for r in reports), reports
    assert all(len(r["blocks"]) == 4 for r in reports)  # practice + 3 test blocks, each through wss

    # the server has them as completed, with every episode stored
    with httpx.Client(verify=ssl.create_default_context(cafile=str(cert)), timeout=30) as http:
        rows = http.get(base + "/api/admin/overview", headers=auth).json()["participants"]
    assert sorted((p["status"], p["test_kind"]) for p in rows) == [("completed", "bot")] * 2, rows

    # without the CA the bots refuse the self-signed certificate (as a browser would)
    refused = _cli("bots", "--url", link, "--n", "1", "--json", "--protocol", str(server.protocol),
                   cwd=server.tmp_path)
    assert refused.returncode == 1
    assert "CERTIFICATE_VERIFY_FAILED" in refused.stdout, refused.stdout

    # plain http on nginx's port 80 stand-in is only a redirect to https
    r = httpx.get(f"http://127.0.0.1:{http_port}{path}", follow_redirects=False)
    assert r.status_code == 301 and r.headers["location"].startswith("https://127.0.0.1/")


def _login(base: str, verify) -> httpx.Response:
    return httpx.post(base + "/admin/login", data={"token": ADMIN}, headers={"Origin": base}, verify=verify,
                      follow_redirects=False, timeout=30)


def test_the_dashboard_cookie_is_secure_behind_https_only(stack):
    server, base, cert, _http_port = stack
    behind = _login(base, ssl.create_default_context(cafile=str(cert)))
    assert behind.status_code == 303, behind.text
    cookie = behind.headers["set-cookie"]
    assert "ida_admin=" in cookie and "; secure" in cookie.lower() and "httponly" in cookie.lower()
    assert behind.headers.get("strict-transport-security", "").startswith("max-age=")

    direct = _login(server.url, True)  # the server's own port, plain http
    assert direct.status_code == 303
    assert "; secure" not in direct.headers["set-cookie"].lower()
    assert "strict-transport-security" not in direct.headers


def test_the_readiness_check_sees_https_in_front(stack):
    server, base, cert, _http_port = stack
    common = ["--db", server.db, "--protocol", str(server.protocol), "--json"]
    seen = _cli("check", "--url", base, "--cafile", str(cert), *common, cwd=server.tmp_path)
    checks = {c["name"]: c for c in json.loads(seen.stdout)}
    assert checks["https"]["level"] == "ok", checks["https"]
    assert "X-Forwarded-Proto: https" in checks["https"]["message"]
    assert checks["admin_token"]["level"] == "ok" and "256 bits" in checks["admin_token"]["message"]
    assert checks["migrations"]["level"] == "ok"
    assert seen.returncode == max({"ok": 0, "warning": 1, "error": 2}[c["level"]] for c in checks.values())

    untrusted = _cli("check", "--url", base, *common, cwd=server.tmp_path)
    https = {c["name"]: c for c in json.loads(untrusted.stdout)}["https"]
    assert untrusted.returncode == 2 and https["level"] == "error" and "not trusted" in https["message"], https

    direct = _cli("check", "--url", server.url, *common, cwd=server.tmp_path)
    https = {c["name"]: c for c in json.loads(direct.stdout)}["https"]
    assert https["level"] == "warning" and "plain http" in https["message"], https  # straight to the server


def test_the_dashboard_panel_shows_the_checks_through_the_proxy(stack):
    server, base, _cert, _http_port = stack
    require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for url, https_level in ((base, "ok"), (server.url, "warning")):
                context = browser.new_context(ignore_https_errors=True)  # the test's self-signed certificate
                page = context.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda exc, errors=errors: errors.append(str(exc)))
                sign_in(page, url, ADMIN)
                wait_until(page, "document.querySelectorAll('#readiness tbody tr').length >= 7", 30)
                levels = page.evaluate("Object.fromEntries([...document.querySelectorAll('#readiness tbody tr')]"
                                       ".map(tr => [tr.dataset.check, tr.dataset.level]))")
                assert levels["https"] == https_level, (url, levels)
                assert levels["admin_token"] == "ok" and levels["migrations"] == "ok", levels
                assert set(levels) == {"https", "admin_token", "database", "migrations", "weights", "disk", "clock"}
                verdict = page.locator("#readiness-verdict").inner_text()
                assert re.match(r"(ready|not ready|ready, with warnings): \d+ ok", verdict), verdict
                assert not errors, errors
                context.close()
        finally:
            browser.close()
