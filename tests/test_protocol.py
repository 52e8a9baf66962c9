"""Protocol files: the shipped ones validate; every error names the file, the field and the problem."""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from ida_study.cli import main as cli
from ida_study.envs import PAD_POSITIONS
from ida_study.study.counterbalance import order_table, participant_blocks
from ida_study.study.protocol import ProtocolError, load_protocol, parse_protocol

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "study_protocols" / "demo.yaml"
PAPER = ROOT / "study_protocols" / "paper_study.yaml"


def demo_data() -> dict:
    return yaml.safe_load(DEMO.read_text())


def problems_of(data: dict, tmp_path: Path) -> list[str]:
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ProtocolError) as info:
        load_protocol(path)
    text = str(info.value)
    for line in text.splitlines():
        assert line.startswith(f"{path}: "), f"error line does not name the file: {line}"
    return text.splitlines()


def test_shipped_protocols_validate() -> None:
    for path in (DEMO, PAPER):
        protocol, text, digest = load_protocol(path)
        assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
        assert text == path.read_text()
        assert len(order_table(protocol)) == 6  # 3 conditions, Williams → all 6 orders


def test_paper_study_matches_the_paper_design() -> None:
    protocol, _, _ = load_protocol(PAPER)
    assert [(c.mode, c.label) for c in protocol.conditions] == [("pilot", "A"), ("copilot", "B"), ("ida", "C")]
    assert protocol.counterbalancing == "williams"
    assert all(c.gamma == 0.2 for c in protocol.conditions)
    ids = [item.id for item in protocol.questionnaires.block.items]
    assert ids == ["ease", "control", "autonomy", "helpfulness", "preference"]
    assert all(item.kind == "likert" and item.scale_max - item.scale_min == 6 for item in protocol.questionnaires.block.items)
    assert [item.kind for item in protocol.questionnaires.final.items] == ["ranking", "text"]
    assert protocol.steps_per_second == 50 and protocol.step_limit == 1000


def test_defaults() -> None:
    data = demo_data()
    for key in ("steps_per_second", "step_limit", "show_interventions", "countdown_s", "counterbalancing"):
        data.pop(key, None)
    p = parse_protocol(yaml.safe_dump(data))
    assert (p.steps_per_second, p.step_limit, p.show_interventions, p.counterbalancing) == (50, 1000, False, "williams")
    item = p.questionnaires.block.items[0]
    assert (item.scale_min, item.scale_max, item.required) == (1, 7, True)
    assert item.anchor_labels() == {1: "Strongly disagree", 4: "Neither agree nor disagree", 7: "Strongly agree"}
    np.testing.assert_array_equal(p.conditions[2].goals(), PAD_POSITIONS)
    assert p.input.gamepad.dead_zone == 0.15


def test_faux_goal_space_is_seeded_and_in_range() -> None:
    data = demo_data()
    data["conditions"][2]["goal_space"] = {"faux": 1000, "seed": 7}
    cond = parse_protocol(yaml.safe_dump(data)).conditions[2]
    goals = cond.goals()
    assert goals.shape == (1000,) and goals.min() >= -0.8 and goals.max() <= 0.8
    np.testing.assert_array_equal(goals, cond.goals())
    assert cond.goal_space_text() == "faux:1000:seed7"


