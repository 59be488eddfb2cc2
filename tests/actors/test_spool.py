"""Spool: durable chunks that survive a restart, idempotent appends, a loud and clean SpoolFull."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from actors.spool import Spool, SpoolFull, SpoolLocked
from bus import codec
from bus.errors import InvalidId
from bus.messages import EpisodeChunk, EpisodeMeta, InitialState, StepBlock
from episodes.chunks import split_episode as make_chunks


def episode(episode_id: str, n_steps: int = 12, chunk_steps: int = 5) -> list[EpisodeChunk]:
    """A small real episode split into chunks (seq 0..k, the last final)."""
    rng = np.random.default_rng(abs(hash(episode_id)) % 2**32)
    steps = StepBlock(
        t_ns=np.arange(n_steps, dtype=np.int64) * 50_000_000,
        actions=rng.standard_normal((n_steps, 7)).astype(np.float32),
        obs={"robot0_eef_pos": rng.standard_normal((n_steps, 3))},
        states=rng.standard_normal((n_steps, 4)),
    )
    meta = EpisodeMeta(
        episode_id=episode_id, task="Lift", cell="cell-0", source="autonomous", n_steps=n_steps
    )
    init = InitialState(task="Lift", flat_state=np.zeros(4))
    return make_chunks(meta, steps, init, chunk_steps=chunk_steps)


def files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_restart_recovers_sealed_episodes_in_order(tmp_path: Path) -> None:
    eps = {name: episode(name) for name in ("ep-b", "ep-a", "ep-open")}
    with Spool(tmp_path) as spool:
        spool.append_episode(eps["ep-b"])
        spool.append_episode(eps["ep-a"])
        for c in eps["ep-open"][:-1]:  # the actor "crashes" mid-episode
            spool.append(c)
        size = spool.size_bytes()
        assert spool.pending() == ["ep-b", "ep-a"]
        assert spool.stats()["unsealed_episodes"] == 1
    partial = tmp_path / "episodes" / "ep-a" / ".000009.chunk.123.tmp"
    partial.write_bytes(b"torn write")

    with Spool(tmp_path) as spool:  # the restart
        assert spool.pending() == ["ep-b", "ep-a"]  # oldest seal first, across the restart
        assert not partial.exists()
        for name in ("ep-b", "ep-a"):
            assert spool.chunks(name) == [(c.seq, codec.encode(c)) for c in eps[name]]
            assert codec.decode(spool.chunks(name)[-1][1], EpisodeChunk).final
        assert (tmp_path / "orphaned" / "ep-open").is_dir()  # kept for a person, not sent
        st = spool.stats()
        assert st["orphaned_episodes"] == 1 and st["pending_episodes"] == 2
        sealed_bytes = sum(len(b) for n in ("ep-a", "ep-b") for _, b in spool.chunks(n))
        assert spool.size_bytes() == sealed_bytes < size
        spool.mark_committed("ep-b")
        assert spool.pending() == ["ep-a"]
        assert not (tmp_path / "episodes" / "ep-b").exists()
        dest = spool.mark_rejected("ep-a", "unknown task")
        assert (dest / "reason.txt").read_text() == "unknown task"
        assert spool.pending() == [] and spool.size_bytes() == 0
    with Spool(tmp_path) as spool:
        assert spool.pending() == [] and spool.stats()["rejected_episodes"] == 1


def test_append_is_idempotent_and_contradictions_fail(tmp_path: Path) -> None:
    chunks = episode("ep-1")
    with Spool(tmp_path) as spool:
        spool.append_episode(chunks)
        before = (spool.size_bytes(), files(tmp_path))
        spool.append_episode(chunks)  # a resubmission
        spool.append(chunks[0])
        spool.append(chunks[-1])
        assert (spool.size_bytes(), files(tmp_path)) == before
        other = episode("ep-1", n_steps=13)  # other content under the same seqs
        with pytest.raises(ValueError, match="other content"):
            spool.append(other[-1])
        late = EpisodeChunk(episode_id="ep-1", seq=7, final=False, steps=chunks[0].steps)
        with pytest.raises(ValueError, match="ended at seq"):
            spool.append(late)
        with pytest.raises(ValueError, match="before seqs"):
            spool.append(episode("ep-2")[-1])
        assert (spool.size_bytes(), files(tmp_path)) == before


def test_spool_full_is_clear_and_writes_nothing(tmp_path: Path) -> None:
    first, second = episode("ep-1"), episode("ep-2")
    one = sum(len(codec.encode(c)) for c in first)
    with Spool(tmp_path, max_bytes=int(one * 1.5)) as spool:
        spool.append_episode(first)
        before = files(tmp_path)
        with pytest.raises(SpoolFull) as err:
            spool.append_episode(second)
        msg = str(err.value)
        assert str(one) in msg and str(int(one * 1.5)) in msg
        assert "store" in msg and "--spool-max-bytes" in msg
        assert files(tmp_path) == before and spool.size_bytes() == one
        assert not (tmp_path / "episodes" / "ep-2").exists()
        spool.mark_committed("ep-1")
        spool.append_episode(second)  # room again once the store has committed
        assert spool.pending() == ["ep-2"]


def test_ids_are_checked_and_one_owner_per_directory(tmp_path: Path) -> None:
    with Spool(tmp_path) as spool:
        for bad in ("../etc", "a/b", ".."):
            with pytest.raises(InvalidId):
                spool.chunks(bad)
            with pytest.raises(InvalidId):
                spool.mark_committed(bad)
        with pytest.raises(SpoolLocked):
            Spool(tmp_path)
    Spool(tmp_path).close()  # released by close()
