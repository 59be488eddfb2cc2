"""Paging the store's listing: the keyset cursor (``EpisodeQuery.after_*``) over a set that
shrinks while it is read (the untagged episodes while a success service tags them)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from bus.errors import MessageError, ValidationError
from bus.messages import EpisodeList, EpisodeQuery, Tag
from episodes.store_client import list_episodes, send_episode
from episodes.synthetic import synthetic_episode
from tests.conftest import wait_for


def commit(client, n: int, prefix: str = "pg") -> list[str]:
    """``n`` committed episodes; their ids in the listing's order."""
    for i in range(n):
        ep = synthetic_episode(f"{prefix}-{i}", 3, seed=i)
        assert send_episode(client, ep).status == "committed"
    return [r.episode_id for r in list_episodes(client, EpisodeQuery())]


def tag_and_wait(s, ids: list[str]) -> None:
    """Tag ``ids`` as another tagger would, and wait until the store recorded every tag."""
    for eid in ids:
        s.client.put(
            s.client.keys.tag(eid), Tag(episode_id=eid, label="success", score=1.0, detector="env")
        )
    wait_for(lambda: all(s.service.index.tags(e) for e in ids), 10, f"the tags of {ids}")


def test_listing_a_shrinking_untagged_set_skips_nothing(store_factory, monkeypatch) -> None:
    """Each page's episodes are tagged (and recorded) before the next page is asked for: with
    offset paging the tagged rows left the set and the next offset skipped as many."""
    s = store_factory()
    ids = commit(s.client, 7)
    real = s.client.query

    def query_then_tag(key, msg, expected, *args, **kwargs):
        reply = real(key, msg, expected, *args, **kwargs)
        if isinstance(reply, EpisodeList):
            tag_and_wait(s, [r.episode_id for r in reply.rows])
        return reply

    monkeypatch.setattr(s.client, "query", query_then_tag)
    rows = list_episodes(s.client, EpisodeQuery(label="untagged", limit=2))
    assert [r.episode_id for r in rows] == ids  # every one, once, in order
    monkeypatch.undo()
    assert list_episodes(s.client, EpisodeQuery(label="untagged")) == []


def after(q: EpisodeQuery, row) -> EpisodeQuery:
    return replace(q, after_unix_ns=row.committed_unix_ns, after_episode_id=row.episode_id)


def test_the_cursor_lists_the_rows_after_it(store_factory) -> None:
    s = store_factory()
    ids = commit(s.client, 5, "cur")
    key = s.client.keys.store_episodes("list")
    first = s.client.query(key, EpisodeQuery(limit=2), EpisodeList)
    assert [r.episode_id for r in first.rows] == ids[:2] and first.total == 5
    rest = s.client.query(key, after(EpisodeQuery(limit=2), first.rows[-1]), EpisodeList)
    assert [r.episode_id for r in rest.rows] == ids[2:4] and rest.total == 3  # after the cursor
    # an offset still works beside it (old callers), counted from the cursor
    q = EpisodeQuery(offset=1, limit=10)
    assert [r.episode_id for r in list_episodes(s.client, q)] == ids[1:]
    assert [r.episode_id for r in list_episodes(s.client, after(q, first.rows[0]))] == ids[2:]
    paged = EpisodeQuery(offset=1, limit=2)  # pages after the first follow the cursor
    assert [r.episode_id for r in list_episodes(s.client, paged)] == ids[1:]


def test_a_cursor_needs_both_halves() -> None:
    with pytest.raises(ValidationError, match="go together"):
        EpisodeQuery(after_unix_ns=5)
    with pytest.raises(ValidationError, match="go together"):
        EpisodeQuery(after_episode_id="ep-1")
    with pytest.raises(ValidationError):
        EpisodeQuery(after_unix_ns=-1, after_episode_id="ep-1")
    with pytest.raises(MessageError):  # InvalidId: no key-expression characters
        EpisodeQuery(after_unix_ns=1, after_episode_id="a/*")
