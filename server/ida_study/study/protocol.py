"""Study protocol files: the YAML a researcher writes (and pre-registers), as pydantic models.

`load_protocol(path)` reads and validates a file; every error names the file, the field path and
the problem. The content hash (sha256 of the file's bytes) identifies a protocol version: the same
bytes always give the same version, any edit gives a new one. See docs/protocols.md for the format.
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    field_validator,
    model_validator,
)

from ida_study.envs import PAD_POSITIONS

Mode = Literal["pilot", "copilot", "ida", "mlp_copilot", "mlp_ia", "penalty"]  # ida_study.control.MODES
SLUG = r"^[A-Za-z0-9_.-]+$"


class ProtocolError(ValueError):
    """A protocol file that cannot be used; ``problems`` lists (field path, message) pairs."""

    def __init__(self, source: str, problems: list[tuple[str, str]]) -> None:
        self.source = source
        self.problems = problems
        lines = [f"{source}: {loc}: {msg}" if loc else f"{source}: {msg}" for loc, msg in problems]
        super().__init__("\n".join(lines))


class _Strict(BaseModel):
    # Unknown keys are errors: a typo ("episodes_per_blok") must not silently fall back to a default.
    model_config = ConfigDict(extra="forbid", frozen=True)


class FauxGoals(_Strict):
    """``M`` candidate goals drawn uniformly over [-0.8, 0.8] (the rebuttal's "faux goals")."""

    faux: int = Field(ge=1, le=100_000)
    seed: int = 0


class Condition(_Strict):
    id: str = Field(pattern=SLUG, max_length=100)
    label: str = Field(min_length=1, max_length=100)  # neutral label shown to participants
    mode: Mode
    gamma: float = Field(default=0.2, ge=0.0, le=1.0)  # forward-diffusion ratio of the copilot
    # IA's goal space: the 9 pads, or {faux: M, seed: S}
    goal_space: Annotated[
        Annotated[Literal["pads"], Tag("pads")] | Annotated[FauxGoals, Tag("faux")],
        Discriminator(
            lambda v: "pads" if isinstance(v, str) else "faux",
            custom_error_type="goal_space",
            custom_error_message="goal_space must be 'pads' or {faux: M, seed: S}",
        ),
    ] = "pads"

    def goals(self) -> np.ndarray:
        """The goal x positions IA compares over for this condition."""
        if self.goal_space == "pads":
            return PAD_POSITIONS.copy()
        rng = np.random.default_rng(self.goal_space.seed)
        return rng.uniform(-0.8, 0.8, size=self.goal_space.faux).astype(np.float32)

    def goal_space_text(self) -> str:
        """Short description of the goal space, stored with every episode."""
        if self.goal_space == "pads":
            return "pads"
        return f"faux:{self.goal_space.faux}:seed{self.goal_space.seed}"


class Practice(_Strict):
    """Practice episodes, always pilot-only, before the test blocks."""

    episodes: int = Field(default=3, ge=0, le=100)
    label: str = "Practice"


class GamepadMapping(_Strict):
    """Gamepad axes and buttons, as indices of the browser's Gamepad API (standard mapping)."""

    side_axis: int = Field(default=0, ge=0, le=15)  # left stick horizontal
    invert_side: bool = False
    main_axis: int | None = Field(default=1, ge=0, le=15)  # left stick vertical; None: trigger only
    invert_main: bool = True  # the Gamepad API reports stick-up as negative
    main_button: int | None = Field(default=7, ge=0, le=31)  # right trigger; None: axis only
    dead_zone: float = Field(default=0.15, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _some_main_input(self) -> GamepadMapping:
        if self.main_axis is None and self.main_button is None:
            raise ValueError("set main_axis or main_button: the main engine needs an input")
        return self


class InputConfig(_Strict):
    devices: list[Literal["keyboard", "gamepad"]] = Field(default=["keyboard", "gamepad"], min_length=1)
    gamepad: GamepadMapping = GamepadMapping()
    # The input check measures the median round trip to the server; above this the participant
    # cannot go on (a laggy connection would confound the conditions). None: measured, not enforced.
    max_latency_ms: float | None = Field(default=None, gt=0, le=10_000)


class LikertItem(_Strict):
    kind: Literal["likert"] = "likert"
    id: str = Field(pattern=SLUG, max_length=100)
    text: str = Field(min_length=1)
    scale_min: int = 1
    scale_max: int = 7
    # Anchor labels by scale value; by default the two ends (and the middle of an odd scale).
    anchors: dict[int, str] | None = None
    required: bool = True
    widget: Literal["radio", "slider"] = "radio"

    @model_validator(mode="after")
    def _scale(self) -> LikertItem:
        if self.scale_max - self.scale_min < 1:
            raise ValueError(f"scale_max ({self.scale_max}) must be above scale_min ({self.scale_min})")
        for value in self.anchors or {}:
            if not self.scale_min <= value <= self.scale_max:
                raise ValueError(
                    f"anchor {value} is outside the scale {self.scale_min}..{self.scale_max}"
                )
        return self

    def anchor_labels(self) -> dict[int, str]:
        """Anchors to show and store: the file's, or the default disagree/agree ends."""
        if self.anchors is not None:
            return dict(sorted(self.anchors.items()))
        out = {self.scale_min: "Strongly disagree", self.scale_max: "Strongly agree"}
        if (self.scale_max - self.scale_min) % 2 == 0:
            out[(self.scale_min + self.scale_max) // 2] = "Neither agree nor disagree"
        return dict(sorted(out.items()))


class TextItem(_Strict):
    kind: Literal["text"] = "text"
    id: str = Field(pattern=SLUG, max_length=100)
    text: str = Field(min_length=1)
    required: bool = False
    max_length: int = Field(default=2000, ge=1, le=20_000)


class RankingItem(_Strict):
    """A forced ranking of the blinded test conditions (by label); rank 1 is the best."""

    kind: Literal["ranking"] = "ranking"
    id: str = Field(pattern=SLUG, max_length=100)
    text: str = Field(min_length=1)
    required: bool = True


def _item_kind(value: object) -> str:
    # Items without a ``kind`` are Likert items, the common case.
    if isinstance(value, dict):
        return str(value.get("kind", "likert"))
    return str(getattr(value, "kind", "likert"))


Item = Annotated[
    Annotated[LikertItem, Tag("likert")] | Annotated[TextItem, Tag("text")] | Annotated[RankingItem, Tag("ranking")],
    Discriminator(_item_kind, custom_error_type="item_kind", custom_error_message="kind must be likert, text or ranking"),
]


class Questionnaire(_Strict):
    title: str = "Questionnaire"
    intro: str = ""  # Markdown shown above the items
    shuffle: bool = False  # shuffle item order per participant (and block); positions are logged
    items: list[Item] = Field(min_length=1)

    @field_validator("items")
    @classmethod
    def _unique_ids(cls, items: list) -> list:
        seen: set[str] = set()
        for item in items:
            if item.id in seen:
                raise ValueError(f"item id {item.id!r} is used twice")
            seen.add(item.id)
        return items


class Questionnaires(_Strict):
    block: Questionnaire | None = None  # after every test block, about that block
    final: Questionnaire | None = None  # once, after the last block

    @model_validator(mode="after")
    def _ranking_only_final(self) -> Questionnaires:
        if self.block is not None:
            for item in self.block.items:
                if item.kind == "ranking":
                    raise ValueError(f"ranking item {item.id!r} belongs in the final questionnaire")
        return self


class Completion(_Strict):
    # A fixed code (e.g. the recruiting site's), or None to give every participant their own.
    code: str | None = Field(default=None, max_length=100)
    # Where to send the participant after the last write is confirmed; "{code}" is replaced.
    redirect_url: str | None = None
    message: str = "Thank you! Your responses have been saved."


class Texts(_Strict):
    consent: str = Field(min_length=1)  # Markdown
    instructions: str = Field(min_length=1)  # Markdown
    declined: str = "You chose not to take part. Nothing else about you was stored. You may close this page."
    excluded: str = "This session has ended. Thank you for your time."


class Protocol(_Strict):
    name: str = Field(pattern=SLUG, max_length=200)
    version: str = Field(min_length=1, max_length=100)
    title: str = "Lunar Lander study"
    description: str = ""
    steps_per_second: int = Field(default=50, ge=1, le=240)
    step_limit: int = Field(default=1000, ge=10, le=100_000)
    show_interventions: bool = False
    countdown_s: float = Field(default=1.0, ge=0.0, le=30.0)  # pause before each episode
    conditions: list[Condition] = Field(min_length=1)
    practice: Practice = Practice()
    blocks_per_condition: int = Field(default=1, ge=1, le=20)
    # "cycle": the whole order repeats (ABC ABC); "grouped": each condition's blocks run together (AA BB CC).
    block_repeat: Literal["cycle", "grouped"] = "cycle"
    episodes_per_block: int = Field(default=5, ge=1, le=1000)
    counterbalancing: Literal["williams", "full", "fixed"] = "williams"
    fixed_order: list[str] | None = None  # condition ids, for counterbalancing: fixed
    participant_id_param: str | None = Field(default="PROLIFIC_PID", pattern=r"^[A-Za-z0-9_]+$")
    require_participant_id: bool = False  # open link refuses visitors without the parameter
    completion: Completion = Completion()
    texts: Texts
    input: InputConfig = InputConfig()
    questionnaires: Questionnaires = Questionnaires()

    @field_validator("version", mode="before")
    @classmethod
    def _version_text(cls, v: object) -> object:
        # `version: 1.2` in YAML is a number; it is meant as text.
        return str(v) if isinstance(v, int | float) and not isinstance(v, bool) else v

    @model_validator(mode="after")
    def _conditions(self) -> Protocol:
        ids = [c.id for c in self.conditions]
        labels = [c.label for c in self.conditions]
        for what, values in (("id", ids), ("label", labels)):
            dupes = sorted({v for v in values if values.count(v) > 1})
            if dupes:
                raise ValueError(f"conditions: {what} {dupes[0]!r} is used by more than one condition")
        if self.counterbalancing == "fixed":
            if self.fixed_order is None:
                raise ValueError("fixed_order: required when counterbalancing is 'fixed'")
            if sorted(self.fixed_order) != sorted(ids):
                raise ValueError(
                    f"fixed_order: must list each condition id once ({ids}), got {self.fixed_order}"
                )
        elif self.fixed_order is not None:
            raise ValueError("fixed_order: only allowed when counterbalancing is 'fixed'")
        return self

    def condition(self, condition_id: str) -> Condition:
        """The condition with this id (KeyError if none)."""
        for cond in self.conditions:
            if cond.id == condition_id:
                return cond
        raise KeyError(condition_id)

    @property
    def n_blocks(self) -> int:
        return len(self.conditions) * self.blocks_per_condition


def _format_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _drop_union_tags(loc: tuple) -> tuple:
    """Remove the tags pydantic adds to the path inside tagged unions (they are not keys in the file)."""
    out: list = []
    for i, part in enumerate(loc):
        after_item = i >= 2 and loc[i - 2] == "items" and isinstance(loc[i - 1], int)
        after_goal = i >= 1 and loc[i - 1] == "goal_space"
        if (after_item and part in ("likert", "text", "ranking")) or (after_goal and part in ("pads", "faux")):
            continue
        out.append(part)
    return tuple(out)


def _problems(err: ValidationError, data: object) -> list[tuple[str, str]]:
    problems = []
    for e in err.errors():
        # Tagged unions add the tag ("likert") to the path; it is not a key in the file.
        loc = _drop_union_tags(tuple(e["loc"]))
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown field (check the spelling; see docs/protocols.md)"
        elif e["type"] == "missing":
            msg = "required field is missing"
        problems.append((_format_loc(loc), msg))
    return problems


def parse_protocol(text: str, source: str = "<protocol>") -> Protocol:
    """Validate protocol YAML text; raises ProtocolError naming ``source``, the field and the problem."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ProtocolError(source, [(where, f"invalid YAML: {problem}")]) from None
    if not isinstance(data, dict):
        raise ProtocolError(source, [("", "the file must be a YAML mapping (key: value lines)")])
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        raise ProtocolError(source, _problems(exc, data)) from None


def content_hash(data: bytes) -> str:
    """sha256 hex digest of a protocol file's bytes: the identity of a protocol version."""
    return hashlib.sha256(data).hexdigest()


def load_protocol(path: str | Path) -> tuple[Protocol, str, str]:
    """Read and validate a protocol file; returns (protocol, file text, content hash)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ProtocolError(str(path), [("", f"cannot read the file: {exc.strerror}")]) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(str(path), [("", f"not UTF-8 text (byte {exc.start})")]) from None
    return parse_protocol(text, str(path)), text, content_hash(data)


@lru_cache(maxsize=64)
def protocol_from_snapshot(snapshot: str) -> Protocol:
    """The protocol stored in a ProtocolVersion snapshot (cached: snapshots never change)."""
    return parse_protocol(snapshot, "<stored protocol snapshot>")
