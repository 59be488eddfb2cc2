"""``[store]`` configuration of ``autoil store`` and the on-disk layout of a store root."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from bus.errors import ConfigError, InvalidId
from bus.keys import check_id
from bus.messages.episode import EPISODE_CHUNK_BYTES
from replay_store.durable import DurableDirs


@dataclass(frozen=True)
class StoreConfig:
    """The store service's settings (TOML table ``[store]``; ``--root`` overrides ``root``)."""

    root: str = "store"
    """Directory holding ``episodes/``, ``checkpoints/``, ``quarantine/``, ``index.sqlite`` and
    ``tags.jsonl``."""
    node_id: str = "store-0"
    """Id of this store on the bus (liveliness token ``alive/store/{node_id}``)."""
    compression: str = "zstd"
    """MCAP chunk compression of written episodes: ``zstd``, ``lz4`` or ``none``."""
    max_pending_episodes: int = 256
    """Most uncommitted episodes held in memory at once; more are answered ``busy``."""
    max_pending_bytes: int = 2 * 2**30
    """Most bytes of uncommitted chunks held in memory in all; more are answered ``busy``."""
    max_pending_episodes_per_cell: int = 32
    """Most uncommitted episodes of one cell (the cell of the ingest key) held at once: a cell
    that floods the store with first chunks fills only its own share (``busy`` for it alone)."""
    max_pending_bytes_per_cell: int = 1 * 2**30
    """Most bytes of one cell's uncommitted chunks held at once."""
    max_ingest_rate_per_cell: float = 500.0
    """Most ingest chunks a second from one cell (bursts of twice that); more are answered
    ``busy`` before any work on them. An actor sends a few chunks a second."""
    max_episode_bytes: int = 1 * 2**30
    """Largest episode (sum of its chunks' arrays), bytes; a larger one is ``rejected``."""
    max_chunk_bytes: int = EPISODE_CHUNK_BYTES
    """Largest chunk (sum of its arrays), bytes; a larger one is ``rejected``. The codec already
    refuses an encoded chunk over ``EpisodeChunk.MAX_BYTES`` (64 MiB), so only a lower value
    changes anything."""
    pending_ttl_s: float = 3600.0
    """An uncommitted episode that received nothing for this long is dropped from memory (its
    actor still holds the chunks in its spool and resends them)."""
    max_checkpoint_bytes: int = 2 * 2**30
    """Largest checkpoint blob accepted by ``checkpoints/put``, bytes."""
    max_uploads: int = 4
    """Most checkpoint uploads in progress at once."""
    ingest_workers: int = 2
    """Threads that handle ingest chunks, fed by a queue from Zenoh's receive thread (so the next
    chunk is read while one is encoded and written), and as many that MCAP-encode stored chunks
    after their reply; 0: all of it on Zenoh's thread itself, encoding before the reply."""
    checkpoint_public_key: str = ""
    """The learner's Ed25519 public key (PEM, ``checkpoint-signing.pub``). With it,
    ``checkpoints/put`` stores only uploads whose sidecar carries an announcement this key signed
    for this fleet, naming the upload's policy, version, sha256 and size: only the learner, the
    holder of the private key, can store checkpoints (``unauthorized`` otherwise). On a fleet
    whose Zenoh config authenticates, a store without it refuses to start unless
    ``allow_unsigned_uploads``."""
    allow_unsigned_uploads: bool = False
    """On an authenticated fleet, accept unsigned checkpoint uploads anyway (warned at start)."""
    cell_bound_ids: bool | Literal["auto"] = "auto"
    """True: commit an episode only if its id begins with its cell id and "-" (as every autoil
    producer names them: ``actors.collect.new_episode_id``), else ``rejected``. With per-cell
    identities (``make_fleet_secrets.py --cell``) the router lets a cell send chunks only under
    ids that begin with its own cell id, so the check binds an episode's cell to its sender.
    "auto": on where the Zenoh config authenticates; false: off."""

    def __post_init__(self) -> None:
        check_id(self.node_id, "store.node_id")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError("store.compression must be zstd, lz4 or none")
        for name in (
            "max_pending_episodes",
            "max_pending_bytes",
            "max_pending_episodes_per_cell",
            "max_pending_bytes_per_cell",
            "max_episode_bytes",
            "max_chunk_bytes",
            "max_checkpoint_bytes",
            "max_uploads",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"store.{name} must be a positive int, got {value!r}")
        if not isinstance(self.ingest_workers, int) or not 0 <= self.ingest_workers <= 64:
            raise ConfigError(
                f"store.ingest_workers must be an int in [0, 64], got {self.ingest_workers!r}"
            )
        if self.cell_bound_ids not in (True, False, "auto"):
            raise ConfigError(
                f"store.cell_bound_ids must be true, false or auto, got {self.cell_bound_ids!r}"
            )
        rate = self.max_ingest_rate_per_cell
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
            raise ConfigError(f"store.max_ingest_rate_per_cell must be positive, got {rate!r}")
        if self.max_episode_bytes > self.max_pending_bytes_per_cell:
            raise ConfigError(
                "store.max_episode_bytes must not exceed store.max_pending_bytes_per_cell"
            )
        if self.max_episode_bytes > self.max_pending_bytes:
            raise ConfigError("store.max_episode_bytes must not exceed store.max_pending_bytes")
        if not self.pending_ttl_s > 0:
            raise ConfigError("store.pending_ttl_s must be positive")


@dataclass(frozen=True)
class Layout:
    """Paths inside one store root. Ids are checked (they become file names)."""

    root: Path

    @property
    def episodes_dir(self) -> Path:
        return self.root / "episodes"

    @property
    def checkpoints_dir(self) -> Path:
        return self.root / "checkpoints"

    @property
    def quarantine_dir(self) -> Path:
        return self.root / "quarantine"

    @property
    def index_path(self) -> Path:
        return self.root / "index.sqlite"

    @property
    def tags_log(self) -> Path:
        return self.root / "tags.jsonl"

    def episode(self, task: str, episode_id: str) -> Path:
        """``episodes/<task>/<episode_id>.mcap``."""
        name = f"{check_id(episode_id, 'episode_id')}.mcap"
        return self.episodes_dir / check_id(task, "task") / name

    def checkpoint(self, policy: str, version: str) -> Path:
        """``checkpoints/<policy>/<version>.safetensors`` (the sidecar: same with ``.json``)."""
        name = f"{check_id(version, 'version')}.safetensors"
        return self.checkpoints_dir / check_id(policy, "policy") / name

    def relative(self, path: Path) -> str:
        return str(Path(path).relative_to(self.root))

    def make_dirs(self, dirs: DurableDirs | None = None) -> None:
        """Create the root and its top directories durably (each fsynced in its parent)."""
        dirs = dirs or DurableDirs(self.root)
        for d in (self.root, self.episodes_dir, self.checkpoints_dir, self.quarantine_dir):
            dirs.ensure(d)


def split_checkpoint_name(name: str) -> tuple[str, str]:
    """``"<policy>.<version>"`` -> (policy, version), split at the first ``.``; InvalidId if bad."""
    check_id(name, "checkpoint name")
    policy, sep, version = name.partition(".")
    if not sep:
        raise InvalidId(f"checkpoint name {name[:40]!r} must look like <policy>.<version>")
    return check_id(policy, "policy"), check_id(version, "version")
