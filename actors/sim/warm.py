"""Compile robosuite's numba kernels once, at install: ``python -m actors.sim.warm``.

robosuite jit-compiles its controller kernels (``robosuite/utils/control_utils.py`` and
``transform_utils.py``) on first call and caches them beside the source. Without that cache every
simulator process compiles them again until one has written it: measured here, a fresh process's
first Lift steps took 21.7 CPU-s with no cache and 0.2 s with it (docs/testing.md, fifth round).
``make setup`` runs this once, so the first cells of a test run or a recipe start warm. It steps
the cell the way autoil's actors do (same controller, same dtypes), so the signatures it compiles
are the ones they call.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main() -> int:
    from actors.sim.robosuite_cell import SimCellConfig, make_env

    start = time.process_time()
    env = make_env(SimCellConfig(horizon=5))
    env.reset()
    low, high = env.action_spec
    env.step(np.zeros_like(low))
    env.close()
    print(
        f"robosuite's numba kernels compiled and cached in {time.process_time() - start:.1f} CPU-s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
