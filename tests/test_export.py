"""Export: tables have exactly the documented columns and the database's values; CSV and zip."""

from __future__ import annotations

import json
import re
import sqlite3
import zipfile
from pathlib import Path

import pandas as pd
import pytest
from ida_study.cli import main as cli
from ida_study.export import COLUMNS, STEP_COLUMNS, TABLES, export_tables, export_zip, write_export
from ida_study.store.models import Episode, Step
from sqlalchemy import insert, select
from study_support import ROOT, client_for, enrol, make_app, walk

DOC = ROOT / "docs" / "export.md"


def documented_columns() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    current = None
    for line in DOC.read_text().splitlines():
        if m := re.match(r"^## (\w+)$", line):
            current = m.group(1)
            out[current] = []
        elif current and line.startswith("| ") and not line.startswith("| column") and not line.startswith("| ---"):
            out[current] += [c.strip() for c in line.split("|")[1].split(",")]
    return out


def test_documented_columns_match_the_export() -> None:
    assert documented_columns() == COLUMNS
    assert set(TABLES) == {"participants", "protocol_versions", "links", "transitions", "connections", "blocks",
                          "episodes", "display_stalls", "steps", "answers", "page_visits", "quality_events",
                          "data_deletions"}


@pytest.fixture
def study_db(tmp_path: Path):
    """A real study on SQLite: three participants through the API (one declined, one mid-study), with steps."""
    return _study(tmp_path), tmp_path / "study.db"


@pytest.fixture
def any_study_db(tmp_path: Path, db_url: str):
    """The same study on SQLite and on PostgreSQL: (study, database URL)."""
    return _study(tmp_path, db_url), db_url


def _study(tmp_path: Path, db: str | None = None):
    app, study = make_app(tmp_path, db=db)
    client = client_for(app)
    walk(client, study, enrol(client, study, "DONE"))
    walk(client, study, enrol(client, study, "MID"), until="questionnaire")
    no = enrol(client, study, "NO")
    client.post(f"/api/p/{no}/consent", json={"agree": False})
    with study.sessions() as session, session.begin():
        ep = session.scalars(select(Episode).order_by(Episode.id)).first()
        rows = []
        for t in range(5):
            row = {c: float(t) + i / 100 for i, c in enumerate(STEP_COLUMNS)}
            row.update(episode_id=ep.id, t=t, intervened=t % 2 == 0, input_seq=t, copilot_main=None if t == 0 else 0.5)
            rows.append(row)
        session.execute(insert(Step), rows)
    return study


def _raw(db: Path, sql: str) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def test_tables_match_the_database(study_db) -> None:
    study, db = study_db
    t = export_tables(study.engine)
    for name in TABLES:
        assert list(t[name].columns) == COLUMNS[name]
    p = t["participants"]
    raw = _raw(db, "SELECT id, external_id, order_index, seed, state, status, condition_order FROM participants ORDER BY id")
    assert [tuple(r) for r in p[["participant_id", "external_id", "order_index", "seed", "state", "status"]]
            .astype(object).where(p.notna(), None).itertuples(index=False)] == [r[:6] for r in raw]
    assert [json.loads(c) for c in p["condition_order"]] == [json.loads(r[6]) for r in raw]
    assert list(p["status"]) == ["completed", "active", "declined"]
    assert p["external_id"].isna().tolist() == [False, False, True]  # the refusal keeps no id
    assert (p["protocol_name"] == "demo").all() and p["protocol_hash"].str.len().eq(64).all()
    tr = t["transitions"]
    assert len(tr) == _raw(db, "SELECT count(*) FROM transitions")[0][0]
    assert list(tr[tr.participant_id == 1]["to_state"])[-1] == "completed"
    ep = t["episodes"]
    raw_ep = _raw(db, "SELECT e.id, b.kind, b.\"index\", e.outcome, e.mode FROM episodes e JOIN blocks b ON b.id = e.block_id ORDER BY e.id")
    assert [tuple(r) for r in ep[["episode_id", "block_kind", "block_index", "outcome", "mode"]].itertuples(index=False)] == raw_ep
    st = t["steps"]
    assert len(st) == 5 and list(st["t"]) == [0, 1, 2, 3, 4]
    assert st["intervened"].tolist() == [True, False, True, False, True]
    assert pd.isna(st["copilot_main"].iloc[0]) and st["copilot_main"].iloc[1] == 0.5
    assert (st["participant_id"] == 1).all()
    raw_steps = _raw(db, "SELECT obs_x, reward, server_ts FROM steps ORDER BY t")
    assert [tuple(r) for r in st[["obs_x", "reward", "server_ts"]].itertuples(index=False)] == raw_steps
    an = t["answers"]
    raw_an = _raw(db, "SELECT id, item_id, value, position, condition_id, wording FROM answers ORDER BY id")
    assert [tuple(r) for r in an[["answer_id", "item_id", "value", "position", "condition_id", "wording"]]
            .astype(object).where(an[["answer_id", "item_id", "value", "position", "condition_id", "wording"]].notna(), None)
            .itertuples(index=False)] == raw_an
    assert set(an["kind"]) == {"likert", "ranking", "text"}
    assert str(t["transitions"]["at"].dtype).startswith("datetime64") and str(t["transitions"]["at"].dt.tz) == "UTC"
    pv = t["protocol_versions"]
    assert pv["snapshot"].iloc[0] == (ROOT / "study_protocols" / "demo.yaml").read_text()


def test_csv_files_round_trip(any_study_db, tmp_path: Path) -> None:
    study, _db = any_study_db
    out = tmp_path / "export"
    files = write_export(study.engine, out, step_chunk=2)  # several chunks for the 5 steps
    tables = export_tables(study.engine)
    for name in TABLES:
        df = pd.read_csv(out / f"{name}.csv")
        assert list(df.columns) == COLUMNS[name]
        assert len(df) == len(tables[name])
    steps = pd.read_csv(out / "steps.csv")
    pd.testing.assert_series_equal(steps["obs_goal"], tables["steps"]["obs_goal"], check_names=True)
    snaps = [f for f in files if f.parent.name == "protocols"]
    assert len(snaps) == 1 and snaps[0].read_text() == (ROOT / "study_protocols" / "demo.yaml").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["tables"] == COLUMNS
    z = export_zip(study.engine, tmp_path / "x.zip")
    assert "steps.csv" in zipfile.ZipFile(z).namelist()


def test_cli_export(any_study_db, tmp_path: Path, capsys) -> None:
    _study, db = any_study_db
    out = tmp_path / "cli-out"
    assert cli(["export", "--db", db, "--out", str(out)]) == 0
    assert (out / "answers.csv").exists() and "wrote" in capsys.readouterr().out
    assert cli(["export", "--db", db, "--out", str(tmp_path / "e.zip"), "--zip"]) == 0
    assert zipfile.is_zipfile(tmp_path / "e.zip")


def test_cli_export_bad_database(tmp_path: Path, capsys) -> None:
    assert cli(["export", "--db", f"sqlite:///{tmp_path / 'missing.db'}", "--out", str(tmp_path / "o")]) == 2
    assert "no database file" in capsys.readouterr().err
    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.close()
    assert cli(["export", "--db", f"sqlite:///{other}", "--out", str(tmp_path / "o")]) == 2
    assert "not an IDA Study database" in capsys.readouterr().err
