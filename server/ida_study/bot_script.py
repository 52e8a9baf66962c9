"""What a simulated participant does on the pages that are not the game: consent, text pages,
the input check, questionnaires; and bot scripts, which say per page what to answer and which
submissions must fail (like oTree's bot ``cases`` and ``expect``).

Without a script a bot agrees to take part, continues from every text page (after its
``min_seconds``), passes the input check and gives valid random answers to every item of every
kind, keeping the questionnaire's cross-item checks and, when it knows the protocol, answering
attention checks correctly (the page never tells the expected answer).

A script (YAML or JSON, `ida-study bots --script FILE`; format in docs/protocols.md)::

    pages:
      consent: {agree: true}
      about_you:                       # a page id; a list: successive submissions of that page
        - answers: {years: 5, years_again: 6}
          expect_error: do not match   # must be refused, with this in the message
        - answers: {years: 5, years_again: 5}
      round: {answers: {ease: 7}}      # after-each-block questionnaire "round": every block ...
      round[1]: {answers: {ease: 1}}   # ... but block 1 (0-based) gets this
      break: {timeout: true}           # let the page's countdown run out
    end: completed                     # or declined

A bot whose script does not hold (a submission accepted that should fail, one refused that
should pass, a page the script names never reached, another end) stops with a `ScriptError`
saying which page and what happened.
"""

from __future__ import annotations

import asyncio
import json
import random
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

PAGE_STATES = ("consent", "text", "input_check", "questionnaire")


class ScriptError(RuntimeError):
    """A bot script's expectation did not hold (the message says where and what)."""


class Submission(BaseModel):
    """One submission of a page by a scripted bot."""

    model_config = ConfigDict(extra="forbid")
    agree: bool = True  # consent pages
    answers: dict[str, Any] = {}  # questionnaire pages: item id -> answer (number, option, list, text)
    fill: bool = True  # give valid random answers to the items ``answers`` leaves out
    timeout: bool = False  # wait for the page's countdown to end instead of submitting
    wait: bool = True  # text pages: wait min_seconds before Continue (false: press it at once)
    expect_error: str | bool | None = None  # this submission must be refused (with this text in the message)


