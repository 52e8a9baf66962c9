"""The participant's journey as a persisted state machine.

consent → instructions → input_check → practice → (block → questionnaire) × n →
final_questionnaire → completed; or declined (consent refused), excluded (by the researcher).
Besides the state, a participant has a status: active, completed, declined, excluded, or
abandoned (idle past the stale timeout: released for assignment; back to active, with a
transition, if they return).

The state lives on the Participant row (``state``, ``block_index``); every change appends a
Transition with a timestamp, so a reload or reconnect resumes exactly where the participant was
and the export shows the whole path. States with nothing to do are skipped (no practice
episodes, no block or final questionnaire). Functions here change the session but never commit:
the caller's transaction does, so the state change and the data that caused it land together.
"""

from __future__ import annotations

import random
import secrets
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import markdown as md
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from ida_study.app.models import Answer, Block, Episode, Participant, Transition
from ida_study.study.blockspec import BlockSpec
from ida_study.study.protocol import (
    LikertItem,
    Protocol,
    Questionnaire,
    RankingItem,
    TextItem,
    protocol_from_snapshot,
)

CONSENT = "consent"
INSTRUCTIONS = "instructions"
INPUT_CHECK = "input_check"
PRACTICE = "practice"
BLOCK = "block"
QUESTIONNAIRE = "questionnaire"
FINAL = "final_questionnaire"
COMPLETED = "completed"
DECLINED = "declined"
EXCLUDED = "excluded"
STATES = (CONSENT, INSTRUCTIONS, INPUT_CHECK, PRACTICE, BLOCK, QUESTIONNAIRE, FINAL, COMPLETED, DECLINED, EXCLUDED)
TERMINAL = (COMPLETED, DECLINED, EXCLUDED)
INPUT_CHECKS = ("left", "right", "main")


class JourneyError(Exception):
    """A request the journey cannot honour; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, message: str, detail: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.detail = detail or {}


def protocol_of(participant: Participant) -> Protocol:
    """The protocol version the participant enrolled under (never the file as it is now)."""
    return protocol_from_snapshot(participant.protocol_version.snapshot)


def derive_seed(participant_seed: int, *parts: int) -> int:
    """A reproducible 31-bit seed from the participant's seed and e.g. (block kind, block index)."""
    state = np.random.SeedSequence([participant_seed, *parts]).generate_state(1)[0]
    return int(state) & 0x7FFFFFFF


def _transition(session: Session, p: Participant, to_state: str, detail: dict | None = None) -> None:
    session.add(
        Transition(
            participant_id=p.id,
            from_state=p.state,
            to_state=to_state,
            block_index=p.block_index if to_state in (BLOCK, QUESTIONNAIRE) else None,
            detail=detail,
            at=datetime.now(UTC),
        )
    )
    p.state = to_state


def enter(session: Session, p: Participant) -> None:
    """Record the participant's arrival in the consent state (call once, after inserting them)."""
    session.flush()  # the participant needs its id for the transition row
    session.add(Transition(participant_id=p.id, from_state=None, to_state=CONSENT, at=datetime.now(UTC)))
    p.state = CONSENT


def _go_to_block(session: Session, p: Participant, index: int, detail: dict | None = None) -> None:
    protocol = protocol_of(p)
    if index >= len(p.condition_order):
        _after_blocks(session, p, protocol)
        return
    p.block_index = index
    _transition(session, p, BLOCK, {"condition_id": p.condition_order[index], **(detail or {})})


def _after_blocks(session: Session, p: Participant, protocol: Protocol) -> None:
    if protocol.questionnaires.final is not None:
        _transition(session, p, FINAL)
    else:
        _complete(session, p, protocol)


def _complete(session: Session, p: Participant, protocol: Protocol) -> None:
    p.completion_code = protocol.completion.code or secrets.token_hex(4).upper()
    p.status = "completed"
    p.completed_at = datetime.now(UTC)
    _transition(session, p, COMPLETED)


def _require(p: Participant, *states: str) -> None:
    if p.state not in states:
        raise JourneyError(
            409,
            f"this step is not available now: the participant is at '{p.state}', not {' or '.join(states)}",
            {"state": p.state},
        )


def consent(session: Session, p: Participant, agree: bool) -> None:
    """Consent given (→ instructions) or refused (→ declined; personal data dropped)."""
    _require(p, CONSENT)
    if agree:
        _transition(session, p, INSTRUCTIONS, {"consent": True})
        return
    # A refusal keeps only the fact of it: no recruiting-site id, no browser details.
    p.external_id = None
    p.user_agent = None
    p.status = "declined"
    _transition(session, p, DECLINED, {"consent": False})


