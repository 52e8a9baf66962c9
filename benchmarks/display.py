"""Display benchmark: real Chromium plays whole blocks over emulated networks, in each display mode.

    python benchmarks/display.py [--episodes 2 --step-limit 400] [--out docs/results/display.md]

The server runs as a subprocess on 127.0.0.1 (the real app, tick scheduler and inference worker
processes, as `ida-study serve` runs them; a SQLite file in a temporary folder; IDA blocks at 50
steps/s). Chromium (/usr/bin/chromium, headless, through Playwright) opens the game page through a
**delaying TCP proxy** that runs inside this benchmark on loopback (this machine's kernel has no
netem). Every chunk of bytes read on one side is written to the other after the network's delay:

- ``loopback``: no proxy at all;
- ``50ms+-20``: 50 ms one way, plus uniform jitter of +-20 ms, in each direction;
- ``100ms+-30,1%loss``: 100 ms +- 30 ms, and 1 % of chunks are "lost". Over TCP a lost segment is
  not gone: it is retransmitted, and every byte behind it waits (head-of-line blocking). A lost
  chunk therefore arrives after a fast-retransmit delay (one more round trip, 2 x the mean
  one-way delay, plus 40 ms for the duplicate ACKs of the following segments), and the chunks
  after it queue behind it.

A chunk never overtakes the one before it (TCP delivers in order), so jitter bunches frames up
as it would on a real connection. A keyboard pilot (gymnasium's heuristic lander controller turned
into key presses, with a random slip one time in ten, seeded) flies every episode of the block. Per network and display
mode the report gives:

- the share of display frames (animation frames while the lander flies) that **repeat** the drawn
  state (it did not move) or **skip** (it moved a whole physics step further than the time since
  the previous display frame warrants) and the mean pacing error, from `pacing()` in web/display.js;
- the gap between server frames as they arrived in the page, p50 / p99 / max;
- input-to-displayed-frame latency p50 / p95: from the page sending a changed input to the first
  animation frame whose drawn state depends on a server frame that applied it;
- late server ticks (the hub's count) and the stalls the page reported (frames stopped for more
  than display.stall_ms) with the time they cost.

Display modes: ``newest`` (display.interpolate: false) and ``interp:D`` (interpolate with
delay_ms D); ``--modes`` picks them. ``--out`` writes the markdown table with the command, the
machine's load and the other busy processes (the numbers are noisy on a shared machine).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SPS = 50
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-background-timer-throttling", "--disable-renderer-backgrounding"]


@dataclass(frozen=True)
class Network:
    name: str
    delay_ms: float = 0.0  # one way, each direction
    jitter_ms: float = 0.0  # uniform +- this
    loss: float = 0.0  # share of chunks that need a retransmission

    @property
    def proxied(self) -> bool:
        return self.delay_ms > 0 or self.jitter_ms > 0 or self.loss > 0


NETWORKS = {
    "loopback": Network("loopback"),
    "50ms+-20": Network("50ms+-20", 50, 20),
    "100ms+-30,1%loss": Network("100ms+-30,1%loss", 100, 30, 0.01),
}


# -- the delaying proxy -------------------------------------------------------------------------
class DelayProxy:
    """A TCP proxy on 127.0.0.1 that delays every chunk by the network's delay, jitter and loss
    (in order: a chunk never overtakes the one before it). Runs its own event loop on a thread."""

    def __init__(self, upstream_port: int, net: Network, seed: int = 0) -> None:
        self.upstream_port = upstream_port
        self.net = net
        self.rng = random.Random(seed)
        self.port = 0
        self.chunks = 0
        self.lost = 0
        self.hold_until = 0.0  # nothing is delivered before this (loop time): see hold()
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"proxy-{net.name}", daemon=True)

    def __enter__(self) -> DelayProxy:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("the delaying proxy did not start")
        return self

    def __exit__(self, *exc) -> None:
        async def shutdown() -> None:
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._loop.stop()

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop)
        self._thread.join(10)

    def hold(self, seconds: float) -> None:
        """Deliver nothing for ``seconds`` from now, then everything that queued meanwhile (a stall)."""
        self.hold_until = time.monotonic() + seconds  # the loop's clock is time.monotonic()

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        server = self._loop.run_until_complete(asyncio.start_server(self._handle, "127.0.0.1", 0))
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            server.close()
            self._loop.close()

    def _delay_s(self) -> float:
        net = self.net
        d = net.delay_ms + self.rng.uniform(-net.jitter_ms, net.jitter_ms)
        self.chunks += 1
        if net.loss and self.rng.random() < net.loss:
            self.lost += 1
            d += 2 * net.delay_ms + 40.0  # fast retransmit: a round trip more, after three duplicate ACKs
        return max(0.0, d) / 1e3

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            writer.close()
            return
        for sock_writer in (writer, up_writer):
            sock = sock_writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(self._pump(reader, up_writer), self._pump(up_reader, writer), return_exceptions=True)

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()

        async def deliver() -> None:
            while True:
                at, data = await queue.get()
                wait = at - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if data is None:
                    break
                dst.write(data)
                await dst.drain()
            dst.close()

        sender = loop.create_task(deliver())
        last = 0.0
        try:
            while data := await src.read(65536):
                last = max(last, loop.time() + self._delay_s(), self.hold_until)
                queue.put_nowait((last, data))
        except (ConnectionError, OSError):
            pass
        queue.put_nowait((last, None))
        try:
            await sender
        except (ConnectionError, OSError):
            pass


# -- the server (runs in the subprocess) --------------------------------------------------------
def serve(db: str, port: int, sps: int, step_limit: int, episodes: int, workers: int) -> None:
    """The benchmark server: each participant plays one IDA block, drawn as its display says."""
    import uvicorn
    from ida_study.app.game.sim import open_simulator_process
    from ida_study.app.main import UVICORN_WS_OPTIONS, create_app
    from ida_study.store.settings import Settings
    from ida_study.study.blockspec import BlockSpec

    spec = BlockSpec(participant_id=0, kind="test", block_index=0, condition_id="ida", label="C", mode="ida",
                     gamma=0.2, n_episodes=episodes, steps_per_second=sps, step_limit=step_limit, countdown_s=1.0)

    class Blocks:
        def current_block(self, session, participant):
            if participant.state != "block":
                return None
            return replace(spec, participant_id=participant.id, seed=1000 + participant.seed,
                           display=display_of(participant.condition_order[0]))

        def finish_block(self, session, participant):
            participant.state = "done"

    sim = open_simulator_process(workers=workers, torch_threads=1)  # the shipped weights, as serve loads them
    app = create_app(Settings(db=db, torch_threads=1), controller=sim, blocks=Blocks(), study=False)

    @app.get("/bench/stats")
    def stats(reset: bool = False) -> dict:
        hub = app.state.hub
        out = hub.stats.summary()
        if reset:
            hub.stats.reset()
        return out

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", **UVICORN_WS_OPTIONS)


def display_of(mode: str):
    """The protocol's display section for a mode name: ``newest``, ``interp:DELAY_MS`` or ``default``
    (the protocol's default)."""
    from ida_study.study.protocol import Display

    if mode == "default":
        return Display()
    if mode == "newest":
        return Display(interpolate=False)
    kind, _, delay = mode.partition(":")
    if kind != "interp" or not delay:
        raise ValueError(f"display mode {mode!r}: use 'newest', 'interp:DELAY_MS' or 'default'")
    return Display(interpolate=True, delay_ms=float(delay))


def participants(db: str, modes: list[str]) -> list[str]:
    """One participant (in a block) per mode; returns their tokens."""
    from ida_study.store.db import init_db, make_engine, session_factory, transaction
    from ida_study.store.models import Participant, ProtocolVersion

    engine = make_engine(db)
    init_db(engine)
    tokens = []
    with transaction(session_factory(engine)) as s:
        v = ProtocolVersion(name="display", version="1", content_hash=secrets.token_hex(32), snapshot="name: display")
        s.add(v)
        s.flush()
        for i, mode in enumerate(modes):
            tok = secrets.token_urlsafe(16)
            s.add(Participant(token=tok, protocol_version_id=v.id, order_index=0, condition_order=[mode], seed=i,
                              state="block"))
            tokens.append(tok)
    engine.dispose()
    return tokens


# -- one block in Chromium ----------------------------------------------------------------------
def pilot_keys(obs: list[float] | None) -> set[str]:
    """Keys a steady pilot holds for observation ``obs``: gymnasium's heuristic lander controller
    (hover and point towards the pad), as keys: the main engine when the heuristic wants more than
    half of it, a side engine when it wants more than half of one."""
    if obs is None:
        return set()
    x, y, vx, vy, angle, omega, leg0, leg1, goal = obs
    angle_target = max(-0.4, min(0.4, (x - goal) * 0.5 + vx * 1.0))
    hover_target = 0.55 * abs(x - goal)
    angle_todo = (angle_target - angle) * 0.5 - omega * 1.0
    hover_todo = (hover_target - y) * 0.5 - vy * 0.5
    if leg0 or leg1:
        angle_todo, hover_todo = 0.0, -vy * 0.5
    keys = set()
    if hover_todo * 20 - 1 > 0:
        keys.add("ArrowUp")
    side = -angle_todo * 20  # the env's side action; +1 pushes right (web/input.js: ArrowRight)
    if side > 0.5:
        keys.add("ArrowRight")
    elif side < -0.5:
        keys.add("ArrowLeft")
    return keys


def fly(page, seed: int, timeout_s: float) -> None:
    """Fly until the block is done: every 50-150 ms the heuristic pilot's keys from the newest frame
    (a slip now and then: a random key instead), pressed and released through Playwright's keyboard."""
    rng = random.Random(seed)
    deadline = time.monotonic() + timeout_s
    page.locator("canvas").focus()
    held: set[str] = set()
    while time.monotonic() < deadline:
        if page.locator("#result").count():
            for key in held:
                page.keyboard.up(key)
            return
        want = pilot_keys(page.evaluate("window.__idaMeasure.last ? window.__idaMeasure.last.obs : null"))
        if rng.random() < 0.1:
            want = {rng.choice(["ArrowUp", "ArrowLeft", "ArrowRight"])}
        for key in held - want:
            page.keyboard.up(key)
        for key in want - held:
            page.keyboard.down(key)
        held = want
        page.wait_for_timeout(int(rng.uniform(50, 150)))  # Playwright delivers the page's events while it waits
    raise RuntimeError(f"the block did not finish within {timeout_s:.0f} s")


def summarize(measure: dict, pace: dict, period_ms: float) -> dict:
    """The report's numbers from the page's records (see web/game.js, `measure`)."""
    frames = measure["frames"]
    gaps = []
    for a, b in zip(frames, frames[1:], strict=False):
        if a["ep"] == b["ep"] and a["t"] >= 1:  # frame 0 -> 1 spans the countdown
            gaps.append(b["at"] - a["at"])
    draws = measure["draws"]
    draw_at = np.array([d["at"] for d in draws])
    latencies, arrivals = [], []
    for inp in measure["inputs"]:
        if not inp["playing"]:
            continue
        shown = next((d for d in draws[int(np.searchsorted(draw_at, inp["at"])):]
                      if d["ep"] == inp["ep"] and d["seq"] >= inp["seq"]), None)
        if shown is not None:
            latencies.append(shown["at"] - inp["at"])
        got = next((f for f in frames if f["at"] >= inp["at"] and f["ep"] == inp["ep"] and f["seq"] >= inp["seq"]), None)
        if got is not None:
            arrivals.append(got["at"] - inp["at"])
    stalls = [e for e in measure["events"] if e.get("type") == "stall"]
    backwards = sum(1 for a, b in zip(draws, draws[1:], strict=False) if a["ep"] == b["ep"] and b["pos"] < a["pos"])

    def pct(xs: list[float], q: float) -> float:
        return float(np.percentile(xs, q)) if xs else float("nan")

    return {
        "backwards": backwards,
        "display_frames": pace["frames"], "repeat_share": pace["repeatShare"], "skip_share": pace["skipShare"],
        "pacing_error_steps": pace["meanError"],
        "display_hz": pace["frames"] / max(1e-9, sum(b["at"] - a["at"] for a, b in zip(draws, draws[1:], strict=False)
                                                    if a["ep"] == b["ep"]) / 1e3),
        "frames": len(frames), "gap_ms_p50": pct(gaps, 50), "gap_ms_p99": pct(gaps, 99),
        "gap_ms_max": max(gaps) if gaps else float("nan"),
        "inputs": len(latencies), "latency_ms_p50": pct(latencies, 50), "latency_ms_p95": pct(latencies, 95),
        "input_to_frame_ms_p50": pct(arrivals, 50),
        "stalls": len(stalls), "stall_lost_s": sum(e["lost_ms"] for e in stalls) / 1e3,
    }


def run_block(browser, url: str, seed: int, period_ms: float, timeout_s: float) -> dict:
    """Open the measured game page at ``url``, fly the block, return the page's numbers."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    fly(page, seed, timeout_s)
    result = page.locator("#result").inner_text()
    if not result.startswith("block done"):
        raise RuntimeError(f"the block did not finish: {result}")
    measure = page.evaluate("window.__idaMeasure")
    pace = page.evaluate("async (p) => (await import('/static/display.js')).pacing(window.__idaMeasure.draws, p)",
                         period_ms)
    ctx.close()
    if errors:
        raise RuntimeError(f"JavaScript errors in the page: {errors}")
    return summarize(measure, pace, period_ms)


def run_network(browser, net: Network, server_port: int, token: str, seed: int, period_ms: float,
                timeout_s: float, stats=None) -> dict:
    """One block over ``net`` (a DelayProxy in front of the server unless loopback)."""
    def url(port: int) -> str:
        return f"http://127.0.0.1:{port}/static/play.html?token={token}&measure=1"

    if stats is not None:
        stats(reset=True)
    if net.proxied:
        with DelayProxy(server_port, net, seed) as proxy:
            out = run_block(browser, url(proxy.port), seed, period_ms, timeout_s)
            out["proxy_chunks"], out["proxy_lost"] = proxy.chunks, proxy.lost
    else:
        out = run_block(browser, url(server_port), seed, period_ms, timeout_s)
    if stats is not None:
        s = stats()
        out["ticks"], out["late_ticks"] = s["ticks"], s["late_ticks"]
    return out


# -- the report -------------------------------------------------------------------------------
def _other_busy_processes(min_cpu: float = 10.0) -> list[str]:
    out = subprocess.run(["ps", "-eo", "pid,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    busy = []
    for line in out.splitlines()[1:]:
        pid, cpu, *args = line.split(None, 2)
        cmd = " ".join(args)
        if int(pid) != os.getpid() and float(cpu) >= min_cpu and "benchmarks/display.py" not in cmd:
            busy.append(f"{float(cpu):.0f}% {cmd[:100]}")
    return busy


def _fmt(v: float, nd: int = 0) -> str:
    return "–" if v != v else f"{v:.{nd}f}"


def table(rows: list[dict]) -> str:
    lines = ["| network | display | display frames (Hz) | repeat | skip | pacing error (steps) | server-frame gap p50 / p99 / max (ms) "
             "| input → displayed p50 / p95 (ms) | input → frame arrived p50 (ms) | late ticks | stalls (s lost) | drawn backwards |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(
            f"| {r['network']} | {r['mode']} | {r['display_frames']} ({r['display_hz']:.0f}) | {100 * r['repeat_share']:.1f} % "
            f"| {100 * r['skip_share']:.1f} % | {r['pacing_error_steps']:.2f} "
            f"| {_fmt(r['gap_ms_p50'])} / {_fmt(r['gap_ms_p99'])} / {_fmt(r['gap_ms_max'])} "
            f"| {_fmt(r['latency_ms_p50'])} / {_fmt(r['latency_ms_p95'])} | {_fmt(r['input_to_frame_ms_p50'])} "
            f"| {r['late_ticks']} of {r['ticks']} | {r['stalls']} ({r['stall_lost_s']:.1f}) | {r['backwards']} |")
    return "\n".join(lines)


def _wait_up(base: str, proc: subprocess.Popen) -> None:
    import httpx

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"benchmark server exited with {proc.returncode}")
        try:
            httpx.get(base + "/bench/stats", timeout=2)
            return
        except httpx.HTTPError:
            time.sleep(0.3)
    raise RuntimeError("benchmark server did not start")


def measure(networks: list[str], modes: list[str], episodes: int, step_limit: int, workers: int = 2,
            seed: int = 0) -> tuple[list[dict], str]:
    """One block per network and display mode against a fresh benchmark server (a subprocess);
    returns a row per block and Chromium's version."""
    import httpx
    from playwright.sync_api import sync_playwright
    from tqdm import tqdm

    runs = [(net, mode) for net in networks for mode in modes]
    rows = []
    with tempfile.TemporaryDirectory(prefix="ida-display-") as tmp:
        db = f"sqlite:///{Path(tmp) / 'display.db'}"
        tokens = participants(db, [m for _net, m in runs])
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen([sys.executable, __file__, "--serve", "--db", db, "--port", str(port),
                                 "--step-limit", str(step_limit), "--episodes", str(episodes),
                                 "--workers", str(workers)], env=env)
        try:
            base = f"http://127.0.0.1:{port}"
            _wait_up(base, proc)

            def stats(reset: bool = False) -> dict:
                return httpx.get(base + "/bench/stats", params={"reset": reset}, timeout=10).json()

            block_s = episodes * (step_limit / SPS + 3)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                chromium_version = browser.version
                bar = tqdm(list(zip(runs, tokens, strict=True)), desc="blocks", unit="block")
                for (net, mode), token in bar:
                    bar.set_postfix_str(f"{net} / {mode}")
                    r = run_network(browser, NETWORKS[net], port, token, seed, 1000 / SPS, 3 * block_s + 60, stats)
                    rows.append({"network": net, "mode": mode, **r})
                browser.close()
        finally:
            proc.terminate()
            proc.wait(60)
    return rows, chromium_version


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--networks", nargs="+", choices=list(NETWORKS), default=list(NETWORKS))
    ap.add_argument("--modes", nargs="+", default=["newest", "interp:40", "interp:60", "interp:80"],
                    help="display modes: newest, interp:DELAY_MS, default (one block per network and mode)")
    ap.add_argument("--episodes", type=int, default=2, help="episodes in each block")
    ap.add_argument("--step-limit", type=int, default=400, help="steps before an episode times out (400 = 8 s)")
    ap.add_argument("--workers", type=int, default=2, help="the server's inference worker processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="write the results as markdown here")
    ap.add_argument("--json", type=Path, help="write the raw numbers as JSON here")
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--db", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.db, args.port, SPS, args.step_limit, args.episodes, args.workers)
        return 0
    for m in args.modes:
        display_of(m)  # a bad mode stops here, before anything starts
    load_before = os.getloadavg()
    busy_before = _other_busy_processes()
    t_start = time.monotonic()
    rows, chromium_version = measure(args.networks, args.modes, args.episodes, args.step_limit, args.workers,
                                     args.seed)
    elapsed = time.monotonic() - t_start
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.out:
        cmd = "python benchmarks/display.py " + " ".join(sys.argv[1:])
        busy_after = _other_busy_processes()
        lines = [
            "# Display: frame pacing and latency in real Chromium over emulated networks",
            "",
            f"Command: `{cmd}` ({elapsed:.0f} s). Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on "
            f"{platform.node()} ({os.cpu_count()} cores, Python {platform.python_version()}, Chromium {chromium_version}, "
            f"headless); the server as `ida-study serve` runs it ({args.workers} inference worker processes), IDA "
            f"blocks of {args.episodes} episodes at {SPS} steps/s (step limit {args.step_limit}), flown by a seeded "
            "heuristic keyboard pilot. Networks are emulated by the benchmark's delaying TCP proxy (see the "
            "benchmark's docstring): the delay applies to each direction, so the round trip is twice it.",
            "",
            f"Load average (1, 5, 15 min) before: {', '.join(f'{x:.2f}' for x in load_before)}; after: "
            f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}. Other busy processes (ps lifetime %CPU >= 10): "
            + ("; ".join(sorted(set(busy_before + busy_after))) or "none") + ". On a shared machine the "
            "numbers are noisy: a late server tick or a slow compositor frame shows as repeats, and one run is "
            "one block per row.",
            "",
            table(rows),
            "",
        ]
        args.out.write_text("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
