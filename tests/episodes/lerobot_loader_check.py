"""Load an exported dataset with lerobot's own ``LeRobotDataset`` (run by a Python that has
lerobot).

    AUTOIL_LEROBOT_PYTHON=/path/to/lerobot-venv/bin/python  # then: make test, or directly:
    $AUTOIL_LEROBOT_PYTHON tests/episodes/lerobot_loader_check.py DATASET

Reads every frame (videos decoded by lerobot, backend pyav), the stats and the per-episode
columns; prints one JSON line that tests/episodes/test_lerobot_roundtrip.py checks.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main(root: str) -> None:
    ds = LeRobotDataset("autoil/export", root=Path(root), video_backend="pyav")
    shapes, firsts = {}, []
    for i in range(len(ds)):  # every frame: a video frame lerobot cannot find raises here
        item = ds[i]
        shapes = {k: list(v.shape) for k, v in item.items() if hasattr(v, "shape")}
        if int(item["frame_index"]) == 0:  # what lerobot decoded, to compare with the source
            firsts.append(
                {
                    "action": item["action"].tolist(),
                    "image_means": {
                        k: float(v.float().mean())
                        for k, v in item.items()
                        if k.startswith("observation.images.")
                    },
                }
            )
    episodes = ds.meta.episodes
    small = (
        "autoil/episode_id",
        "autoil/source",
        "autoil/round",
        "autoil/label",
        "autoil/env_success",
        "autoil/seed",
    )  # the big ones (meta, initial state) are long
    columns = {c: list(episodes[c]) for c in episodes.column_names if c in small}
    print(
        json.dumps(
            {
                "num_episodes": ds.num_episodes,
                "num_frames": ds.num_frames,
                "frame_shapes": shapes,
                "stats_keys": sorted(ds.meta.stats),
                "first_frames": firsts,
                "columns": columns,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
