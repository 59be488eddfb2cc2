"""Re-simulating imported demonstrations: observations and end-of-episode success from states.

A robomimic demo holds the flat MuJoCo state before every action (``states``) and the model XML
of its initial state (``model_file``). Two ways give observations back:

* ``replay``: restore the initial state (``states[0]`` + ``model_file``, plus the integration
  state when the file has one) and step the recorded actions, reading ``get_obs()`` before each.
  For episodes recorded by autoil this reproduces the recorded states and observations bit for
  bit. The replayed states are compared with the recorded ones (max abs deviation).
* ``states``: put every recorded state into the simulator (``set_state_from_flattened`` +
  ``forward`` + observables refreshed, through a deterministic soft reset of the cell) and read
  ``get_obs()``: robomimic's ``dataset_states_to_obs`` way. It never drifts, but it is NOT what
  the cell observed online: robosuite samples observables at some physics substep inside each
  control period (and with ``lite_physics`` kinematics lag one substep), not at the state
  recorded before the next action, so low-dim values differ by up to ~1e-3 (joint accelerations
  by much more) from online observations.

``auto`` replays and falls back to ``states`` once the replay deviates from the recorded states
by more than ``tol`` (demos collected with another robosuite/MuJoCo version or other controller
gains). Success is ``env_success()`` after the last action: at the end of the replay, or (states
mode) after stepping the last action from the last recorded state.
"""

from __future__ import annotations

import dataclasses
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Literal

import numpy as np

from actors.sim.initial_state import InitialState
from actors.sim.robosuite_cell import RobosuiteCell

ObsFrom = Literal["auto", "replay", "states"]
OBS_FROM: tuple[str, ...] = ("auto", "replay", "states")
_NO_TIME = np.zeros(1, dtype=np.int64)


@dataclass(frozen=True)
class Resim:
    """What re-simulating one demo gave."""

    obs: dict[str, np.ndarray] | None
    """key -> (N, ...) as ``get_obs`` returns them; None when not asked for."""
    env_success: bool
    mode: str
    """``replay`` or ``states``: how the observations/success were obtained."""
    deviation: float
    """Max abs difference replayed vs recorded states over the replayed steps (inf: not run)."""


def localise_model_xml(cell: RobosuiteCell, xml: str) -> str:
    """``xml`` unchanged when every mesh/texture file it names exists here; otherwise with the
    robosuite asset paths rewritten to this install (robosuite's ``edit_model_xml``)."""
    try:
        asset = ET.fromstring(xml).find("asset")
    except ET.ParseError as exc:
        raise ValueError(f"model_file is not XML: {exc}") from exc
    files = [] if asset is None else [e.get("file") for e in asset.iter() if e.get("file")]
    if all(os.path.exists(f) for f in files):
        return xml
    return str(cell.env.edit_model_xml(xml))


def _stack(frames: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def _replay(
    cell: RobosuiteCell,
    init: InitialState,
    states: np.ndarray,
    actions: np.ndarray,
    want_obs: bool,
    give_up_above: float,
) -> tuple[Resim | None, float]:
    """Replay from ``init``; (result, deviation), result None once deviation > give_up_above."""
    cell.reset(init)
    frames, dev = [], 0.0
    for i in range(len(actions)):
        if want_obs:
            frames.append(cell.get_obs())
        dev = max(dev, float(np.max(np.abs(cell.sim_state() - states[i]))))
        if dev > give_up_above:
            return None, dev
        cell.exec_actions(np.asarray(actions[i : i + 1], dtype=np.float64), _NO_TIME)
    obs = _stack(frames) if want_obs else None
    return Resim(obs, cell.env_success(), "replay", dev), dev


def _from_states(
    cell: RobosuiteCell,
    init: InitialState,
    states: np.ndarray,
    actions: np.ndarray,
    want_obs: bool,
    deviation: float,
) -> Resim:
    """Observations of each recorded state; success after the last action from the last state."""
    frames = []
    for i in range(len(actions)) if want_obs else [len(actions) - 1]:
        extra = {} if i == 0 else {"integration_state": None}
        frames.append(cell.reset(dataclasses.replace(init, flat_state=states[i], **extra)))
    cell.exec_actions(np.asarray(actions[-1:], dtype=np.float64), _NO_TIME)
    return Resim(_stack(frames) if want_obs else None, cell.env_success(), "states", deviation)


def resimulate(
    cell: RobosuiteCell,
    init: InitialState,
    states: np.ndarray,
    actions: np.ndarray,
    *,
    want_obs: bool,
    obs_from: ObsFrom = "auto",
    tol: float = 1e-6,
) -> Resim:
    """Observations (when ``want_obs``) and end success of one demo (see module docstring).

    ``states`` (N, S) float64, ``actions`` (N, Da), N >= 1; ``cell`` must allow N steps
    (horizon). ``init.model_xml`` comes from the file the operator imports and is loaded with
    MuJoCo when it is not the cell's model (``RobosuiteCell.load_trusted_model_xml``). Blocks for
    one restore (ms to ~2 s, a model reload when the XML differs) plus N env steps (``replay``)
    or N soft resets (``states``). Raises ValueError on shape mismatches.
    """
    if obs_from not in OBS_FROM:
        raise ValueError(f"obs_from must be one of {OBS_FROM}")
    if actions.shape[1] != cell.action_dim:
        raise ValueError(
            f"actions have {actions.shape[1]} dims, the {cell.config.task} cell "
            f"takes {cell.action_dim}"
        )
    if not cell.has_model(init.model_xml):  # the operator's own file, never a stored state's
        cell.load_trusted_model_xml(init.model_xml)
    deviation = math.inf
    if obs_from != "states":
        give_up = tol if obs_from == "auto" else math.inf
        result, deviation = _replay(cell, init, states, actions, want_obs, give_up)
        if result is not None:
            return result
    return _from_states(cell, init, states, actions, want_obs, deviation)
