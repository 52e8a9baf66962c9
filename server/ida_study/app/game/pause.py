"""The hidden-tab pause: while the participant's tab is hidden, their episode does not run.

The page sends ``{"type": "visibility", "hidden": true|false}`` on the game websocket whenever its
tab is hidden or shown (and at connect, if hidden). Hidden: the hub stops advancing the session
(no steps, no countdown, no next episode) and tells the page ``{"type": "paused"}``. Shown again:
``{"type": "resumed", "countdown_s": c}``, and an episode that was running (or counting down) gets
a fresh countdown of ``c = max(the protocol's countdown_s, RESUME_COUNTDOWN_S)`` seconds before
its next step. The seconds the tab was hidden are stored by the study page's own signals
(`quality_events`, per episode `episodes.hidden_s`); ``GameSession.paused_s`` counts them for the
live view.
"""

from __future__ import annotations

from collections.abc import Callable

from ida_study.app.game.session import GameSession, Phase

RESUME_COUNTDOWN_S = 3.0


def is_paused(session: GameSession) -> bool:
    return getattr(session, "paused_at", None) is not None


def set_hidden(session: GameSession, hidden: bool, now: float, send: Callable[[dict], None]) -> None:
    """Pause (``hidden``) or resume the session at monotonic time ``now``; tell the page."""
    if hidden:
        if is_paused(session) or session.phase in (Phase.FINISHING, Phase.DONE):
            return
        session.paused_at = now
        send({"type": "paused", "phase": session.phase.value})
        return
    if not is_paused(session):
        return
    session.paused_s = getattr(session, "paused_s", 0.0) + (now - session.paused_at)
    session.paused_at = None
    countdown = max(float(session.spec.countdown_s), RESUME_COUNTDOWN_S)
    if session.phase in (Phase.PLAYING, Phase.COUNTDOWN):
        session.phase = Phase.COUNTDOWN
        session.phase_until = now + countdown
    elif session.phase is Phase.OUTCOME:
        session.phase_until = max(session.phase_until, now)
        countdown = 0.0
    else:
        countdown = 0.0
    send({"type": "resumed", "countdown_s": countdown})
