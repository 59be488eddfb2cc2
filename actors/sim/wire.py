"""Conversions between the simulator's ``InitialState`` and the bus message of the same name."""

from __future__ import annotations

import types

import numpy as np

from actors.sim.initial_state import InitialState
from bus import messages as m

INTEGRATION = "integration_state"


def to_wire(state: InitialState) -> m.InitialState:
    """The bus form: the integration state travels in ``extra``."""
    extra = (
        {} if state.integration_state is None else {INTEGRATION: np.array(state.integration_state)}
    )
    return m.InitialState(
        task=state.task,
        flat_state=np.array(state.flat_state),
        model_xml=state.model_xml,
        seed=state.seed,
        extra=types.MappingProxyType(extra),
    )


def from_wire(msg: m.InitialState) -> InitialState:
    """The simulator form; raises ValueError on an unknown ``extra`` entry (never ignored)."""
    unknown = set(msg.extra) - {INTEGRATION}
    if unknown:
        raise ValueError(f"initial state carries unknown entries {sorted(unknown)}")
    integ = msg.extra.get(INTEGRATION)
    return InitialState(
        task=msg.task,
        flat_state=np.asarray(msg.flat_state, dtype=np.float64),
        model_xml=msg.model_xml,
        seed=msg.seed,
        integration_state=None if integ is None else np.asarray(integ, dtype=np.float64),
    )
