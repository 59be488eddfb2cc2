"""Reset-service messages (issue 7): the operator queue a late-joining ``autoil operator`` reads."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from bus.keys import check_id
from bus.messages.fleet import OperatorRequest


@dataclass(frozen=True)
class OperatorQueue:
    """Reply of ``Keys.operator_queue()``: the requests no person has resolved yet, oldest first."""

    TYPE: ClassVar[str] = "OperatorQueue"
    SCHEMA: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 8 * 2**20
    MAX_ITEMS: ClassVar[int] = 2**17
    node_id: str
    requests: tuple[OperatorRequest, ...] = ()
    t_unix_ns: int = 0

    def __post_init__(self) -> None:
        check_id(self.node_id, "node_id")
        for req in self.requests:
            if not isinstance(req, OperatorRequest):
                raise TypeError(f"requests must hold OperatorRequest, got {type(req).__name__}")
