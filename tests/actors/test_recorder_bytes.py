"""The recorder cuts a chunk early where large observations would take it past what a receiver
accepts (``bus.messages.episode.CHUNK_BYTES``; issue 39), so a legitimate actor never sends a
chunk the store refuses."""

from __future__ import annotations

import numpy as np
import pytest

from actors.recorder import STEP_OVERHEAD_BYTES, ChunkPipe, EpisodeRecorder
from bus import codec
from bus.messages import EpisodeChunk, EpisodeMeta


class ListSink:
    def __init__(self) -> None:
        self.chunks: list[EpisodeChunk] = []

    def put(self, chunk: EpisodeChunk) -> None:
        self.chunks.append(chunk)


def test_chunks_are_cut_by_bytes_before_steps() -> None:
    sink = ListSink()
    pipe = ChunkPipe(sink)
    limit = STEP_OVERHEAD_BYTES + 1_000_000
    rec = EpisodeRecorder(pipe, chunk_steps=50, chunk_bytes=limit)
    frame = np.zeros((240, 320, 3), np.uint8)  # 230 kB: four steps fit a chunk, not five
    rec.begin("c0-e1")
    for i in range(10):
        rec.add(i, {"cam": frame}, np.zeros(7))
    rec.finish(EpisodeMeta("c0-e1", "Lift", "c0", "human", 10), None)
    pipe.close()
    assert [c.steps.n_steps for c in sink.chunks] == [4, 4, 2]
    for c in sink.chunks:
        assert sum(a.nbytes for a in c.steps.obs.values()) <= limit
        assert len(codec.encode(c)) <= EpisodeChunk.MAX_BYTES


def test_one_step_larger_than_a_chunk_is_an_error() -> None:
    pipe = ChunkPipe(ListSink())
    rec = EpisodeRecorder(pipe, chunk_bytes=STEP_OVERHEAD_BYTES + 1000)
    rec.begin("c0-e1")
    with pytest.raises(ValueError, match="does not fit a chunk"):
        rec.add(0, {"cam": np.zeros(2000, np.uint8)}, np.zeros(7))
    pipe.close()
    with pytest.raises(ValueError, match="chunk_bytes"):
        EpisodeRecorder(pipe, chunk_bytes=10**12)
