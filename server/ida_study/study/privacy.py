"""Personal data: recruiting-site ids, their salted hashes, and deleting a participant's data.

The salt is a random secret kept in a file beside the database (``<db file>.salt``, mode 0600; for
other databases in the working directory, or ``IDA_STUDY_SALT``). With it, ``pseudonym(salt, id)``
is a stable HMAC-SHA256 of a recruiting-site id: the same id always gives the same pseudonym, so
an export can be joined across downloads, but the id cannot be read back from it without the salt.
The server keeps the pseudonym of every participant's id (``Participant.external_id_hash``), which
is how a decliner who reopens the link is recognised after their id itself was dropped.

`delete_participant_data` removes everything a participant produced and leaves a stripped row
(status withdrawn or deleted) plus a `DataDeletion` audit row that holds no personal data.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
from pathlib import Path

from sqlalchemy import delete, func, select
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from ida_study.store.models import (
    Answer,
    Block,
    Connection,
    DataDeletion,
    DisplayStall,
    Episode,
    PageVisit,
    Participant,
    QualityEvent,
    Step,
    Transition,
)

# A recruiting site's placeholder left unfilled: {{%PROLIFIC_PID%}}, %PROLIFIC_PID%, {{PID}}, ${PID}
_PLACEHOLDER = re.compile(r"\{\{.*\}\}|%[A-Za-z0-9_]+%|\$\{.*\}|^\{.*\}$|^<.*>$")


def is_placeholder(value: str) -> bool:
    """True for a template the recruiting site did not fill (e.g. ``{{%PROLIFIC_PID%}}``)."""
    return bool(_PLACEHOLDER.search(value))


def real_id(value: str | None) -> str | None:
    """The id as given, stripped; None when missing, empty or an unfilled placeholder."""
    value = (value or "").strip()
    if not value or is_placeholder(value):
        return None
    return value


def salt_file(db_url: str) -> Path:
    """Where the salt is kept: beside a SQLite file, else in the working directory."""
    url = make_url(db_url)
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
        return Path(url.database + ".salt")
    return Path.cwd() / "ida_study.salt"


def load_salt(db_url: str, create: bool = True) -> bytes:
    """The study's salt (``IDA_STUDY_SALT``, or the salt file, created with a random salt if
    ``create``). Raises FileNotFoundError when there is none and ``create`` is false."""
    env = os.environ.get("IDA_STUDY_SALT")
    if env:
        return env.encode()
    path = salt_file(db_url)
    if path.exists():
        text = path.read_text().strip()
        if text:
            return text.encode()
    if not create:
        raise FileNotFoundError(f"no salt file at {path} (it is created beside the database when the server starts; "
                                "or set IDA_STUDY_SALT)")
    text = secrets.token_hex(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text + "\n")
    return text.encode()


def pseudonym(salt: bytes, value: str | None) -> str | None:
    """The salted hash of a recruiting-site id (32 hex digits), or None for None."""
    if value is None:
        return None
    return hmac.new(salt, value.encode("utf-8"), hashlib.sha256).hexdigest()[:32]


def _count(session: Session, table, where) -> int:
    return int(session.scalar(select(func.count()).select_from(table).where(where)) or 0)


def delete_participant_data(session: Session, p: Participant, by: str, reason: str | None = None) -> dict[str, int]:
    """Delete everything ``p`` produced (steps, episodes, blocks, answers, page visits, transitions,
    connections, display stalls, quality signals) and their personal fields; the participant row stays, stripped,
    with status ``withdrawn`` (by the participant) or ``deleted`` (by the admin). Writes the audit
    row; returns the rows deleted per table. The caller commits."""
    episodes = select(Episode.id).where(Episode.participant_id == p.id)
    rows: dict[str, int] = {"steps": _count(session, Step, Step.episode_id.in_(episodes))}
    session.execute(delete(Step).where(Step.episode_id.in_(episodes)))
    # display stalls first: they refer to episodes and connections
    for name, table in (("display_stalls", DisplayStall), ("episodes", Episode), ("blocks", Block), ("answers", Answer), ("page_visits", PageVisit),
                        ("transitions", Transition), ("connections", Connection), ("quality_events", QualityEvent)):
        where = table.participant_id == p.id
        rows[name] = _count(session, table, where)
        session.execute(delete(table).where(where))
    p.external_id = p.external_id_hash = p.study_id = p.session_id = None
    p.user_agent = None
    p.device = None
    p.screened_reason = None
    p.draft = None
    p.excluded_reason = None
    p.completion_code = None
    p.status = "withdrawn" if by == "participant" else "deleted"
    p.state = p.status
    session.add(DataDeletion(participant_id=p.id, by=by, reason=(reason or None) and reason[:2000], rows=rows))
    session.flush()
    return rows
