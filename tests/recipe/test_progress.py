"""The training progress line: its ETA counts down between the learner's telemetry points."""

import time

from autoil.recipe.stages import train_progress


def test_eta_does_not_grow_while_waiting_for_the_next_report():
    p = {"charts/step": 200.0, "losses/train": 0.25, "timing/samples_per_s": 180.0}
    p["_at"] = time.monotonic() - 20  # step 200 came 20 s ago, 100 s into the stage
    line = train_progress(p, 600, elapsed=120)
    assert line.startswith("step 200/600 loss 0.2500 180 samples/s") and line.endswith("ETA 180 s")
    p["_at"] -= 10  # 10 s later, still no new report
    assert train_progress(p, 600, elapsed=130).endswith("ETA 170 s")
    assert "fetching episodes" in train_progress({}, 600, elapsed=5)