def advance(session: Session, p: Participant, from_state: str, detail: dict[str, Any] | None = None) -> None:
    """Move on from a page the participant finishes by pressing Continue.

    ``from_state`` must be the current state, so a double click or a stale tab never skips a step.
    Game states advance only through `finish_block`; questionnaires through `submit_answers`.
    """
    if from_state != p.state:
        raise JourneyError(409, f"the page is out of date: the participant is at '{p.state}', not '{from_state}'", {"state": p.state})
    if p.state == INSTRUCTIONS:
        _transition(session, p, INPUT_CHECK)
    elif p.state == INPUT_CHECK:
        detail = dict(detail or {})
        passed = detail.get("passed") or []
        if not isinstance(passed, list):
            raise JourneyError(422, "input check: 'passed' must be a list such as [\"left\", \"right\", \"main\"]")
        missing = [c for c in INPUT_CHECKS if c not in passed]
        if missing:
            raise JourneyError(422, f"the input check is not finished: still to try {', '.join(missing)}", {"missing": missing})
        if detail.get("device") not in ("keyboard", "gamepad"):
            raise JourneyError(422, "input check: 'device' must be 'keyboard' or 'gamepad'")
        clean: dict[str, Any] = {"device": detail["device"], "passed": list(INPUT_CHECKS)}
        if isinstance(detail.get("gamepad_id"), str):
            clean["gamepad_id"] = detail["gamepad_id"][:200]
        protocol = protocol_of(p)
        latency = detail.get("latency_ms")
        if latency is not None:
            if isinstance(latency, bool) or not isinstance(latency, int | float) or not 0 <= latency < 1e6:
                raise JourneyError(422, f"input check: 'latency_ms' must be a number of milliseconds, got {latency!r}")
            clean["latency_ms"] = round(float(latency), 1)
        limit = protocol.input.max_latency_ms
        if limit is not None:
            if latency is None:
                raise JourneyError(422, "input check: the connection delay has not been measured yet")
            if latency > limit:
                raise JourneyError(
                    422,
                    f"Your connection to the study server is too slow for this study (delay {latency:.0f} ms; "
                    f"at most {limit:.0f} ms). Closing other tabs or using a wired connection may help; then try again.",
                    {"latency_ms": latency, "max_latency_ms": limit},
                )
        if protocol.practice.episodes > 0:
            p.block_index = 0
            _transition(session, p, PRACTICE, {"input_check": clean})
        else:
            _go_to_block(session, p, 0, {"input_check": clean})
    elif p.state in (PRACTICE, BLOCK):
        raise JourneyError(409, "a block ends when its last episode has been played, not on request", {"state": p.state})
    elif p.state in (QUESTIONNAIRE, FINAL):
        raise JourneyError(409, "a questionnaire ends when its answers are submitted", {"state": p.state})
    elif p.state == CONSENT:
        raise JourneyError(409, "consent is given or refused through the consent endpoint", {"state": p.state})
    else:
        raise JourneyError(409, f"the study has ended for this participant ({p.state})", {"state": p.state})


def current_block(session: Session, participant: Participant) -> BlockSpec | None:
    """What the game must run now: the practice or the current test block; None in other states.

    The seed derives from the participant's seed and the block, so a reconnect replays the same
    episode seeds.
    """
    p = participant
    # An abandoned participant who reconnects plays on (the page marks them active again).
    if p.status not in ("active", "abandoned") or p.state not in (PRACTICE, BLOCK):
        return None
    protocol = protocol_of(p)
    common = dict(
        participant_id=p.id,
        steps_per_second=protocol.steps_per_second,
        step_limit=protocol.step_limit,
        show_interventions=protocol.show_interventions,
        countdown_s=protocol.countdown_s,
        display=protocol.display,
    )
    if p.state == PRACTICE:
        return BlockSpec(
            kind="practice",
            block_index=0,
            condition_id="practice",
            label=protocol.practice.label,
            mode="pilot",
            n_episodes=protocol.practice.episodes,
            seed=derive_seed(p.seed, 0, 0),
            **common,
        )
    cond = protocol.condition(p.condition_order[p.block_index])
    return BlockSpec(
        kind="test",
        block_index=p.block_index,
        condition_id=cond.id,
        label=cond.label,
        mode=cond.mode,
        gamma=cond.gamma,
        goals=cond.goals(),
        goal_space=cond.goal_space_text(),
        n_episodes=protocol.episodes_per_block,
        seed=derive_seed(p.seed, 1, p.block_index),
        **common,
    )


