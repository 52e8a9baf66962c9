"""Questionnaire validation of every item kind, checks across items and attention checks
(study/questionnaire.py), on the models a protocol file gives."""

from __future__ import annotations

import pytest
from ida_study.study.errors import ErrorKind, JourneyError
from ida_study.study.flow import QuestionnairePage
from ida_study.study.questionnaire import AnswerIn, attention_passed, validate

Q = QuestionnairePage.model_validate({
    "kind": "questionnaire", "id": "q",
    "items": [
        {"id": "agree", "text": "Agree?", "scale_min": 0, "scale_max": 10},
        {"id": "age", "kind": "number", "text": "Age", "min": 18, "max": 99},
        {"id": "hours", "kind": "number", "text": "Hours", "min": 0, "integer": False, "required": False},
        {"id": "sleep", "kind": "number", "text": "Sleep", "min": 0, "integer": False, "required": False},
        {"id": "colour", "kind": "choice", "text": "Colour", "options": ["red", "blue"], "expect": "blue"},
        {"id": "pets", "kind": "choice", "multiple": True, "text": "Pets", "options": ["cat", "dog", "fish"],
         "required": False, "expect": ["cat", "dog"]},
        {"id": "tlx", "kind": "slider", "step": 10, "text": "Effort"},
        {"id": "email", "kind": "text", "text": "Email", "max_length": 20, "required": True},
        {"id": "email2", "kind": "text", "text": "Again", "max_length": 20, "required": True},
        {"id": "rank", "kind": "ranking", "text": "Rank"},
    ],
    "checks": [
        {"rule": "equal", "items": ["email", "email2"], "message": "The emails differ."},
        {"rule": "less_or_equal", "items": ["hours", "sleep"], "message": "Fewer hours than sleep, please."},
        {"rule": "different", "items": ["agree", "tlx"], "message": "Not the same number."},
    ],
})
LABELS = ["A", "B"]
GOOD = {"agree": {"value": 3}, "age": {"value": 30}, "colour": {"choice": "red"}, "tlx": {"value": 40},
        "email": {"text": "a@b.c"}, "email2": {"text": " A@B.C "}, "rank": {"ranking": ["B", "A"]}}


def answers(**changes) -> list[AnswerIn]:
    merged = {**GOOD, **changes}
    return [AnswerIn(item_id=k, **v) for k, v in merged.items() if v is not None]


def refused(*, kind: ErrorKind = ErrorKind.INVALID, **changes) -> JourneyError:
    with pytest.raises(JourneyError) as info:
        validate(Q, answers(**changes), LABELS)
    assert info.value.kind == kind, info.value.message
    return info.value


def test_a_complete_submission_is_typed() -> None:
    sub = validate(Q, answers(pets={"choices": ["dog", "cat"]}, hours={"value": 2.5}, sleep={"value": 7}), LABELS)
    assert sub.values == {"agree": 3, "age": 30, "colour": "red", "tlx": 40, "email": "a@b.c", "email2": " A@B.C ",
                          "rank": ["B", "A"], "pets": ["cat", "dog"], "hours": 2.5, "sleep": 7}


@pytest.mark.parametrize(("change", "message"), [
    ({"agree": {"value": 11}}, "agree: value must be a whole number from 0 to 10, got 11"),
    ({"agree": {"choice": "3"}}, "agree: a likert item is answered with 'value', not 'choice'"),
    ({"age": {"value": 17}}, "age: must be a whole number from 18 to 99, got 17"),
    ({"age": {"value": 30.5}}, "age: must be a whole number from 18 to 99, got 30.5"),
    ({"hours": {"value": -1}}, "hours: must be a number from 0, got -1"),
    ({"colour": {"choice": "green"}}, "colour: 'green' is not one of the options"),
    ({"colour": {"choices": ["red"]}}, "colour: a choice item is answered with 'choice', not 'choices'"),
    ({"pets": {"choices": ["cat", "cat"]}}, "pets: an option is chosen twice"),
    ({"tlx": {"value": 45}}, "tlx: value must be from 0 to 100 in steps of 10, got 45"),
    ({"tlx": {"value": 110}}, "tlx: value must be from 0 to 100 in steps of 10, got 110"),
    ({"email": {"text": "x" * 21}}, "email: text is longer than 20 characters"),
    ({"rank": {"ranking": ["A"]}}, "rank: ranking must list each of A, B exactly once"),
])
def test_each_kind_refuses_what_it_cannot_take(change: dict, message: str) -> None:
    err = refused(**change)
    assert message in err.message and err.detail["problems"]
    assert list(change)[0] not in err.detail["missing"]  # a wrong answer is named once, not as missing too


