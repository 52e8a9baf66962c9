"""The FastAPI app: the study's participant and admin routes, the game, and the web client.

`create_app(settings)` builds everything from the settings; its lifespan starts the game's writer
thread and the shared tick scheduler, and loads the controller (expert + diffusion copilot).
Routers are included below, one line each.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

import torch
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from ida_study.app.config import Settings
from ida_study.app.db import init_db, make_engine
from ida_study.app.game.hub import BlockSource, GameHub
from ida_study.app.game.writer import GameWriter
from ida_study.app.routes import game
from ida_study.control import Controller
from ida_study.inference import ProcessController, open_controller

log = logging.getLogger("ida_study.app")

# uvicorn options for serving this app: client messages are tiny (a frame over 64 KiB is closed by
# the protocol layer, code 1009), and frames are small and frequent, so per-message compression
# would cost more CPU than the bandwidth it saves (measured: docs/results/load.md).
UVICORN_WS_OPTIONS = {"ws_max_size": 1 << 16, "ws_per_message_deflate": False}


def load_game_controller(settings: Settings) -> Controller | ProcessController | None:
    """The configured controller (``settings.inference``: a worker process or in-process), or None
    when its weights are missing."""
    try:
        return open_controller(settings.weights_dir, inference=settings.inference,
                               torch_threads=settings.torch_threads)
    except FileNotFoundError as exc:
        log.warning("no controller: %s. Only pilot-mode blocks can run.", exc)
        return None


def create_app(
    settings: Settings | None = None,
    *,
    controller: Controller | None = None,
    blocks: BlockSource | None = None,
    study: bool = True,
    outcome_s: float = 1.5,
) -> FastAPI:
    """The app for ``settings`` (defaults from the environment).

    ``controller``: a `Controller` or `ProcessController`, owned by the caller (default: opened from
    ``settings.weights_dir`` at start as ``settings.inference`` says, and closed at shutdown).
    ``blocks``: which block a participant plays (default: the participant journey).
    ``study``: mount the participant/admin routes on the protocol (False: the game alone, for tests
    and benchmarks that make their own participants). ``outcome_s``: outcome display between episodes.
    """
    settings = settings or Settings()
    engine = make_engine(settings.db)
    init_db(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        torch.set_num_threads(settings.torch_threads)  # inference runs in the tick; leave cores to I/O
        writer = GameWriter(engine).start()
        owned = controller is None
        ctrl = load_game_controller(settings) if owned else controller
        hub = GameHub(writer, ctrl, blocks, outcome_s=outcome_s)
        app.state.hub = hub
        hub.start()
        try:
            yield
        finally:
            await hub.stop()
            writer.stop()
            engine.dispose()
            if owned and isinstance(ctrl, ProcessController):
                ctrl.close()

    app = FastAPI(title="IDA Study", lifespan=lifespan)
    app.state.settings = settings
    app.state.engine = engine
    if study:
        from ida_study.study.setup import install_study, open_study

        install_study(app, open_study(settings, engine))
    app.include_router(game.router)
    app.mount("/static", StaticFiles(directory=settings.web_dir), name="static")
    return app