def _block_row(session: Session, p: Participant, kind: str, index: int) -> Block | None:
    stmt = (
        select(Block)
        .where(Block.participant_id == p.id, Block.kind == kind, Block.index == index)
        .order_by(Block.id.desc())
        .limit(1)
    )
    return session.scalars(stmt).first()


def episodes_done(session: Session, p: Participant, kind: str, index: int) -> tuple[int, list[str]]:
    """Completed episodes of a block (aborted ones do not count) and their outcomes, in order."""
    stmt = (
        select(Episode.outcome)
        .join(Block, Episode.block_id == Block.id)
        .where(
            Block.participant_id == p.id,
            Block.kind == kind,
            Block.index == index,
            Episode.outcome.is_not(None),
            Episode.outcome != "aborted",
        )
        .order_by(Episode.id)
    )
    outcomes = list(session.scalars(stmt))
    return len(outcomes), outcomes


def finish_block(session: Session, participant: Participant) -> None:
    """The game saved the block's last episode: move on (practice → block 0, block k → its
    questionnaire, or the next block, or the end) and record the transition."""
    p = participant
    _require(p, PRACTICE, BLOCK)
    protocol = protocol_of(p)
    kind = "practice" if p.state == PRACTICE else "test"
    row = _block_row(session, p, kind, p.block_index if kind == "test" else 0)
    if row is not None and row.ended_at is None:
        row.ended_at = datetime.now(UTC)
    if p.state == PRACTICE:
        _go_to_block(session, p, 0)
    elif protocol.questionnaires.block is not None:
        _transition(session, p, QUESTIONNAIRE)
    else:
        _go_to_block(session, p, p.block_index + 1)


def mark_abandoned(session: Session, p: Participant, idle_s: float) -> None:
    """An active participant went quiet past the stale timeout: status abandoned (state kept)."""
    if p.status != "active":
        return
    p.status = "abandoned"
    session.add(Transition(participant_id=p.id, from_state=p.state, to_state=p.state,
                           block_index=p.block_index if p.state in (BLOCK, QUESTIONNAIRE) else None,
                           detail={"status": "abandoned", "idle_s": round(idle_s)}, at=datetime.now(UTC)))


def resume(session: Session, p: Participant) -> bool:
    """An abandoned participant came back: active again, where they left off. True if resumed."""
    if p.status != "abandoned":
        return False
    p.status = "active"
    session.add(Transition(participant_id=p.id, from_state=p.state, to_state=p.state,
                           block_index=p.block_index if p.state in (BLOCK, QUESTIONNAIRE) else None,
                           detail={"status": "active", "resumed": True}, at=datetime.now(UTC)))
    return True


def exclude(session: Session, p: Participant, reason: str) -> None:
    """The researcher excludes a participant (at any point, also after completion), with a reason."""
    reason = (reason or "").strip()
    if not reason:
        raise JourneyError(422, "give a reason for the exclusion")
    if p.status == "excluded":
        raise JourneyError(409, "this participant is already excluded")
    if p.status == "declined":
        raise JourneyError(409, "this participant declined consent; there is nothing to exclude")
    p.status = "excluded"
    p.excluded_reason = reason
    _transition(session, p, EXCLUDED, {"reason": reason})


# -- questionnaires ------------------------------------------------------------------------------


def _shown_order(q: Questionnaire, p: Participant, which: str, block_index: int | None) -> list[int]:
    order = list(range(len(q.items)))
    if q.shuffle:
        salt = 0 if which == "final" else 1 + (block_index or 0)
        random.Random(derive_seed(p.seed, 2, salt)).shuffle(order)
    return order


def _ranking_options(protocol: Protocol, p: Participant, shuffle: bool) -> list[str]:
    labels = [c.label for c in protocol.conditions]
    if shuffle:
        random.Random(derive_seed(p.seed, 3, 0)).shuffle(labels)
    return labels


def _item_view(item: LikertItem | TextItem | RankingItem, position: int, options: list[str]) -> dict:
    view: dict[str, Any] = {"id": item.id, "kind": item.kind, "text": item.text, "required": item.required, "position": position}
    if isinstance(item, LikertItem):
        view.update(scale_min=item.scale_min, scale_max=item.scale_max, anchors={str(k): v for k, v in item.anchor_labels().items()}, widget=item.widget)
    elif isinstance(item, TextItem):
        view.update(max_length=item.max_length)
    else:
        view.update(options=options)
    return view


