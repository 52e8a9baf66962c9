"""The shared tick scheduler: every game session of the process, stepped in batches.

One asyncio task runs the loop. Each pass it collects the sessions whose next step is due (sessions
at the same steps-per-second share one tick grid, so they fall due together) and those starting an
episode, and sends them to the `Simulator` in ONE request: it resets those envs, makes ONE batched
`Controller.decide` call for all assisted sessions of the tick with each one's latest input, and
steps each env. Back on the loop, the hub queues the frames and the step rows and sleeps until the
next due step. The simulator runs in inference worker processes by default
(``IDA_STUDY_INFERENCE=process``: the loop serves sockets while they compute), or on a worker
thread of this process (``thread``). Each worker is a *lane*: a session lives on lane key % lanes,
each lane has at most one request in flight, and lane i's tick grid is offset by i / lanes of a
period, so the workers' computations interleave with the other lanes' socket work instead of
landing all at once. Rows go to the
`GameWriter` thread; frames go to a per-connection outbox drained by its own task, so neither the
database nor a slow client holds up a tick.

A tick is counted *late* when it starts more than ``late_after`` of its period after it was due.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Protocol

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from ida_study.app.game.messages import (
    BadMessage,
    InputMessage,
    RateWindow,
    StallMessage,
    VisibilityMessage,
    parse_client_message,
    to_pilot_input,
)
from ida_study.app.game.pause import is_paused, set_hidden
from ida_study.app.game.session import (
    GameSession,
    Phase,
    close_connection,
    open_block,
    open_connection,
    record_stall,
)
from ida_study.app.game.sim import TickReply, TickRequest
from ida_study.app.game.writer import GameWriter
from ida_study.app.models import Block, Participant
from ida_study.study.blockspec import BlockSpec

if TYPE_CHECKING:
    from ida_study.app.game.sim import Simulation
    from ida_study.app.nodes import NodeRegistry

log = logging.getLogger("ida_study.game")

MAX_TOKEN_CHARS = 64
MAX_BAD_MESSAGES = 200  # per connection; a client past this is broken or hostile: close it
MAX_MESSAGES_PER_S = 300  # the browser client sends at most one input per animation frame (60-240 Hz)
OUTBOX_FRAME_LIMIT = 100  # frames queued for a client that does not read are dropped beyond this
MAX_STALLS = 5000  # stall reports stored per connection (a real one is >= 50 ms of frozen picture)

# Websocket close codes (4000-4999 are the application's own).
CLOSE_DONE = 1000
CLOSE_POLICY = 1008
CLOSE_ERROR = 1011
CLOSE_REPLACED = 4000
CLOSE_UNKNOWN_TOKEN = 4404
CLOSE_NO_BLOCK = 4409


class BlockSource(Protocol):
    """Which block a participant plays, and advancing them when it is done (the journey's side)."""

    def current_block(self, session: Session, participant: Participant) -> BlockSpec | None: ...

    def finish_block(self, session: Session, participant: Participant) -> None: ...


class JourneyBlocks:
    """The default BlockSource: the participant journey (`ida_study.study.journey`)."""

    def current_block(self, session: Session, participant: Participant) -> BlockSpec | None:
        from ida_study.study import journey

        return journey.current_block(session, participant)

    def finish_block(self, session: Session, participant: Participant) -> None:
        from ida_study.study import journey

        journey.finish_block(session, participant)


class Outbox:
    """Messages for one client, sent in order by a task of their own."""

    def __init__(self, ws: WebSocket) -> None:
        self.ws = ws
        self.queue: deque[tuple[bool, dict | str]] = deque()  # (is a frame, message or its JSON)
        self.frames_queued = 0
        self.dropped_frames = 0
        self.closing: tuple[int, str] | None = None
        self._ready = asyncio.Event()

    def send(self, msg: dict) -> None:
        """Queue a message (frames beyond OUTBOX_FRAME_LIMIT for a client that does not read are dropped)."""
        self._queue(msg["type"] == "frame", msg)

    def send_frame_json(self, text: str) -> None:
        """Queue a frame already encoded (the simulator encodes them)."""
        self._queue(True, text)

    def _queue(self, is_frame: bool, msg: dict | str) -> None:
        if self.closing is not None:
            return
        if is_frame:
            if self.frames_queued >= OUTBOX_FRAME_LIMIT:
                self.dropped_frames += 1
                return
            self.frames_queued += 1
        self.queue.append((is_frame, msg))
        self._ready.set()

    def close(self, code: int, reason: str) -> None:
        if self.closing is None:
            self.closing = (code, reason)
            self._ready.set()

    async def run(self) -> None:
        ws = self.ws
        try:
            while True:
                await self._ready.wait()
                self._ready.clear()
                while self.queue:
                    is_frame, msg = self.queue.popleft()
                    if is_frame:
                        self.frames_queued -= 1
                    await ws.send_text(msg if isinstance(msg, str) else json.dumps(msg, separators=(",", ":")))
                if self.closing is not None:
                    if ws.client_state == WebSocketState.CONNECTED:
                        await ws.close(*self.closing)
                    return
        except (WebSocketDisconnect, RuntimeError, OSError):
            return  # the client is gone; the receive side records why


class TickStats:
    """Tick timings of the scheduler (the last ``keep`` ticks) and running totals."""

    def __init__(self, keep: int = 200_000) -> None:
        self.durations: deque[float] = deque(maxlen=keep)  # seconds from tick start to frames queued
        self.lateness: deque[float] = deque(maxlen=keep)  # seconds the tick started after it was due
        self.batch: deque[int] = deque(maxlen=keep)
        self.sim_wall: deque[float] = deque(maxlen=keep)  # seconds the simulator spent on the request
        self.sim_cpu: deque[float] = deque(maxlen=keep)  # CPU seconds it used for it
        self.ticks = 0
        self.late_ticks = 0
        self.late_lane_busy = 0  # late ticks whose lane's previous request was still in flight when due
        self.session_steps = 0
        self.skipped_steps = 0  # steps a session fell more than a period behind by, and skipped

    def reset(self) -> None:
        self.__init__(self.durations.maxlen or 200_000)

    def tick(self, start: float, due_at: float, free_at: float, allowed: float, batch: int,
             sim_wall: float = 0.0, sim_cpu: float = 0.0) -> None:
        """Count a tick that started at ``start``, was due at ``due_at``, and whose lane's previous
        request was answered at ``free_at``. It is late when it started more than ``allowed``
        seconds after it was due, and then *lane busy* when that request was still in flight by
        then (the worker was slow, not the event loop late to wake). ``sim_wall`` / ``sim_cpu``:
        the simulator's wall and CPU time for the tick's request."""
        self.ticks += 1
        self.sim_wall.append(sim_wall)
        self.sim_cpu.append(sim_cpu)
        lateness = start - due_at
        self.lateness.append(lateness)
        self.batch.append(batch)
        if lateness > allowed:
            self.late_ticks += 1
            if free_at > due_at + allowed:
                self.late_lane_busy += 1

    def summary(self) -> dict:
        def ms(values: deque, q: float) -> float | None:  # the q-th percentile in milliseconds
            return 1e3 * float(np.percentile(np.fromiter(values, float), q)) if values else None

        return {
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "late_fraction": self.late_ticks / self.ticks if self.ticks else None,
            "late_lane_busy": self.late_lane_busy,
            "session_steps": self.session_steps,
            "skipped_steps": self.skipped_steps,
            **{f"{name}_ms_p{q}": ms(values, q)
               for name, values in (("tick", self.durations), ("lateness", self.lateness),
                                    ("sim_wall", self.sim_wall), ("sim_cpu", self.sim_cpu))
               for q in (50, 99)},
            "batch_mean": float(np.mean(np.fromiter(self.batch, float))) if self.batch else None,
        }


class _Client:
    """A live connection: its session, outbox and Connection row."""

    def __init__(self, session: GameSession, outbox: Outbox, connection_id: int) -> None:
        self.session = session
        self.outbox = outbox
        self.connection_id = connection_id
        self.detached = False
        self.reason = ""
        self.stalls = 0  # stalls the browser reported on this connection
        self.lost_ms = 0.0  # the time they cost (frozen picture while the lander flew)


class GameHub:
    """All game sessions of the process and the one task that ticks them."""

    def __init__(
        self,
        writer: GameWriter,
        sim: Simulation,
        blocks: BlockSource | None = None,
        *,
        outcome_s: float = 1.5,
        late_after: float = 0.5,
        seed: int | None = None,
    ) -> None:
        self.writer = writer
        self.sim = sim  # where the envs and the controller live (a worker process or a thread)
        self.blocks: BlockSource = blocks or JourneyBlocks()
        self.outcome_s = outcome_s
        self.late_after = late_after
        self.rng = np.random.default_rng(seed)
        self.clients: dict[int, _Client] = {}  # by participant id
        self.stats = TickStats()
        self._task: asyncio.Task | None = None
        self._wake = asyncio.Event()
        self._stopping = False
        # Lanes: the simulator's independent workers (1 for a thread). Each lane's sessions tick on
        # their own grid, offset by period / lanes, with at most one request in flight per lane.
        self.lanes = max(1, int(getattr(sim, "lanes", 1)))
        self._busy: set[int] = set()  # lanes with a request in flight
        self._free_at: dict[int, float] = {}  # per lane: when its last request was answered
        self._ticks: set[asyncio.Task] = set()
        self._deferred: dict[int, list[_Client]] = {}  # per lane: disconnects to finish once its tick is published
        self._closes: dict[int, list[int]] = {}  # per lane: simulator keys of sessions gone, for the next request
        # Several servers on one database (app/nodes.py): this node, which owns the rows it opens.
        self.nodes: NodeRegistry | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="ida-game-ticks")

    async def stop(self) -> None:
        """Stop ticking (a tick in flight is published first); open episodes are stored as aborted
        and connections closed."""
        if self._task is not None:
            self._stopping = True
            self._wake.set()
            try:
                await asyncio.wait_for(asyncio.shield(self._task), 15.0)
            except TimeoutError:
                self._task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._task
            self._task = None
        if self._ticks:  # ticks in flight are published first
            await asyncio.wait(self._ticks, timeout=15.0)
        for client in list(self.clients.values()):
            client.outbox.close(1001, "server shutting down")
            self._detach(client, "server shut down")

    # -- the tick loop ---------------------------------------------------------------------------
    async def _run(self) -> None:
        while not self._stopping:
            wake = time.monotonic() + 0.05
            try:
                now = time.monotonic()
                lanes, wake = self._advance(now)
                # A free lane gets a request when it has sessions due or resetting, or only envs to drop.
                for lane in set(lanes) | (set(self._closes) - self._busy):
                    due, resets = lanes.get(lane, ([], []))
                    closes = self._closes.pop(lane, [])
                    if due or resets or closes:
                        self._busy.add(lane)
                        task = asyncio.get_running_loop().create_task(self._tick(lane, due, resets, closes, now))
                        self._ticks.add(task)
                        task.add_done_callback(self._ticks.discard)
            except Exception:  # never let one bad pass end the game for everyone
                log.exception("game tick scheduling failed")
                wake = time.monotonic() + 0.01
            if self._stopping:
                return
            delay = wake - time.monotonic()
            if delay > 0:
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), delay)
            else:
                await asyncio.sleep(0)  # let sockets and other tasks run between ticks

    async def _tick(self, lane: int, due: list[GameSession], resets: list[GameSession], closes: list[int],
                    now: float) -> None:
        """One lane's tick: one request to its worker, then the frames, rows and episode messages."""
        try:
            t0 = time.perf_counter()
            free_at = self._free_at.get(lane, 0.0)
            req = TickRequest(resets=[s.reset_in() for s in resets], steps=[s.step_in() for s in due],
                              closes=closes)
            reply: TickReply = await self.sim.run(req, self.rng)  # a dead worker answers each session with the error
            self._publish_resets(resets, reply.resets, time.monotonic())
            if due:
                self._publish(due, reply, now, min(s.next_due for s in due), free_at, t0)
        except Exception:  # never let one bad tick end the game for everyone
            log.exception("game tick failed")
        finally:
            self._busy.discard(lane)
            self._free_at[lane] = time.monotonic()
            for client in self._deferred.pop(lane, []):
                self._finish_detach(client)
            self._wake.set()

    def _advance(self, now: float) -> tuple[dict[int, tuple[list[GameSession], list[GameSession]]], float]:
        """Move sessions through countdown / outcome phases; returns, per free lane, the sessions due
        to step and those to reset, and the next wake."""
        lanes: dict[int, tuple[list[GameSession], list[GameSession]]] = {}
        wake = now + 0.05
        for client in list(self.clients.values()):
            s = client.session
            if s.lane in self._busy:
                continue  # its lane's tick is in flight; it is looked at again when that one is done
            if is_paused(s):
                continue  # the participant's tab is hidden (app/game/pause.py)
            if s.phase is Phase.COUNTDOWN and now >= s.phase_until:
                s.begin_playing(now)
            elif s.phase is Phase.OUTCOME and now >= s.phase_until:
                s.start_episode()
            if s.phase is Phase.PLAYING:
                if s.next_due <= now:
                    lanes.setdefault(s.lane, ([], []))[0].append(s)
                else:
                    wake = min(wake, s.next_due)
            elif s.phase is Phase.RESETTING:
                lanes.setdefault(s.lane, ([], []))[1].append(s)
            elif s.phase in (Phase.COUNTDOWN, Phase.OUTCOME):
                wake = min(wake, s.phase_until)
        return lanes, wake

    def _publish_resets(self, sessions: list[GameSession], outs: list, now: float) -> None:
        for s, out in zip(sessions, outs, strict=True):
            if isinstance(out, BaseException):
                log.error("resetting participant %s failed", s.participant_id, exc_info=out)
                self._fail(s, "the game hit an internal error; please reload the page")
            elif s.phase is Phase.RESETTING:  # else it was detached meanwhile
                s.on_reset(out, now)

    def _publish(self, due: list[GameSession], reply: TickReply, now: float, due_at: float, free_at: float,
                 t0: float) -> None:
        """Back on the loop: queue rows (before episodes close), send frames, close ended episodes.

        ``now`` is when the tick started, ``due_at`` when it was due, ``free_at`` when the lane's
        previous request was answered.
        """
        stats = self.stats
        stats.tick(now, due_at, free_at, self.late_after * min(s.period for s in due), len(due),
                   reply.wall_s, reply.cpu_s)
        rows = []
        ended: list[tuple[GameSession, str]] = []
        for s, out in zip(due, reply.steps, strict=True):
            if isinstance(out, BaseException):
                log.error("stepping participant %s failed", s.participant_id, exc_info=out)
                self._fail(s, "the game hit an internal error; please reload the page")
                continue
            res = s.on_step(out)
            rows.append((s.episode, res.row))
            client = self.clients.get(s.participant_id)
            if client is not None and client.session is s:
                client.outbox.send_frame_json(res.frame_json)
            if res.outcome is not None:
                ended.append((s, res.outcome))
            elif s.next_due < now:  # more than a period behind: drop the backlog, don't burst
                behind = math.ceil((now - s.next_due) / s.period)
                s.tick_no += behind
                stats.skipped_steps += behind
        stats.session_steps += len(rows)
        self.writer.add_steps(rows)  # before the episodes close, so their steps are written first
        for s, outcome in ended:
            s.end_episode(outcome, now)
        stats.durations.append(time.perf_counter() - t0)

    # -- connections -----------------------------------------------------------------------------
    async def serve(self, ws: WebSocket, token: str) -> None:
        """Run one participant connection, from accept to close."""
        await ws.accept()
        looked_up = await self._lookup(ws, token)
        if looked_up is None:
            return
        participant_id, spec = looked_up
        if self.nodes is not None and participant_id not in self.clients:
            holder = await self.nodes.take_over(participant_id, self.writer)  # another node's games
            if holder is not None:
                await self._refuse(ws, CLOSE_REPLACED, "replaced",
                                   f"this study's game is open in another tab or window (on server {holder})")
                return
        node_id = self.nodes.id if self.nodes is not None else None
        old = self.clients.get(participant_id)
        if old is not None:  # a second tab or a reconnect before the old socket noticed the drop
            old.outbox.close(CLOSE_REPLACED, "replaced by a newer connection")
            self._detach(old, "replaced by a newer connection")
        connection_id = await self.writer.call(open_connection(participant_id, ws.headers.get("user-agent"),
                                                                     node_id))
        block_id, completed, aborted = await self.writer.call(open_block(participant_id, spec))
        if participant_id in self.clients:  # yet another connection arrived while we waited
            await ws.close(CLOSE_REPLACED, "replaced by a newer connection")
            self.writer.submit(close_connection(connection_id, "replaced by a newer connection"))
            return

        outbox = Outbox(ws)
        client: _Client | None = None

        def finish(end_job: Callable[[Session], None]) -> None:
            assert client is not None
            self._finish_block(client, end_job)

        session = GameSession(participant_id, spec, block_id, completed, self.writer, outbox.send, finish,
                              outcome_s=self.outcome_s)
        session.set_lane(session.key % self.lanes, self.lanes)
        session.node_id = node_id
        client = _Client(session, outbox, connection_id)
        self.clients[participant_id] = client
        sender = asyncio.get_running_loop().create_task(outbox.run())
        outbox.send({
            "type": "hello",
            "block": {
                "kind": spec.kind, "index": spec.block_index, "label": spec.label,
                "n_episodes": spec.n_episodes, "completed": completed,
                "steps_per_second": spec.steps_per_second, "step_limit": spec.step_limit,
                "show_interventions": spec.show_interventions,
            },
            "display": spec.display.model_dump(),
            "aborted": aborted,
        })
        if session.block_complete:  # every episode saved but the block never closed (a crash)
            session.phase = Phase.FINISHING
            self._finish_block(client, None)
        else:
            session.start_episode()
        self._wake.set()
        log.info("participant %s connected: %s block %s (%s), %d/%d episodes done, %d aborted",
                 participant_id, spec.kind, spec.block_index, spec.condition_id, completed, spec.n_episodes,
                 aborted)
        reason = "client closed"
        try:
            reason = await self._receive(ws, client)
        finally:
            self._detach(client, reason)
            try:
                await asyncio.wait_for(sender, 5.0)
            except (TimeoutError, asyncio.CancelledError):
                sender.cancel()

    async def _lookup(self, ws: WebSocket, token: str) -> tuple[int, BlockSpec] | None:
        """The participant id and block for ``token``, or None after closing the socket with why."""
        if len(token) > MAX_TOKEN_CHARS:
            found = None
        else:
            def job(session: Session):
                p = session.scalars(select(Participant).where(Participant.token == token)).first()
                if p is None:
                    return None
                return p.id, p.state, self.blocks.current_block(session, p)

            try:
                found = await self.writer.call(job)
            except Exception:
                await self._refuse(ws, CLOSE_ERROR, "server_error", "could not load this participant's block")
                return None
        if found is None:
            await self._refuse(ws, CLOSE_UNKNOWN_TOKEN, "unknown_token", "unknown participant token")
            return None
        participant_id, state, spec = found
        if spec is None:
            await self._refuse(ws, CLOSE_NO_BLOCK, "no_block",
                               f"no game block is running for this participant (state {state!r})", state=state)
            return None
        if spec.mode != "pilot" and not self.sim.has_controller:
            await self._refuse(ws, CLOSE_ERROR, "no_controller",
                               f"this server has no copilot loaded, so it cannot run {spec.mode!r} blocks")
            return None
        return participant_id, spec

    @staticmethod
    async def _refuse(ws: WebSocket, code: int, error: str, detail: str, **extra) -> None:
        log.info("refused game connection: %s", detail)
        with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):
            await ws.send_text(json.dumps({"type": "error", "error": error, "detail": detail, **extra}))
            await ws.close(code, detail[:120])

    async def _receive(self, ws: WebSocket, client: _Client) -> str:
        """Apply the client's messages until it goes; returns why the connection ended."""
        bad = 0
        rate = RateWindow(MAX_MESSAGES_PER_S)
        session, outbox = client.session, client.outbox
        while True:
            try:
                message = await ws.receive()
            except (WebSocketDisconnect, RuntimeError, OSError) as exc:
                return f"connection lost ({type(exc).__name__})"
            if message["type"] == "websocket.disconnect":
                if outbox.closing is not None:
                    return outbox.closing[1]
                return f"client closed (code {message.get('code')})"
            if not rate.allow():  # a flood from one client must not eat everyone's ticks
                if rate.warn:
                    log.warning("participant %s sends over %d messages/s; dropping the excess",
                                session.participant_id, MAX_MESSAGES_PER_S)
                    outbox.send(rate.error())
                continue
            try:
                msg = parse_client_message(message.get("text"))  # None for a binary frame
            except BadMessage as exc:
                bad += 1
                log.warning("participant %s sent a bad message: %s", session.participant_id, exc)
                outbox.send(exc.reply())
                if bad >= MAX_BAD_MESSAGES:
                    outbox.close(CLOSE_POLICY, "too many malformed messages")
                continue
            if isinstance(msg, InputMessage):
                session.set_input(to_pilot_input(msg))
            elif isinstance(msg, StallMessage):
                self._record_stall(client, msg)
            elif isinstance(msg, VisibilityMessage):
                set_hidden(session, msg.hidden, time.monotonic(), outbox.send)
            else:
                outbox.send({"type": "pong", "t": msg.t, "server_t": time.time() * 1e3})

    def _record_stall(self, client: _Client, msg: StallMessage) -> None:
        """Store a stall the browser saw; the time lost is the gap less the steps it covered."""
        if client.stalls >= MAX_STALLS or msg.to_t <= msg.from_t:
            return
        s = client.session
        lost = max(0.0, msg.gap_ms - (msg.to_t - msg.from_t) * 1e3 * s.period)
        client.stalls += 1
        client.lost_ms += lost
        self.writer.submit(record_stall(s.participant_id, client.connection_id, s.episode, msg.from_t, msg.to_t,
                                        msg.gap_ms, lost, msg.t))

    def _detach(self, client: _Client, reason: str) -> None:
        """Forget a connection: its open episode is stored as aborted, its Connection row closed."""
        if client.detached:
            return
        client.detached = True
        client.reason = reason
        if self.clients.get(client.session.participant_id) is client:
            del self.clients[client.session.participant_id]
        lane = client.session.lane
        if lane in self._busy:  # its lane's tick may hold its step: finish once that tick is published
            self._deferred.setdefault(lane, []).append(client)
        else:
            self._finish_detach(client)

    def _finish_detach(self, client: _Client) -> None:
        if client.session.phase not in (Phase.FINISHING, Phase.DONE):
            client.session.abort_episode()
        # the simulator drops its env with the lane's next request
        self._closes.setdefault(client.session.lane, []).append(client.session.key)
        self._wake.set()
        self.writer.submit(close_connection(client.connection_id, client.reason))
        log.info("participant %s disconnected: %s", client.session.participant_id, client.reason)

    def drop_all(self, reason: str) -> None:
        """Close every connection (each open episode stored as aborted); the clients reconnect."""
        for client in list(self.clients.values()):
            client.outbox.close(CLOSE_ERROR, reason[:120])
            self._detach(client, reason)

    def _fail(self, s: GameSession, detail: str) -> None:
        client = self.clients.get(s.participant_id)
        if client is not None and client.session is s:
            client.outbox.send({"type": "error", "error": "server_error", "detail": detail})
            client.outbox.close(CLOSE_ERROR, "internal error")
            self._detach(client, "internal error")

    def _finish_block(self, client: _Client, end_job: Callable[[Session], None] | None) -> None:
        """Commit the last episode with the block's end and the journey's advance, then tell the client."""
        s = client.session
        participant_id, block_id = s.participant_id, s.block_id
        blocks = self.blocks

        def finish_block(session: Session) -> None:
            if end_job is not None:
                end_job(session)
            session.execute(update(Block).where(Block.id == block_id).values(ended_at=datetime.now(UTC)))
            blocks.finish_block(session, session.get(Participant, participant_id))

        def settled(fut: asyncio.Future) -> None:
            if fut.cancelled() or fut.exception() is not None:
                # The transaction rolled back: the episode stays open in the database and is
                # replayed (as aborted + restarted) when the participant reconnects.
                client.outbox.send({"type": "error", "error": "save_failed",
                                    "detail": "could not save the block's end; please reload the page"})
                client.outbox.close(CLOSE_ERROR, "could not save the block")
                return
            s.phase = Phase.DONE
            client.outbox.send({"type": "block_done", "kind": s.spec.kind, "index": s.spec.block_index,
                                "completed": s.completed})
            client.outbox.close(CLOSE_DONE, "block finished")

        self.writer.call(finish_block).add_done_callback(settled)
