"""Copilot and IA inference in a worker process: `ProcessController`.

The live game's server process runs the websockets (event loop), the env steps of every tick and
the SQLite writer, and they share one interpreter lock. The batched decision of a tick (10 reverse
diffusion steps of the copilot, then the twin critics on 2·B·G inputs for IA) is the largest single
piece of a tick's work; run in a thread of that process it competes with the sockets, and the server
stays on one core (docs/results/load.md). `ProcessController` has `Controller.decide`'s signature
and runs it in a child process of its own, so inference uses the machine's other core while the
server keeps serving.

- The child builds its controller itself from a picklable factory (default: `load_controller` on the
  shipped weights), so a missing or corrupt weights file fails `start()` with the child's error.
- Decisions are bit-identical to an in-process `Controller` given the same ``rng``: the torch seed is
  drawn here, in the caller's process, and sent with the batch.
- Errors inside ``decide`` (e.g. an unknown mode) are re-raised here with their type and message.
  If the child dies or does not answer within ``timeout_s``, `decide` raises `InferenceError` and
  the next call starts a fresh child (the hub fails only the sessions of that tick).
- Calls are serialised by a lock: one request in flight at a time.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import pickle
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from ida_study.control import Controller, Decision, load_controller, torch_seed

log = logging.getLogger("ida_study.inference")

INFERENCE_MODES = ("process", "thread")


class InferenceError(RuntimeError):
    """The inference worker died, failed to start, or did not answer in time."""


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError carrying its type and message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _worker_main(conn: Connection, factory: Callable[..., Controller], args: tuple, torch_threads: int) -> None:
    """The child: build the controller, then answer decide requests until told to stop or orphaned."""
    import torch

    torch.set_num_threads(torch_threads)
    try:
        controller = factory(*args)
    except BaseException as exc:  # noqa: BLE001 - every start failure goes back to the parent
        conn.send(("error", _portable(exc)))
        return
    conn.send(("ready", None))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if request is None:
            return
        call_args, call_kwargs = request
        try:
            d = controller.decide(*call_args, **call_kwargs)
            reply = ("ok", (d.executed, d.copilot, d.intervened, d.advantage))
        except Exception as exc:  # noqa: BLE001 - the caller re-raises it
            reply = ("error", _portable(exc))
        conn.send(reply)


class ProcessController:
    """`Controller.decide` served by a child process (see the module docstring)."""

    def __init__(
        self,
        factory: Callable[..., Controller] = load_controller,
        args: tuple = (),
        *,
        torch_threads: int = 1,
        timeout_s: float = 10.0,
        start_timeout_s: float = 180.0,
    ) -> None:
        if timeout_s <= 0 or start_timeout_s <= 0:
            raise ValueError("timeouts must be positive")
        self.factory = factory
        self.args = args
        self.torch_threads = torch_threads
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.restarts = 0  # children started after the first (after a crash or a timeout)
        self._ctx = mp.get_context("spawn")  # never fork a process that runs threads and torch
        self._proc: Any = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> ProcessController:
        """Start the child and wait until its controller is loaded; re-raises the child's load error."""
        with self._lock:
            if self._closed:
                raise InferenceError("this ProcessController was closed")
            if self._proc is None:
                self._spawn()
        return self

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child, self.factory, self.args, self.torch_threads),
                                 name="ida-inference", daemon=True)
        t0 = time.monotonic()
        proc.start()
        child.close()  # the child holds its end; ours closing lets recv() see the child's death
        try:
            if not parent.poll(self.start_timeout_s):
                raise InferenceError(f"the inference worker did not start within {self.start_timeout_s:g} s")
            status, payload = parent.recv()
        except (EOFError, OSError) as exc:
            proc.join(5)
            self._kill(proc, parent)
            raise InferenceError(f"the inference worker exited while starting (exit code {proc.exitcode})") from exc
        except BaseException:
            self._kill(proc, parent)
            raise
        if status != "ready":
            self._kill(proc, parent)
            raise payload
        self._proc, self._conn = proc, parent
        log.info("inference worker %d ready in %.1f s", proc.pid, time.monotonic() - t0)

    @staticmethod
    def _kill(proc: Any, conn: Connection) -> None:
        conn.close()
        if proc.is_alive():
            proc.kill()
        proc.join(5)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        with self._lock:
            self._closed = True
            proc, conn = self._proc, self._conn
            self._proc = self._conn = None
            if proc is None or conn is None:
                return
            try:
                conn.send(None)
                proc.join(5)
            except (OSError, ValueError):
                pass
            self._kill(proc, conn)

    def __enter__(self) -> ProcessController:
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- decisions -------------------------------------------------------------------------------
    def decide(
        self,
        obs: np.ndarray,
        pilot_actions: np.ndarray,
        modes: Sequence[str],
        gammas: Sequence[float] | np.ndarray,
        goals: Sequence[np.ndarray] | None = None,
        rng: np.random.Generator | None = None,
        *,
        seed: int | None = None,
    ) -> Decision:
        """As `Controller.decide`, computed in the child."""
        if seed is None and rng is not None:
            seed = torch_seed(rng)
        request = ((np.asarray(obs), np.asarray(pilot_actions), list(modes), np.asarray(gammas),
                    None if goals is None else list(goals)), {"seed": seed})
        with self._lock:
            if self._closed:
                raise InferenceError("this ProcessController was closed")
            if self._proc is None:
                self.restarts += 1
                log.warning("starting a new inference worker (restart %d)", self.restarts)
                self._spawn()
            conn, proc = self._conn, self._proc
            assert conn is not None
            try:
                conn.send(request)
                if not conn.poll(self.timeout_s):
                    raise InferenceError(f"the inference worker did not answer within {self.timeout_s:g} s")
                status, payload = conn.recv()
            except (EOFError, OSError, InferenceError) as exc:
                self._proc = self._conn = None
                self._kill(proc, conn)
                if isinstance(exc, InferenceError):
                    raise
                raise InferenceError(f"the inference worker died (exit code {proc.exitcode}); "
                                     "the next decision starts a new one") from exc
        if status != "ok":
            raise payload
        return Decision(*payload)


def open_controller(
    weights_dir: str | Path | None = None,
    *,
    inference: str = "process",
    torch_threads: int = 1,
    q_reduce: str = "min",
) -> Controller | ProcessController:
    """The game's controller on ``weights_dir`` (default: the shipped weights).

    ``inference="process"``: a started `ProcessController`; ``"thread"``: an in-process `Controller`.
    Missing weights raise FileNotFoundError either way.
    """
    if inference not in INFERENCE_MODES:
        raise ValueError(f"inference must be one of {INFERENCE_MODES}, got {inference!r}")
    wd = None if weights_dir is None else str(weights_dir)
    if inference == "thread":
        return load_controller(wd, q_reduce)
    return ProcessController(load_controller, (wd, q_reduce), torch_threads=torch_threads).start()