def _active_questionnaire(p: Participant, protocol: Protocol) -> tuple[str, Questionnaire, int | None] | None:
    if p.state == QUESTIONNAIRE and protocol.questionnaires.block is not None:
        return "block", protocol.questionnaires.block, p.block_index
    if p.state == FINAL and protocol.questionnaires.final is not None:
        return "final", protocol.questionnaires.final, None
    return None


def questionnaire_view(p: Participant, protocol: Protocol) -> dict | None:
    """The questionnaire to show now, items in the order shown (with positions), or None."""
    active = _active_questionnaire(p, protocol)
    if active is None:
        return None
    which, q, block_index = active
    options = _ranking_options(protocol, p, q.shuffle)
    items = [_item_view(q.items[i], pos, options) for pos, i in enumerate(_shown_order(q, p, which, block_index))]
    view: dict[str, Any] = {"which": which, "title": q.title, "intro_html": md.markdown(q.intro), "items": items, "block_index": block_index}
    if which == "block":
        view["label"] = protocol.condition(p.condition_order[block_index]).label
    return view


class AnswerIn(BaseModel):
    """One submitted answer: ``value`` (Likert), ``text`` (free text) or ``ranking`` (labels, best first)."""

    # strict: a Likert value is a JSON number, never "5", true or "NaN"
    model_config = ConfigDict(extra="forbid", strict=True)
    item_id: str = Field(max_length=100)
    value: float | None = Field(default=None, allow_inf_nan=False)
    text: str | None = None
    ranking: list[str] | None = Field(default=None, max_length=100)


class AnswersIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    questionnaire: str = Field(pattern=r"^(block|final)$")
    block_index: int | None = None
    answers: list[AnswerIn]


def submit_answers(session: Session, p: Participant, payload: AnswersIn) -> None:
    """Validate and store a questionnaire's answers, then move on.

    Every required item must be answered; otherwise nothing is stored and the error names the
    missing items. Positions are the server's own record of the order it showed.
    """
    protocol = protocol_of(p)
    active = _active_questionnaire(p, protocol)
    if active is None:
        raise JourneyError(409, f"no questionnaire is open: the participant is at '{p.state}'", {"state": p.state})
    which, q, block_index = active
    if payload.questionnaire != which or (which == "block" and payload.block_index != block_index):
        raise JourneyError(
            409,
            f"the page is out of date: the open questionnaire is '{which}'"
            + (f" for block {block_index}" if which == "block" else ""),
            {"state": p.state},
        )
    by_id = {item.id: item for item in q.items}
    given: dict[str, AnswerIn] = {}
    problems: list[str] = []
    for a in payload.answers:
        if a.item_id not in by_id:
            problems.append(f"{a.item_id}: not an item of this questionnaire")
        elif a.item_id in given:
            problems.append(f"{a.item_id}: answered twice")
        else:
            given[a.item_id] = a
    options = _ranking_options(protocol, p, q.shuffle)
    labels = sorted(options)
    for item_id, a in given.items():
        item = by_id[item_id]
        if isinstance(item, LikertItem):
            if a.value is None:
                continue
            if a.value != int(a.value) or not item.scale_min <= a.value <= item.scale_max:
                problems.append(f"{item_id}: value must be a whole number from {item.scale_min} to {item.scale_max}, got {a.value:g}")
        elif isinstance(item, TextItem):
            if a.text is not None and len(a.text) > item.max_length:
                problems.append(f"{item_id}: text is longer than {item.max_length} characters")
        elif a.ranking is not None and sorted(a.ranking) != labels:
            problems.append(f"{item_id}: ranking must list each of {', '.join(labels)} exactly once")
    missing = [
        item.id
        for item in q.items
        if item.required and not _answered(item, given.get(item.id))
    ]
    if problems or missing:
        msg = "; ".join(problems)
        if missing:
            msg = (msg + "; " if msg else "") + "please answer: " + ", ".join(missing)
        raise JourneyError(422, msg, {"missing": missing, "problems": problems})

    now = datetime.now(UTC)
    order = _shown_order(q, p, which, block_index)
    position = {q.items[i].id: pos for pos, i in enumerate(order)}
    block_condition = p.condition_order[block_index] if which == "block" else None
    label_to_id = {c.label: c.id for c in protocol.conditions}
    for item in q.items:
        a = given.get(item.id)
        if not _answered(item, a):
            continue
        common = dict(
            participant_id=p.id, questionnaire=which, block_index=block_index, item_id=item.id,
            kind=item.kind, wording=item.text, answered_at=now,
        )
        if isinstance(item, LikertItem):
            anchors = {str(k): v for k, v in item.anchor_labels().items()}
            session.add(Answer(**common, condition_id=block_condition, scale_min=item.scale_min, scale_max=item.scale_max,
                               anchors=anchors, value=float(a.value), position=position[item.id]))
        elif isinstance(item, TextItem):
            session.add(Answer(**common, condition_id=block_condition, text=a.text.strip(), position=position[item.id]))
        else:
            # One row per ranked condition: value = rank (1 = best); position = where its label was shown.
            for rank, label in enumerate(a.ranking, start=1):
                cid = label_to_id[label]
                session.add(Answer(**common, condition_id=cid, text=cid, value=float(rank), scale_min=1,
                                   scale_max=len(labels), anchors={"options_shown": options},
                                   position=options.index(label)))
    if which == "block":
        _go_to_block(session, p, block_index + 1)
    else:
        _complete(session, p, protocol)


