"""Key expressions: the only module that spells autoil's Zenoh keys.

Every key lives under ``autoil/{fleet}/``. Every id that goes into a key (fleet, episode, cell,
role, policy, request ids) is checked by :func:`check_id` so that nobody can widen a key
expression (``*``, ``**``, ``$*``), add levels (``/``) or escape a directory (``..``) through an id.
Ids are also used as file names by the store, so the same rule protects the disk.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from bus.errors import InvalidId

PREFIX = "autoil"
ID_MAX_LEN = 128
_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
REPLIERS = (
    ("store", "store"),
    ("learner/train", "learner"),
    ("checkpoints", "learner"),
    ("success/status", "success"),
    ("operator/queue", "reset"),
    ("recipe/lease", "recipe"),
)
"""Key prefix under a fleet's root -> the role whose queryables answer there (``replier_role``).
Heartbeats are absent on purpose: their replies are how a role's sessions are learnt."""


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a safe id, else raise :class:`InvalidId` naming ``what``.

    Safe: 1..128 characters of ``[A-Za-z0-9._-]``, starting with a letter or digit, and no ``..``.
    """
    if not isinstance(value, str):
        raise InvalidId(f"{what} must be a string, got {type(value).__name__}")
    if not value or len(value) > ID_MAX_LEN:
        raise InvalidId(f"{what} must have 1..{ID_MAX_LEN} characters, got {len(value)}")
    if not _ID_RE.fullmatch(value) or ".." in value:
        raise InvalidId(
            f"{what} {value[:40]!r} may only hold letters, digits, '.', '_' and '-' "
            "(starting with a letter or digit, no '..')"
        )
    return value


def _seq(seq: object) -> str:
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 2**31:
        raise InvalidId(f"seq must be an int in [0, 2^31), got {seq!r}")
    return str(seq)


@dataclass(frozen=True)
class Keys:
    """All key expressions of one fleet. Build once per process: ``Keys(fleet)``."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        check_id(self.fleet, "fleet")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.fleet}"

    # --- store -----------------------------------------------------------------------------
    def ingest(self, cell: str, episode_id: str, seq: int) -> str:
        """Query to the store carrying one chunk of ``cell``'s episode; the reply is an
        ``IngestAck``. The cell is in the key so that the router's per-cell rules pin it to the
        sender's identity, and the store binds the episode to it (never to the body alone)."""
        eid = check_id(episode_id, "episode_id")
        return f"{self.root}/store/ingest/{check_id(cell, 'cell')}/{eid}/{_seq(seq)}"

    def ingest_all(self) -> str:
        return f"{self.root}/store/ingest/*/*/*"

    def ingest_cell(self, key: str) -> str | None:
        """The cell named by an ingest key (None if ``key`` is not one of this fleet's)."""
        head = f"{self.root}/store/ingest/"
        parts = key[len(head) :].split("/") if key.startswith(head) else []
        return parts[0] if len(parts) == 3 else None

    def committed(self, episode_id: str) -> str:
        """Event: the store committed this episode."""
        return f"{self.root}/store/committed/{check_id(episode_id, 'episode_id')}"

    def committed_all(self) -> str:
        return f"{self.root}/store/committed/*"

    def store_episodes(self, verb: str) -> str:
        """Queryable for episode listing and reading (``verb``: ``list`` or ``read``)."""
        return f"{self.root}/store/episodes/{check_id(verb, 'verb')}"

    def store_episodes_all(self) -> str:
        return f"{self.root}/store/episodes/**"

    def store_checkpoints(self, verb: str) -> str:
        """Queryable for checkpoint blobs (``verb``: ``put``, ``get``, ``list``)."""
        return f"{self.root}/store/checkpoints/{check_id(verb, 'verb')}"

    def store_checkpoints_all(self) -> str:
        return f"{self.root}/store/checkpoints/**"

    # --- tags, checkpoints, training -------------------------------------------------------
    def tag(self, episode_id: str) -> str:
        """Event: a success tag for this episode."""
        return f"{self.root}/tags/{check_id(episode_id, 'episode_id')}"

    def tags_all(self) -> str:
        return f"{self.root}/tags/*"

    def checkpoint(self, policy: str) -> str:
        """Announcement of the newest checkpoint of ``policy`` (late joiners query it)."""
        return f"{self.root}/checkpoints/{check_id(policy, 'policy')}"

    def checkpoints_all(self) -> str:
        return f"{self.root}/checkpoints/*"

    def recipe_lease(self, cell: str) -> str:
        """Query to a running recipe's conductor: joined cell ``cell`` asks for its next trial
        (``LeaseRequest``, whose offer must name the same cell; the reply is a ``LeaseReply``).
        The cell is in the key, so a router can bind it to the cell's identity."""
        return f"{self.root}/recipe/lease/{check_id(cell, 'cell')}"

    def recipe_lease_all(self) -> str:
        return f"{self.root}/recipe/lease/*"

    def train_request(self) -> str:
        """Query to the learner asking it to train; the reply is a ``TrainResult``."""
        return f"{self.root}/learner/train"

    def train_result(self, request_id: str) -> str:
        """Event: the learner finished (or failed) a train request."""
        return f"{self.root}/learner/results/{check_id(request_id, 'request_id')}"

    def train_results_all(self) -> str:
        return f"{self.root}/learner/results/*"

    def metrics(self, role: str, node_id: str) -> str:
        return f"{self.root}/metrics/{check_id(role, 'role')}/{check_id(node_id, 'id')}"

    # --- resets and operators --------------------------------------------------------------
    def reset_plan(self, cell: str) -> str:
        """Reset plan sent to the actor of ``cell``."""
        return f"{self.root}/reset/{check_id(cell, 'cell')}/plan"

    def reset_result(self, cell: str) -> str:
        """Result of a reset plan, from the actor back to the reset service."""
        return f"{self.root}/reset/{check_id(cell, 'cell')}/result"

    def reset_results_all(self) -> str:
        return f"{self.root}/reset/*/result"

    def cell_status(self, cell: str) -> str:
        return f"{self.root}/reset/{check_id(cell, 'cell')}/status"

    def cell_status_all(self) -> str:
        return f"{self.root}/reset/*/status"

    def operator_request(self, request_id: str) -> str:
        return f"{self.root}/operator/requests/{check_id(request_id, 'request_id')}"

    def operator_requests_all(self) -> str:
        return f"{self.root}/operator/requests/*"

    def operator_resolution(self, request_id: str) -> str:
        return f"{self.root}/operator/resolved/{check_id(request_id, 'request_id')}"

    def operator_resolutions_all(self) -> str:
        return f"{self.root}/operator/resolved/*"

    # --- real robots (see docs/robot-contract.md) -----------------------------------------
    def robot_obs(self, cell: str) -> str:
        """Observations from a robot driver (best effort, latest wins)."""
        return f"{self.root}/robot/{check_id(cell, 'cell')}/obs"

    def robot_actions(self, cell: str) -> str:
        """Timestamped action chunks to a robot driver."""
        return f"{self.root}/robot/{check_id(cell, 'cell')}/actions"

    def robot_estop(self, cell: str) -> str:
        """Emergency stop engage, from either side (never a release: see below)."""
        return f"{self.root}/robot/{check_id(cell, 'cell')}/estop"

    def robot_estop_release(self, cell: str) -> str:
        """Emergency stop release: the operator role's alone (the router's rules)."""
        return f"{self.root}/robot/{check_id(cell, 'cell')}/estop/release"

    # --- telemetry and liveliness ----------------------------------------------------------
    def telemetry(self, cell: str, stream: str) -> str:
        """Best-effort telemetry of ``cell`` (or a service id) on ``stream``."""
        return f"{self.root}/telemetry/{check_id(cell, 'cell')}/{check_id(stream, 'stream')}"

    def telemetry_all(self) -> str:
        return f"{self.root}/telemetry/**"

    def telemetry_stream_all(self, stream: str) -> str:
        """``stream`` of every cell and service, e.g. every learner's ``train`` progress."""
        return f"{self.root}/telemetry/*/{check_id(stream, 'stream')}"

    def alive(self, role: str, node_id: str) -> str:
        """Liveliness token of one process."""
        return f"{self.root}/alive/{check_id(role, 'role')}/{check_id(node_id, 'id')}"

    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def heartbeat(self, role: str, node_id: str) -> str:
        """Application heartbeat of one process (proves its Python main loop still runs)."""
        return f"{self.root}/heartbeat/{check_id(role, 'role')}/{check_id(node_id, 'id')}"

    def heartbeats_all(self) -> str:
        return f"{self.root}/heartbeat/**"

    def heartbeats_of(self, role: str) -> str:
        return f"{self.root}/heartbeat/{check_id(role, 'role')}/*"

    def replier_role(self, key: str) -> str | None:
        """The role whose sessions answer queries on ``key`` (None: any, or not this fleet's)."""
        if not key.startswith(f"{self.root}/"):
            return None
        rest = key[len(self.root) + 1 :]
        for prefix, role in REPLIERS:
            if rest == prefix or rest.startswith(f"{prefix}/"):
                return role
        return None

    def parse_alive(self, key: str) -> tuple[str, str]:
        """``(role, id)`` of an alive or heartbeat key of this fleet; InvalidId otherwise."""
        parts = str(key).split("/")
        if (
            len(parts) != 5
            or parts[:2] != [PREFIX, self.fleet]
            or parts[2]
            not in (
                "alive",
                "heartbeat",
            )
        ):
            raise InvalidId(f"not an alive/heartbeat key of fleet {self.fleet!r}: {key!r}")
        return check_id(parts[3], "role"), check_id(parts[4], "id")

    def parse_last(self, key: str, what: str = "id") -> str:
        """The last level of ``key``, checked as an id (e.g. the episode id of a tag key)."""
        return check_id(str(key).rsplit("/", 1)[-1], what)

    # --- success detection (issue 6) -------------------------------------------------------
    def success_alarms(self, node_id: str) -> str:
        """Event: a ``StationarityAlarm`` raised or cleared by the success service ``node_id``."""
        return f"{self.root}/success/alarms/{check_id(node_id, 'id')}"

    def success_alarms_all(self) -> str:
        return f"{self.root}/success/alarms/*"

    def success_status(self, node_id: str) -> str:
        """Queryable of one success service: the reply is a ``SuccessStatus``."""
        return f"{self.root}/success/status/{check_id(node_id, 'id')}"

    def success_status_all(self) -> str:
        return f"{self.root}/success/status/*"

    # --- resets (issue 7) ------------------------------------------------------------------
    def reset_plans_all(self) -> str:
        """Every cell's reset plans (observers: tests, dashboards)."""
        return f"{self.root}/reset/*/plan"

    def operator_queue(self) -> str:
        """Queryable of the reset service: the reply is an ``OperatorQueue`` of open requests."""
        return f"{self.root}/operator/queue"
