"""Replay recorded actions from a captured initial state, to check an episode's recorded states.

Convention (matching what a recorder stores per step): ``states[i]`` is the flat sim state BEFORE
action ``i`` is applied, so ``states[0]`` is the initial state; ``replay`` also returns the state
after the last action, as row N. A recorder's (N, S) states compare with ``replay(...)[:N]``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from actors.sim.initial_state import InitialState
from actors.sim.robosuite_cell import RobosuiteCell, SimCellConfig


def replay_in_cell(
    cell: RobosuiteCell, initial_state: InitialState, actions: np.ndarray
) -> np.ndarray:
    """Restore ``initial_state`` in ``cell`` and step ``actions`` (N,Da); returns (N+1, S) float64.

    Blocks for the restore (ms to ~2 s) plus N env steps. Raises ValueError on a shape mismatch.
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != cell.action_dim:
        raise ValueError(f"actions shape {actions.shape}, expected (N, {cell.action_dim})")
    cell.reset(initial_state)
    states = [cell.sim_state()]
    no_time = np.zeros(1, dtype=np.int64)
    for action in actions:
        cell.exec_actions(action[None], no_time)
        states.append(cell.sim_state())
    return np.stack(states)


def replay(
    cell_config: SimCellConfig, initial_state: InitialState, actions: np.ndarray
) -> np.ndarray:
    """Replay in a fresh cell built from ``cell_config`` (closed afterwards); (N+1, S) float64.

    The horizon is raised to N if needed so any recorded episode replays in full.
    """
    n = int(np.shape(actions)[0])
    if cell_config.resolved_horizon < n:
        cell_config = dataclasses.replace(cell_config, horizon=n)
    cell = RobosuiteCell(cell_config)
    try:
        return replay_in_cell(cell, initial_state, actions)
    finally:
        cell.close()


def max_deviation(a: np.ndarray, b: np.ndarray) -> float:
    """Max absolute difference of two (N, S) state arrays over their common first rows.

    Lengths may differ by one (N recorded rows vs replay's N+1); raises ValueError when the
    widths differ or the lengths differ by more.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"state arrays {a.shape} and {b.shape} are not comparable")
    if abs(len(a) - len(b)) > 1:
        raise ValueError(f"state arrays have {len(a)} and {len(b)} rows")
    n = min(len(a), len(b))
    if n == 0:
        return 0.0
    return float(np.max(np.abs(a[:n] - b[:n])))