def _answered(item: LikertItem | TextItem | RankingItem, a: AnswerIn | None) -> bool:
    if a is None:
        return False
    if isinstance(item, LikertItem):
        return a.value is not None
    if isinstance(item, TextItem):
        return a.text is not None and a.text.strip() != ""
    return a.ranking is not None


# -- what the page shows -------------------------------------------------------------------------


def completion_view(p: Participant, protocol: Protocol) -> dict:
    """The completion code and redirect, for a completed participant only."""
    url = protocol.completion.redirect_url
    return {
        "code": p.completion_code,
        "redirect_url": url.replace("{code}", p.completion_code or "") if url else None,
        "message_html": md.markdown(protocol.completion.message),
    }


def state_view(session: Session, p: Participant) -> dict:
    """Everything the participant's page needs to render the current state (never the modes)."""
    protocol = protocol_of(p)
    n_blocks = len(p.condition_order)
    view: dict[str, Any] = {
        "state": p.state,
        "status": p.status,
        "title": protocol.title,
        "block_index": p.block_index if p.state in (BLOCK, QUESTIONNAIRE) else None,
        "n_blocks": n_blocks,
        "labels": [protocol.condition(c).label for c in p.condition_order],
    }
    if p.state == CONSENT:
        view["consent_html"] = md.markdown(protocol.texts.consent)
    elif p.state == INSTRUCTIONS:
        view["instructions_html"] = md.markdown(protocol.texts.instructions)
    elif p.state == INPUT_CHECK:
        view["input"] = protocol.input.model_dump()
        view["checks"] = list(INPUT_CHECKS)
    elif p.state in (PRACTICE, BLOCK):
        spec = current_block(session, p)
        assert spec is not None
        done, outcomes = episodes_done(session, p, spec.kind, spec.block_index)
        view["block"] = {
            "kind": spec.kind,
            "index": spec.block_index,
            "label": spec.label,
            "n_episodes": spec.n_episodes,
            "episodes_done": done,
            "outcomes": outcomes,
            "steps_per_second": spec.steps_per_second,
            "step_limit": spec.step_limit,
            "countdown_s": spec.countdown_s,
            "show_interventions": spec.show_interventions,
        }
        view["input"] = protocol.input.model_dump()
    elif p.state in (QUESTIONNAIRE, FINAL):
        view["questionnaire"] = questionnaire_view(p, protocol)
    elif p.state == COMPLETED:
        view["completion"] = completion_view(p, protocol)
    elif p.state == DECLINED:
        view["message_html"] = md.markdown(protocol.texts.declined)
    elif p.state == EXCLUDED:
        view["message_html"] = md.markdown(protocol.texts.excluded)
    return view


def progress_steps(protocol: Protocol, condition_order: Sequence[str]) -> list[str]:
    """Names of the journey's steps in order, for progress displays (admin and page)."""
    steps = [CONSENT, INSTRUCTIONS, INPUT_CHECK]
    if protocol.practice.episodes > 0:
        steps.append(PRACTICE)
    for i in range(len(condition_order)):
        steps.append(f"{BLOCK} {i + 1}")
        if protocol.questionnaires.block is not None:
            steps.append(f"{QUESTIONNAIRE} {i + 1}")
    if protocol.questionnaires.final is not None:
        steps.append(FINAL)
    steps.append(COMPLETED)
    return steps
