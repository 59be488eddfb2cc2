"""Write a small dataset with lerobot's own ``LeRobotDataset.create`` (run by a Python that has
lerobot), as another lab's pipeline would, for ``autoil episodes import --format lerobot``.

    $AUTOIL_LEROBOT_PYTHON tests/episodes/lerobot_writer_check.py OUT

Two Lift-shaped episodes (action 7, observation.state 9, an 84x84 agentview video); prints one
JSON line with what it wrote (the first frame's action per episode) for the test to compare.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

FEATURES = {
    "action": {"dtype": "float32", "shape": (7,), "names": None},
    "observation.state": {"dtype": "float32", "shape": (9,), "names": None},
    "observation.images.agentview": {
        "dtype": "video",
        "shape": (84, 84, 3),
        "names": ["height", "width", "channels"],
    },
}


def main(out: str) -> None:
    ds = LeRobotDataset.create(
        "lab/lift", fps=20, features=FEATURES, root=Path(out), robot_type="panda", use_videos=True
    )
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:84, 0:84]
    firsts = []
    for ep in range(2):
        n = 15 + 5 * ep
        actions = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
        firsts.append(actions[0].tolist())
        for t in range(n):
            img = np.stack(
                [(x * 3 + 5 * t) % 256, (y * 3 + 40 * ep) % 256, np.full_like(x, 100)], -1
            ).astype(np.uint8)
            ds.add_frame(
                {
                    "action": actions[t],
                    "observation.state": rng.standard_normal(9).astype(np.float32),
                    "observation.images.agentview": img,
                    "task": "lift the cube",
                }
            )
        ds.save_episode()
    ds.finalize()
    print(json.dumps({"episodes": 2, "first_actions": firsts}))


if __name__ == "__main__":
    main(sys.argv[1])
