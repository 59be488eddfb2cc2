"""Which cells the reset service coordinates, and which messages it takes (issue 39).

A status or result counts only on its own cell's key (the router binds the key to the sender's
identity, never the body). With ``[reset] cells`` configured only those cells are coordinated;
with none, a cell whose actor holds its liveliness token ``alive/actor/CELL`` (on a secure fleet
only the cell's own identity can), up to ``max_cells``. A status that overtakes its cell's token
is parked (at most :data:`PARKED` cells) and replayed when the token appears.
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Callable, Container
from typing import Any

from bus import messages as m
from reset_service.config import ResetConfig

log = logging.getLogger("autoil.reset")
PARKED = 64


class CellAdmission:
    def __init__(self, cfg: ResetConfig, count_error: Callable[[str, str, str], None]):
        self.cfg, self.count_error = cfg, count_error
        self.live: set[str] = set()
        """Cells whose actor holds its liveliness token."""
        self.parked: collections.OrderedDict[str, m.CellStatus] = collections.OrderedDict()
        """The newest status of a cell not yet known live, oldest dropped past PARKED."""
        self.refused: collections.Counter[str] = collections.Counter()
        """Messages refused, by why: ``cell_mismatch``, ``unknown_cell``, ``max_cells``."""

    def on_own_key(self, key: str, msg: Any, key_of: Callable[[str], str]) -> bool:
        """Whether ``msg`` names the cell of the key it came on; a mismatch is refused and
        logged with both names."""
        if key == key_of(msg.cell):
            return True
        self.refused["cell_mismatch"] += 1
        self.count_error(  # logs the key's and the body's cell
            "cell_mismatch", key, f"{type(msg).__name__} naming cell {msg.cell!r} refused"
        )
        return False

    def admits(self, msg: m.CellStatus, coordinated: Container[str], n: int) -> bool:
        """Whether to coordinate the cell of a status (``coordinated``: the cells already
        coordinated, ``n`` of them)."""
        cell = msg.cell
        if cell in coordinated:
            return True
        if self.cfg.cells:
            self._refuse("unknown_cell", cell, "not in the reset service's cells")
            return False
        if cell not in self.live:
            self.parked[cell] = msg
            self.parked.move_to_end(cell)
            while len(self.parked) > PARKED:
                self.parked.popitem(last=False)
            return False
        if n >= self.cfg.max_cells:
            self._refuse("max_cells", cell, f"already coordinating max_cells={self.cfg.max_cells}")
            return False
        return True

    def up(self, cell: str) -> m.CellStatus | None:
        """The cell's token appeared: its parked status, if any, to handle now."""
        self.live.add(cell)
        if len(self.live) > 4 * self.cfg.max_cells:  # tokens of another fleet's size: bound
            self.live.pop()
        return self.parked.pop(cell, None)

    def gone(self, cell: str) -> None:
        self.live.discard(cell)

    def _refuse(self, why: str, cell: str, detail: str) -> None:
        self.refused[why] += 1
        if self.refused[why] <= 20 or self.refused[why] % 1000 == 0:  # a flood logs a little
            log.warning(
                "refused a status of cell %r: %s (%d so far)", cell, detail, self.refused[why]
            )
