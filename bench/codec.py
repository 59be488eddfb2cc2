"""Codec micro-benchmark: encode/decode time and bytes of a 200-step episode with two 84x84
cameras (low-dim keys, actions, flat sim states), as one EpisodeChunk and as 50-step chunks.

Compared against: plain msgpack of the same arrays as raw bytes (the floor of any msgpack codec).
Also times one small control message (a ``Tag``) and a 10,000-row ``EpisodeList`` page, where
the per-decode overhead of the size checks shows.
Run: ``.venv/bin/python bench/codec.py [--steps 200] [--repeat 20]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import msgpack
import numpy as np

from bus import codec
from bus.messages import (
    EpisodeChunk,
    EpisodeList,
    EpisodeMeta,
    EpisodeRow,
    InitialState,
    StepBlock,
    Tag,
)


def episode_block(n: int, rng: np.random.Generator) -> StepBlock:
    return StepBlock(
        t_ns=np.arange(n, dtype=np.int64) * 50_000_000,
        actions=rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        obs={
            "agentview_image": rng.integers(0, 255, (n, 84, 84, 3), dtype=np.uint8),
            "robot0_eye_in_hand_image": rng.integers(0, 255, (n, 84, 84, 3), dtype=np.uint8),
            "robot0_eef_pos": rng.normal(size=(n, 3)),
            "robot0_eef_quat": rng.normal(size=(n, 4)),
            "robot0_gripper_qpos": rng.normal(size=(n, 2)),
            "object": rng.normal(size=(n, 10)),
        },
        states=rng.normal(size=(n, 71)),
        rewards=np.zeros(n),
    )


def timed(fn, repeat: int) -> tuple[float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, min(times) * 1e3


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeat", type=int, default=20)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    block = episode_block(args.steps, rng)
    meta = EpisodeMeta(
        episode_id="bench", task="Lift", cell="c0", source="human", n_steps=args.steps
    )
    init = InitialState(task="Lift", flat_state=rng.normal(size=71), model_xml="x" * 100_000)
    chunk = EpisodeChunk(
        episode_id="bench", seq=0, final=True, steps=block, meta=meta, initial_state=init
    )
    data = codec.encode(chunk)
    enc = timed(lambda: codec.encode(chunk), args.repeat)
    dec = timed(lambda: codec.decode(data, EpisodeChunk), args.repeat)
    raw = {k: v.tobytes() for k, v in block.obs.items()}
    base_enc = timed(lambda: msgpack.packb(raw), args.repeat)
    packed = msgpack.packb(raw)
    base_dec = timed(lambda: msgpack.unpackb(packed), args.repeat)
    raw_bytes = (
        sum(v.nbytes for v in block.obs.values()) + block.actions.nbytes + block.states.nbytes
    )
    print(
        f"machine: {platform.machine()} {platform.processor() or ''} "
        f"python {platform.python_version()}"
    )
    print(f"episode: {args.steps} steps, 2 cameras 84x84x3, raw arrays {raw_bytes / 1e6:.2f} MB")
    print(
        f"one chunk:   {len(data) / 1e6:.2f} MB on the wire; "
        f"encode {enc[0]:.2f} ms (min {enc[1]:.2f}), "
        f"decode {dec[0]:.2f} ms (min {dec[1]:.2f})"
    )
    sizes, e_ms, d_ms = [], 0.0, 0.0
    for s in range(0, args.steps, 50):
        part = StepBlock(
            t_ns=block.t_ns[s : s + 50],
            actions=block.actions[s : s + 50],
            obs={k: v[s : s + 50] for k, v in block.obs.items()},
            states=block.states[s : s + 50],
        )
        c = EpisodeChunk(episode_id="bench", seq=s // 50, final=False, steps=part)
        b = codec.encode(c)
        sizes.append(len(b))
        e_ms += timed(lambda: codec.encode(c), args.repeat)[0]  # noqa: B023
        d_ms += timed(lambda: codec.decode(b, EpisodeChunk), args.repeat)[0]  # noqa: B023
    print(
        f"50-step chunks: {len(sizes)} x ~{statistics.mean(sizes) / 1e6:.2f} MB; "
        f"total encode {e_ms:.2f} ms, "
        f"decode {d_ms:.2f} ms"
    )
    print(
        f"baseline (plain msgpack of the image bytes): encode {base_enc[0]:.2f} ms, "
        f"decode {base_dec[0]:.2f} ms"
    )

    small_timings(max(args.repeat, 200))


def small_timings(repeat: int) -> None:
    tag = Tag(episode_id="c0-ep-1", label="success", score=0.9, detector="env", reason="ok")
    tag_b = codec.encode(tag)
    t_us = timed(lambda: codec.decode(tag_b, Tag), repeat)[0] * 1e3
    row = EpisodeRow("c0-ep-1", "Lift", "c0", "autonomous", 0, "v1", 200, True, 3, 1, 10, "0" * 64)
    page = EpisodeList(rows=(row,) * 10_000, total=10_000)
    page_b = codec.encode(page)
    p_ms = timed(lambda: codec.decode(page_b, EpisodeList), max(3, repeat // 40))[0]
    print(
        f"small: Tag ({len(tag_b)} B) decode {t_us:.1f} us; EpisodeList of 10,000 rows "
        f"({len(page_b) / 1e6:.2f} MB) decode {p_ms:.1f} ms"
    )


if __name__ == "__main__":
    main()
