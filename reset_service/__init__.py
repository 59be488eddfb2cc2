"""The reset service: owns each cell's initial-state distribution and reset primitives, and
sequences episode -> tag -> reset -> next episode per cell, escalating to people when a reset fails.

* :mod:`reset_service.cell_fsm` — the per-cell state machine (pure, no bus);
* :mod:`reset_service.distributions` — rho_0 (seeded draws), explicit states, variants;
* :mod:`reset_service.service` — ``autoil reset``; :mod:`reset_service.operator_cmd` —
  ``autoil operator``;
* :mod:`reset_service.accounting` — reset time, failures, operator interventions per cell.

The primitives run on the cell through the actor (:mod:`actors.reset_exec`).
"""