def test_required_items_are_named() -> None:
    err = refused(age=None, email2={"text": "   "}, rank=None)
    assert err.detail["missing"] == ["age", "email2", "rank"] and "please answer: age, email2, rank" in err.message


def test_checks_across_items_refuse_with_their_message() -> None:
    err = refused(kind=ErrorKind.CHECK_FAILED, email2={"text": "other@b.c"})
    assert err.message == "The emails differ." and err.detail["items"] == ["email", "email2"]
    err = refused(kind=ErrorKind.CHECK_FAILED, hours={"value": 9}, sleep={"value": 7}, tlx={"value": 3 * 10},
                  agree={"value": 3})
    assert err.message == "Fewer hours than sleep, please."
    err = refused(kind=ErrorKind.CHECK_FAILED, agree={"value": 10}, tlx={"value": 10})
    assert err.message == "Not the same number."
    validate(Q, answers(hours={"value": 9}), LABELS)  # a check with an item unanswered does not apply


def test_a_timed_out_page_keeps_what_was_answered() -> None:
    sub = validate(Q, [AnswerIn(item_id="age", value=40), AnswerIn(item_id="email", text="a"),
                       AnswerIn(item_id="email2", text="b")], LABELS, timed_out=True)
    assert sub.values == {"age": 40, "email": "a", "email2": "b"} and sub.timed_out  # no required, no checks
    with pytest.raises(JourneyError, match="age: must be a whole number"):
        validate(Q, [AnswerIn(item_id="age", value=4)], LABELS, timed_out=True)  # a wrong answer still is


def test_attention_checks() -> None:
    colour, pets = Q.items[4], Q.items[5]
    assert attention_passed(colour, "blue") and not attention_passed(colour, "red") and not attention_passed(colour, None)
    assert attention_passed(pets, ["dog", "cat"]) and not attention_passed(pets, ["cat"])
    text = QuestionnairePage.model_validate({"kind": "questionnaire", "id": "t", "items": [
        {"id": "w", "kind": "text", "text": "Type lander", "expect": "lander"}]}).items[0]
    assert attention_passed(text, "  Lander ") and not attention_passed(text, "landers")


def test_strict_values() -> None:
    from pydantic import ValidationError

    for bad in ("5", True, float("nan")):
        with pytest.raises(ValidationError):
            AnswerIn(item_id="agree", value=bad)


def test_bots_random_answers_are_always_valid() -> None:
    """The bots' answers (ida_study.bot_script) to a questionnaire with every item kind and every
    check rule pass the server's validation, for many seeds; attention checks are answered as
    expected when the bot knows the protocol (and only for the same wording)."""
    import random

    from ida_study.bot_script import answers_for
    from ida_study.study.protocol import load_protocol
    from ida_study.study.questionnaire import view
    from ida_study.study.steps import Step
    from study_support import SHOWCASE

    protocol = load_protocol(SHOWCASE)[0]
    step = Step(index=1, state="questionnaire", page=Q, page_id="q")
    shown = view(Q, step, protocol, seed=7)
    expected = {"colour": ("Colour", "blue"), "pets": ("Pets", ["cat", "dog"])}
    for seed in range(200):
        rng = random.Random(seed)
        payload = answers_for(shown, rng, expected=expected)
        sub = validate(Q, [AnswerIn(**a) for a in payload], ["A", "B"])
        assert sub.values["colour"] == "blue" and sub.values["pets"] == ["cat", "dog"]
    # an expected answer written for another wording is not used: the bot answers at random
    colours = {next(a["choice"] for a in answers_for(shown, random.Random(seed), expected={"colour": ("Another", "blue")})
                    if a["item_id"] == "colour") for seed in range(30)}
    assert colours == {"red", "blue"}
