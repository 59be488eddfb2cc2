"""The Ingestor with encoder threads (``encoders`` > 0) commits exactly what it commits without.

Chunks of several episodes arrive interleaved and out of order from several threads at once (as
from the store's ingest workers); every committed file must equal ``episode_bytes`` of its
episode, and a block that does not concatenate must still reject its episode at the commit.
"""

from __future__ import annotations

import dataclasses
import random
import threading
from pathlib import Path

import numpy as np
import pytest

from bus.keys import Keys
from episodes.format import episode_bytes
from episodes.store_client import episode_chunks
from episodes.synthetic import synthetic_episode
from replay_store.config import Layout, StoreConfig
from replay_store.index import Index
from replay_store.ingest import Ingestor

KEYS = Keys()


def ingest_all(ing: Ingestor, chunks: list, threads: int) -> dict[str, list]:
    """Hand ``chunks`` to ``threads`` threads at once; every ack per episode id."""
    acks: dict[str, list] = {}
    lock = threading.Lock()
    parts = [chunks[i::threads] for i in range(threads)]

    def run(part: list) -> None:
        for chunk in part:
            ack = ing.handle(KEYS.ingest("cell-0", chunk.episode_id, chunk.seq), chunk)
            with lock:
                acks.setdefault(chunk.episode_id, []).append(ack)

    workers = [threading.Thread(target=run, args=(p,)) for p in parts]
    for w in workers:
        w.start()
    for w in workers:
        w.join(60)
    return acks


@pytest.mark.parametrize("encoders", [0, 2])
def test_committed_files_equal_episode_bytes(tmp_path: Path, encoders: int) -> None:
    layout = Layout(tmp_path)
    layout.make_dirs()
    episodes = [
        synthetic_episode(f"ep-{i}", 40 + 7 * i, seed=i, images=("cam",), image_hw=(16, 16))
        for i in range(6)
    ]
    rng = random.Random(encoders)
    chunks = [c for ep in episodes for c in episode_chunks(ep, 9)]
    rng.shuffle(chunks)
    finals = [c for c in chunks if c.final]
    chunks = [c for c in chunks if not c.final] + finals  # the final last: one commit each
    with Index(layout.index_path) as index:
        ing = Ingestor(
            StoreConfig(root=str(tmp_path)),
            KEYS,
            index,
            lambda _m: None,
            lambda *a: None,
            encoders=encoders,
        )
        try:
            acks = ingest_all(ing, chunks, threads=3)
        finally:
            ing.close()
        for ep in episodes:
            statuses = [a.status for a in acks[ep.meta.episode_id]]
            assert statuses.count("committed") == 1, statuses
            path = layout.episode(ep.meta.task, ep.meta.episode_id)
            assert path.read_bytes() == episode_bytes(ep)
        assert ing.stats()["pending"] == 0


def test_a_block_that_does_not_concatenate_rejects_its_episode(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    layout.make_dirs()
    ep = synthetic_episode("ep-bad", 30, seed=3)
    chunks = episode_chunks(ep, 10)
    steps = chunks[1].steps
    obs = {
        k: np.zeros((v.shape[0], v.shape[1] + 1), v.dtype) if v.ndim == 2 else v
        for k, v in steps.obs.items()
    }
    chunks[1] = dataclasses.replace(chunks[1], steps=dataclasses.replace(steps, obs=obs))
    with Index(layout.index_path) as index:
        ing = Ingestor(
            StoreConfig(root=str(tmp_path)),
            KEYS,
            index,
            lambda _m: None,
            lambda *a: None,
            encoders=2,
        )
        try:
            acks = [ing.handle(KEYS.ingest("cell-0", c.episode_id, c.seq), c) for c in chunks]
        finally:
            ing.close()
        assert [a.status for a in acks[:2]] == ["stored", "stored"]
        assert acks[2].status == "rejected" and "does not assemble" in acks[2].reason
        assert "block 1" in acks[2].reason
        assert index.episode("ep-bad") is None
