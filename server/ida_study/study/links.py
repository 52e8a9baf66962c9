"""Links handed to participants and enrolment through them.

An *open* link serves many participants; each brings a recruiting-site id in a URL parameter
(the protocol's ``participant_id_param``, e.g. ``PROLIFIC_PID``), and the same id always returns
the same participant. A *single-use* link enrols exactly one participant; opening it again
returns that participant. Tokens are unguessable (``secrets``).
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from ida_study.app.models import Link, Participant, ProtocolVersion
from ida_study.study import journey
from ida_study.study.assignment import assign
from ida_study.study.protocol import Protocol, protocol_from_snapshot


def new_token(nbytes: int = 16) -> str:
    """An unguessable URL-safe token."""
    return secrets.token_urlsafe(nbytes)


def open_link_for(session: Session, version: ProtocolVersion) -> Link:
    """The open link of ``version``'s protocol (by name), created on first use."""
    stmt = (
        select(Link)
        .join(ProtocolVersion, Link.protocol_version_id == ProtocolVersion.id)
        .where(Link.kind == "open", ProtocolVersion.name == version.name)
        .order_by(Link.id)
        .limit(1)
    )
    link = session.scalars(stmt).first()
    if link is None:
        link = Link(token=new_token(), kind="open", protocol_version_id=version.id, note="open link")
        session.add(link)
        session.flush()
    return link


def create_single_links(session: Session, version: ProtocolVersion, n: int, note: str | None = None) -> list[Link]:
    """``n`` new single-use links for ``version``'s protocol."""
    if not 1 <= n <= 1000:
        raise ValueError(f"number of links must be 1..1000, got {n}")
    links = [Link(token=new_token(), kind="single", protocol_version_id=version.id, note=note) for _ in range(n)]
    session.add_all(links)
    session.flush()
    return links


def link_path(link: Link, protocol: Protocol) -> str:
    """The link's path to hand out; open links show where the recruiting site puts its id."""
    path = f"/s/{link.token}"
    if link.kind == "open" and protocol.participant_id_param:
        param = protocol.participant_id_param
        path += f"?{param}={{{{%{param}%}}}}"  # Prolific's placeholder syntax, e.g. {{%PROLIFIC_PID%}}
    return path


def _version_for(session: Session, link: Link, current: ProtocolVersion | None) -> ProtocolVersion:
    # New participants enrol under the version the server runs now when the link belongs to the
    # same study; the participant then keeps that version whatever happens to the file later.
    own = session.get(ProtocolVersion, link.protocol_version_id)
    assert own is not None
    if current is not None and current.name == own.name:
        return current
    return own


def enrol(
    session: Session,
    link: Link,
    external_id: str | None,
    user_agent: str | None,
    stale_after_s: float,
    current: ProtocolVersion | None = None,
) -> tuple[Participant, bool]:
    """The participant this link visit belongs to, created (and assigned) if new; returns (p, created).

    Raises JourneyError(BAD_LINK) when the protocol requires a recruiting-site id and none was given,
    and JourneyError(NOT_RUNNING) for a newcomer on a link of a study this server no longer runs.
    """
    if link.kind == "single":
        existing = session.scalars(
            select(Participant).where(Participant.link_id == link.id).order_by(Participant.id).limit(1)
        ).first()
        if existing is not None:
            return existing, False
    external_id = (external_id or "").strip() or None
    if external_id is not None and len(external_id) > 200:
        raise journey.JourneyError(journey.ErrorKind.BAD_LINK, "the participant id in the link is longer than 200 characters")
    own = session.get(ProtocolVersion, link.protocol_version_id)
    assert own is not None
    if link.kind == "open" and external_id is not None:
        stmt = (
            select(Participant)
            .join(ProtocolVersion, Participant.protocol_version_id == ProtocolVersion.id)
            .where(Participant.external_id == external_id, ProtocolVersion.name == own.name)
            .order_by(Participant.id)
            .limit(1)
        )
        existing = session.scalars(stmt).first()
        if existing is not None:
            return existing, False
    version = _version_for(session, link, current)
    if current is not None and version.name != current.name:
        # A link of another study: its participants may finish, but nobody new joins it here.
        raise journey.JourneyError(
            journey.ErrorKind.NOT_RUNNING, f"This link belongs to the study '{version.name}', which is not running on this server."
        )
    protocol = protocol_from_snapshot(version.snapshot)
    if link.kind == "open" and external_id is None and protocol.require_participant_id:
        raise journey.JourneyError(
            journey.ErrorKind.BAD_LINK,
            f"This study link must be opened from the recruiting site: the "
            f"'{protocol.participant_id_param}' parameter is missing from the address.",
        )
    a = assign(session, protocol, stale_after_s)
    p = Participant(
        token=new_token(),
        external_id=external_id,
        link_id=link.id,
        protocol_version_id=version.id,
        order_index=a.order_index,
        condition_order=a.condition_order,
        seed=a.seed,
        state=journey.CONSENT,
        block_index=0,
        status="active",
        user_agent=(user_agent or "")[:500] or None,
    )
    p.protocol_version = version
    session.add(p)
    journey.enter(session, p)
    if link.kind == "single":
        link.used_at = datetime.now(UTC)
    return p, True
