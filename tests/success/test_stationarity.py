"""The stationarity monitor: an injected drop raises one alarm, recovery clears it."""

from __future__ import annotations

import numpy as np

from bus.messages import Tag
from success.config import StationarityConfig
from success.stationarity import StationarityMonitor, z_drop


def tags(
    rate: float,
    n: int,
    rng: np.random.Generator,
    cell: str = "cell-a",
    policy: str = "v1",
    start: int = 0,
) -> list[Tag]:
    return [
        Tag(
            episode_id=f"ep-{policy}-{start + i}",
            label="success" if rng.random() < rate else "failure",
            score=0.5,
            detector="env",
            cell=cell,
            policy_version=policy,
        )
        for i in range(n)
    ]


def feed(monitor: StationarityMonitor, batch: list[Tag]) -> list:
    return [a for t in batch for a in monitor.observe(t)]


def test_z_drop() -> None:
    assert z_drop(45, 50, 20, 50) > 5 and z_drop(20, 50, 45, 50) < -5
    assert z_drop(50, 50, 50, 50) == 0.0 and z_drop(0, 0, 3, 5) == 0.0


def test_injected_drop_raises_then_clears() -> None:
    rng = np.random.default_rng(0)
    monitor = StationarityMonitor(StationarityConfig())
    assert feed(monitor, tags(0.9, 50, rng)) == []  # the baseline window
    assert feed(monitor, tags(0.9, 40, rng, start=50)) == []  # steady: no alarm
    alarms = feed(monitor, tags(0.3, 40, rng, start=90))
    raised = [a for a in alarms if a.state == "raised"]
    assert {(a.scope, a.scope_id) for a in raised} == {("cell", "cell-a"), ("policy", "all")}
    assert all(a.z >= 2.33 and a.recent_rate < a.baseline_rate - 0.1 for a in raised)
    assert len(monitor.active_alarms()) == 2
    cleared = feed(monitor, tags(0.95, 60, rng, start=130))
    assert {a.state for a in cleared} == {"cleared"} and monitor.active_alarms() == []


def test_per_cell_and_per_policy_rates() -> None:
    rng = np.random.default_rng(1)
    monitor = StationarityMonitor(StationarityConfig(window=10, min_count=5))
    feed(monitor, tags(1.0, 12, rng, cell="cell-a") + tags(0.0, 4, rng, cell="cell-b", start=99))
    feed(monitor, tags(0.0, 3, rng, policy="v2"))  # a new policy version: its own streams
    rates = {(r.scope, r.scope_id, r.policy_version): r for r in monitor.rates()}
    assert rates[("cell", "cell-a", "v1")].rate == 1.0 and rates[("cell", "cell-a", "v1")].n == 10
    assert rates[("cell", "cell-b", "v1")].rate == 0.0
    assert rates[("policy", "all", "v1")].total == 16 and rates[("policy", "all", "v2")].n == 3
    error = Tag(episode_id="ep-x", label="error", score=0.0, detector="env", cell="cell-a")
    assert monitor.observe(error) == [] and monitor.rates() == list(rates.values())