class BotScript(BaseModel):
    model_config = ConfigDict(extra="forbid")
    pages: dict[str, Submission | list[Submission]] = {}
    end: Literal["completed", "declined"] = "completed"

    @classmethod
    def load(cls, path: str | Path) -> BotScript:
        """Read a script file; raises ScriptError naming the file and every problem."""
        path = Path(path)
        try:
            text = path.read_text()
            data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
            return cls.model_validate(data or {})
        except OSError as exc:
            raise ScriptError(f"{path}: cannot read the file: {exc.strerror}") from None
        except (yaml.YAMLError, json.JSONDecodeError) as exc:
            raise ScriptError(f"{path}: not valid YAML/JSON: {exc}") from None
        except ValidationError as exc:
            lines = [f"{path}: {'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()]
            raise ScriptError("\n".join(lines)) from None

    def submissions(self, page_id: str) -> list[Submission] | None:
        """The script's submissions for a page: by its exact id ("round[1]"), else its base id ("round")."""
        entry = self.pages.get(page_id)
        if entry is None and "[" in page_id:
            entry = self.pages.get(page_id.split("[", 1)[0])
        if entry is None:
            return None
        return entry if isinstance(entry, list) else [entry]


# -- answers -------------------------------------------------------------------------------------


def random_answer(item: dict, rng: random.Random) -> Any:
    """A valid random answer (natural form) to one questionnaire item of a page view."""
    kind = item["kind"]
    if kind == "likert":
        return rng.randint(item["scale_min"], item["scale_max"])
    if kind == "slider":
        return rng.randrange(0, 101, item["step"])
    if kind == "number":
        lo = item["min"] if item["min"] is not None else 0
        hi = item["max"] if item["max"] is not None else lo + 100
        return rng.randint(int(-(-lo // 1)), int(hi // 1)) if item["integer"] else round(rng.uniform(lo, hi), 2)
    if kind == "choice":
        if item["multiple"]:
            return sorted(rng.sample(item["options"], rng.randint(1, len(item["options"]))), key=item["options"].index)
        return rng.choice(item["options"])
    if kind == "text":
        return f"bot answer {rng.randint(0, 999)}"[: item["max_length"]]
    if kind == "ranking":
        options = list(item["options"])
        rng.shuffle(options)
        return options
    raise ScriptError(f"questionnaire item {item['id']!r} has an unknown kind {kind!r}")


def payload_answer(item: dict, value: Any) -> dict:
    """The API's form of an answer (docs/api.md) from its natural form."""
    kind = item["kind"]
    if kind in ("likert", "slider", "number"):
        return {"item_id": item["id"], "value": value}
    if kind == "choice":
        return {"item_id": item["id"], ("choices" if item["multiple"] else "choice"): value}
    if kind == "text":
        return {"item_id": item["id"], "text": value}
    return {"item_id": item["id"], "ranking": value}


def _keep_checks(q: dict, values: dict[str, Any], given: set[str], rng: random.Random) -> None:
    """Change random answers so that the questionnaire's cross-item checks hold."""
    for check in q.get("checks", []):
        a, b = check["items"]
        if a not in values or b not in values:
            continue
        free = b if b not in given else a if a not in given else None
        if free is None:
            continue  # both scripted: the script decides
        other = a if free == b else b
        if check["rule"] == "equal":
            values[free] = values[other]
        elif check["rule"] == "different" and values[free] == values[other]:
            item = next(i for i in q["items"] if i["id"] == free)
            for _ in range(100):
                values[free] = random_answer(item, rng)
                if values[free] != values[other]:
                    break
        elif check["rule"] == "less_or_equal":
            lo, hi = sorted([values[a], values[b]])
            values[a], values[b] = lo, hi


def answers_for(q: dict, rng: random.Random, given: dict[str, Any] | None = None, *, fill: bool = True,
                expected: dict[str, tuple[str, Any]] | None = None) -> list[dict]:
    """The answers a bot submits to questionnaire view ``q``: ``given`` (the script's), the
    attention checks' expected answers (``expected``: item id -> (wording, answer), from the protocol) and, with ``fill``, valid
    random answers to the rest (optional text items only half of the time)."""
    given = dict(given or {})
    # an expected answer counts only for the item it was written for (same id and wording): a
    # protocol file that is not the one the server runs changes nothing
    wording = {i["id"]: i["text"] for i in q["items"]}
    expected = {k: e for k, (text, e) in (expected or {}).items() if wording.get(k) == text}
    unknown = [k for k in given if k not in {i["id"] for i in q["items"]}]
    if unknown:
        raise ScriptError(f"questionnaire {q['id']!r} has no item {unknown[0]!r}")
    values: dict[str, Any] = {}
    for item in q["items"]:
        if item["id"] in given:
            values[item["id"]] = given[item["id"]]
        elif item["id"] in expected:
            values[item["id"]] = expected[item["id"]]
        elif fill and (item["kind"] != "text" or item["required"] or rng.random() < 0.5):
            values[item["id"]] = random_answer(item, rng)
    _keep_checks(q, values, set(given) | set(expected), rng)
    by_id = {i["id"]: i for i in q["items"]}
    return [payload_answer(by_id[k], v) for k, v in values.items() if v is not None]


def expected_answers(protocol) -> dict[str, dict[str, tuple[str, Any]]]:
    """Attention checks' (wording, expected answer) by questionnaire id and item id, from a Protocol."""
    out: dict[str, dict[str, tuple[str, Any]]] = {}
    for page in protocol.pages:
        qs = [page] if page.kind == "questionnaire" else (
            [page.after_each_block] if page.kind == "blocks" and page.after_each_block else [])
        for q in qs:
            for item in q.items:
                if item.is_attention_check:
                    out.setdefault(q.id, {})[item.id] = (item.text, item.expect)
    return out


# -- the pages -----------------------------------------------------------------------------------


class PageBot:
    """Does what one participant's non-game pages ask, by the script or at random."""

    def __init__(self, rng: random.Random, script: BotScript | None = None, expected: dict | None = None) -> None:
        self.rng = rng
        self.script = script
        self.expected = expected or {}  # attention checks' answers (expected_answers of the protocol)
        self.made: dict[str, tuple[str, int, int]] = {}  # page id -> (script key, submissions made, listed)
        self.pages_seen: set[str] = set()
        self.timeouts = 0

    def _next_submission(self, page_id: str) -> tuple[Submission | None, str]:
        subs = self.script.submissions(page_id) if self.script else None
        if not subs:
            return None, ""
        key = page_id if page_id in self.script.pages else page_id.split("[", 1)[0]
        _key, n, _listed = self.made.get(page_id, (key, 0, len(subs)))
        self.made[page_id] = (key, n + 1, len(subs))
        where = f"script pages.{key}" + (f"[{n}]" if len(subs) > 1 else "")
        return (subs[n] if n < len(subs) else None), where

    async def act(self, view: dict, post, ws_input_check=None) -> dict:
        """Submit what the current page takes; returns the next view. ``post(path, body)`` returns (status, json)."""
        page = view["page"]
        self.pages_seen.add(page["id"])
        if "[" in page["id"]:
            self.pages_seen.add(page["id"].split("[", 1)[0])
        sub, where = self._next_submission(page["id"])
        state = view["state"]
        body: dict[str, Any]
        if state == "consent":
            body = {"agree": sub.agree if sub else True, "page": page["index"]}
            path = "/consent"
        elif state == "text":
            path = "/advance"
            body = {"page": page["index"]}
            if sub and sub.timeout:
                await asyncio.sleep(self._time_left(view))
                body["timeout_happened"] = True
                self.timeouts += 1
            elif sub is None or sub.wait:
                await asyncio.sleep(view["text"]["wait_seconds"] or 0)
        elif state == "input_check":
            passed = await ws_input_check() if ws_input_check else ["left", "right", "main"]
            path, body = "/advance", {"page": page["index"], "detail": {"device": "keyboard", "passed": passed}}
        elif state == "questionnaire":
            q = view["questionnaire"]
            expected = self.expected.get(q["id"], {})
            answers = answers_for(q, self.rng, sub.answers if sub else None, fill=sub.fill if sub else True,
                                  expected=expected)
            path, body = "/answers", {"page": page["index"], "answers": answers}
            if sub and sub.timeout:
                await asyncio.sleep(self._time_left(view))
                body["timeout_happened"] = True
                self.timeouts += 1
        else:
            raise ScriptError(f"page {page['id']!r} ({state}) is not a page a bot answers here")
        status, data = await post(path, body)
        if sub is not None and sub.expect_error not in (None, False):
            if status == 200:
                raise ScriptError(f"{where}: the submission of page {page['id']!r} was expected to fail"
                                  + (f" (with {sub.expect_error!r})" if isinstance(sub.expect_error, str) else "")
                                  + " but was accepted")
            msg = str(data.get("error", ""))
            if isinstance(sub.expect_error, str) and sub.expect_error.casefold() not in msg.casefold():
                raise ScriptError(f"{where}: page {page['id']!r} refused the submission as expected, but with "
                                  f"{msg!r}, not {sub.expect_error!r}")
            return data.get("view") or view
        if status != 200:
            raise ScriptError(f"{where or 'bot'}: page {page['id']!r} ({state}) refused the submission: HTTP {status}: "
                              f"{data.get('error', data)}")
        return data["view"]

    @staticmethod
    def _time_left(view: dict) -> float:
        left = view["page"].get("remaining_seconds")
        if left is None:
            raise ScriptError(f"the script lets page {view['page']['id']!r} time out, but it has no timeout_seconds")
        return float(left) + 0.05

    def finish(self, end_state: str) -> None:
        """At the end: the study ended as the script says, and every page it names was reached."""
        if self.script is None:
            return
        if end_state != self.script.end:
            raise ScriptError(f"script: the study was expected to end {self.script.end}, it ended {end_state}")
        never = sorted(k for k in self.script.pages if k not in self.pages_seen)
        if never:
            raise ScriptError(f"script: the bot never reached page(s) {', '.join(never)} (check the page ids)")
        for page_id, (key, made, listed) in self.made.items():
            if made < listed:
                raise ScriptError(f"script: pages.{key} lists {listed} submissions, but page {page_id!r} was left "
                                  f"after {made}: submission {made - 1} was accepted")