@pytest.mark.parametrize(
    ("edit", "field", "problem"),
    [
        (lambda d: d.update(episodes_per_blok=3), "episodes_per_blok", "unknown field"),
        (lambda d: d["conditions"][1].update(mode="copilt"), "conditions[1].mode", "'pilot', 'copilot', 'ida', 'mlp_copilot', 'mlp_ia' or 'penalty'"),
        (lambda d: d["conditions"][1].update(gamma=1.5), "conditions[1].gamma", "less than or equal to 1"),
        (lambda d: d["conditions"][2].update(goal_space={"faux": 0}), "conditions[2].goal_space.faux", "greater than or equal to 1"),
        (lambda d: d["conditions"][2].update(goal_space="everywhere"), "conditions[2].goal_space", "'pads'"),
        (lambda d: d["conditions"][1].update(label="A"), "conditions", "label 'A' is used by more than one condition"),
        (lambda d: d["conditions"][1].update(id="pilot_only"), "conditions", "id 'pilot_only' is used by more than one"),
        (lambda d: d.pop("texts"), "texts", "required field is missing"),
        (lambda d: d["texts"].pop("consent"), "texts.consent", "required field is missing"),
        (lambda d: d.update(step_limit=0), "step_limit", "greater than or equal to 10"),
        (lambda d: d.update(counterbalancing="latin"), "counterbalancing", "'williams', 'full' or 'fixed'"),
        (lambda d: d.update(counterbalancing="fixed"), "fixed_order", "required when counterbalancing is 'fixed'"),
        (lambda d: d.update(counterbalancing="fixed", fixed_order=["ida", "copilot"]), "fixed_order", "must list each condition id once"),
        (lambda d: d["questionnaires"]["block"]["items"][1].update(kind="slider"), "questionnaires.block.items[1]", "kind must be likert, text or ranking"),
        (lambda d: d["questionnaires"]["block"]["items"][0].update(scale_max=1), "questionnaires.block.items[0]", "scale_max (1) must be above scale_min (1)"),
        (lambda d: d["questionnaires"]["block"]["items"][0].update(anchors={9: "x"}), "questionnaires.block.items[0]", "anchor 9 is outside the scale 1..7"),
        (lambda d: d["questionnaires"]["block"]["items"][1].update(id="ease"), "questionnaires.block.items", "item id 'ease' is used twice"),
        (lambda d: d["questionnaires"]["block"]["items"].append({"id": "r", "kind": "ranking", "text": "Rank"}), "questionnaires", "belongs in the final questionnaire"),
        (lambda d: d["input"].update(gamepad={"main_axis": None, "main_button": None}), "input.gamepad", "set main_axis or main_button"),
        (lambda d: d["input"].update(gamepad={"dead_zone": 1.5}), "input.gamepad.dead_zone", "less than 1"),
        (lambda d: d.update(participant_id_param="PROLIFIC PID"), "participant_id_param", "should match pattern"),
    ],
)
def test_validation_error_names_file_field_and_problem(tmp_path: Path, edit, field: str, problem: str) -> None:
    data = copy.deepcopy(demo_data())
    data.setdefault("input", {})
    edit(data)
    lines = problems_of(data, tmp_path)
    assert any(f": {field}: " in line and problem in line for line in lines), lines


def test_several_problems_reported_at_once(tmp_path: Path) -> None:
    data = demo_data()
    data["conditions"][0]["mode"] = "auto"
    data["episodes_per_block"] = -1
    lines = problems_of(data, tmp_path)
    assert len(lines) == 2
    assert any("conditions[0].mode" in line for line in lines)
    assert any("episodes_per_block" in line for line in lines)


def test_yaml_syntax_error_names_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nconditions: [\n  - id: a\n")
    with pytest.raises(ProtocolError, match=r"broken.yaml: line \d+, column \d+: invalid YAML"):
        load_protocol(path)


def test_not_a_mapping_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ProtocolError, match="list.yaml: the file must be a YAML mapping"):
        load_protocol(path)
    with pytest.raises(ProtocolError, match="nope.yaml: cannot read the file"):
        load_protocol(tmp_path / "nope.yaml")


def test_numeric_version_is_text() -> None:
    data = demo_data()
    data["version"] = 2
    assert parse_protocol(yaml.safe_dump(data)).version == "2"


def test_hash_changes_with_any_byte(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_bytes(DEMO.read_bytes())
    _, _, h1 = load_protocol(path)
    path.write_bytes(DEMO.read_bytes() + b"\n# a comment\n")
    _, _, h2 = load_protocol(path)
    assert h1 != h2


def test_blocks_per_condition_expands_orders() -> None:
    data = demo_data()
    data.update(blocks_per_condition=2, block_repeat="grouped", counterbalancing="fixed", fixed_order=["ida", "pilot_only", "copilot"])
    p = parse_protocol(yaml.safe_dump(data))
    assert p.n_blocks == 6
    assert participant_blocks(p, 0) == ["ida", "ida", "pilot_only", "pilot_only", "copilot", "copilot"]


def test_cli_check_valid_prints_order_table(capsys) -> None:
    assert cli(["protocol", "check", str(PAPER)]) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "williams, 6 orders" in out
    for row in order_table(load_protocol(PAPER)[0]):
        labels = {"pilot_only": "A", "copilot": "B", "ida": "C"}
        assert " ".join(labels[c] for c in row) in out


def test_cli_check_invalid_exits_nonzero(tmp_path: Path, capsys) -> None:
    data = demo_data()
    data["conditions"][0]["gamma"] = -1
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    assert cli(["protocol", "check", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"{path}: conditions[0].gamma:" in err
