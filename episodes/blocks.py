"""Step blocks: concatenating the blocks of an episode's chunks into one."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np

from bus.errors import ValidationError
from bus.messages import StepBlock


def _signature(arr: np.ndarray[Any, Any] | None) -> tuple[str, tuple[int, ...]] | None:
    return None if arr is None else (arr.dtype.str, tuple(arr.shape[1:]))


def _check_same(blocks: Sequence[StepBlock]) -> None:
    first = blocks[0]
    keys = sorted(first.obs)
    for i, b in enumerate(blocks[1:], start=1):
        if sorted(b.obs) != keys:
            raise ValidationError(f"block {i} has observation keys {sorted(b.obs)}, block 0 {keys}")
        pairs: list[tuple[str, np.ndarray[Any, Any] | None, np.ndarray[Any, Any] | None]]
        pairs = [(f"obs[{k!r}]", first.obs[k], b.obs[k]) for k in keys]
        pairs += [
            ("actions", first.actions, b.actions),
            ("states", first.states, b.states),
            ("rewards", first.rewards, b.rewards),
        ]
        for what, a0, ai in pairs:
            if _signature(a0) != _signature(ai):
                raise ValidationError(
                    f"block {i} {what} is {_signature(ai)}, block 0 has {_signature(a0)}"
                )
        if b.t_ns.dtype != first.t_ns.dtype:
            raise ValidationError(f"block {i} t_ns dtype {b.t_ns.dtype} != {first.t_ns.dtype}")


def concat_blocks(blocks: Sequence[StepBlock]) -> StepBlock:
    """All steps of ``blocks`` in order, as one block (n = sum of the blocks' n).

    Every block must have the same observation keys, and each array the same dtype and per-step
    shape (and ``states``/``rewards`` present in all or none); otherwise ValidationError. One block
    is returned as is (no copy).
    """
    blocks = list(blocks)
    if not blocks:
        raise ValidationError("no step blocks to concatenate")
    if len(blocks) == 1:
        return blocks[0]
    _check_same(blocks)

    def cat(arrays: list[np.ndarray[Any, Any] | None]) -> np.ndarray[Any, Any] | None:
        # _check_same: the arrays are all None or all arrays
        arrs = cast("list[np.ndarray[Any, Any]]", arrays)
        return None if arrays[0] is None else np.concatenate(arrs, axis=0)

    return StepBlock(
        t_ns=np.concatenate([b.t_ns for b in blocks]),
        actions=np.concatenate([b.actions for b in blocks], axis=0),
        obs={k: np.concatenate([b.obs[k] for b in blocks], axis=0) for k in blocks[0].obs},
        states=cat([b.states for b in blocks]),
        rewards=cat([b.rewards for b in blocks]),
    )
