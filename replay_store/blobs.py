"""Blob serving: byte ranges of episode files and checkpoints, and checkpoint uploads.

Reads answer ``BlobRead(name, offset, length)`` with a ``BlobChunk`` carrying the whole file's
size and sha256 (from the index), so a client reassembles and verifies. Uploads (``BlobPut``) are
appended in order in memory; the chunk that reaches ``total_bytes`` completes the upload: sha256
verified, safetensors header and sidecar JSON checked, the sidecar then the weights written
atomically to ``checkpoints/<policy>/<version>.{json,safetensors}``, indexed, ``Ok("stored")``.
Checkpoints are immutable: a second upload with the same sha256 is ``Ok("exists")``, with another
one ``conflict``. With the learner's public key (``store.checkpoint_public_key``) an upload is
taken only if its sidecar carries an announcement that key signed for this fleet naming exactly
this blob (``unauthorized`` otherwise). Refusals raise :class:`StoreError` (the bus answers an
``ErrorReply``).
"""

from __future__ import annotations

import hashlib
import json
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus import codec
from bus.messages import BlobChunk, BlobPut, BlobRead, CheckpointAnnouncement, Ok
from bus.signing import SignatureError, Verifier
from episodes.format import write_bytes_atomic
from replay_store.config import Layout, StoreConfig, split_checkpoint_name
from replay_store.durable import DurableDirs
from replay_store.errors import StoreError
from replay_store.index import Index


@dataclass
class _Upload:
    total_bytes: int
    sidecar_json: str
    buf: bytearray = field(default_factory=bytearray)
    last_s: float = field(default_factory=time.monotonic)


def read_range(path: Path, offset: int, length: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read(length)


def check_safetensors(data: bytes | bytearray) -> None:
    """The blob starts with a safetensors header (u64 LE length + JSON object), else StoreError."""
    if len(data) < 8:
        raise StoreError("bad_request", "checkpoint shorter than a safetensors header")
    (n,) = struct.unpack("<Q", bytes(data[:8]))
    if n > len(data) - 8 or n > 100 * 2**20:
        raise StoreError("bad_request", "safetensors header length runs past the blob")
    try:
        header = json.loads(bytes(data[8 : 8 + n]))
    except (ValueError, RecursionError):  # RecursionError: nested too deeply
        raise StoreError("bad_request", "safetensors header is not JSON") from None
    if not isinstance(header, dict):
        raise StoreError("bad_request", "safetensors header is not a JSON object")


def _announcement_hex(sidecar: str | None) -> str:
    """The learner's (signed) announcement kept in a checkpoint's sidecar, hex; "" if none."""
    try:
        value = json.loads(sidecar or "{}").get("announcement", "")
    except (ValueError, AttributeError):
        return ""
    return value if isinstance(value, str) else ""


class Blobs:
    """Episode/checkpoint reads and checkpoint uploads for one store root. Thread-safe."""

    def __init__(
        self,
        cfg: StoreConfig,
        index: Index,
        dirs: DurableDirs | None = None,
        verifier: Verifier | None = None,
        fleet: str = "",
    ):
        """``verifier``: uploads must carry an announcement its key signed for ``fleet``."""
        self.cfg = cfg
        self.verifier = verifier
        self.fleet = fleet
        self.layout = Layout(Path(cfg.root))
        self.dirs = dirs or DurableDirs(self.layout.root)
        self.index = index
        self._lock = threading.Lock()
        self._uploads: dict[tuple[str, str], _Upload] = {}

    def read_episode(self, req: BlobRead) -> BlobChunk:
        row = self.index.episode(req.name)
        if row is None:
            raise StoreError("not_found", f"no committed episode {req.name!r}")
        return self._chunk(req, self.layout.root / row["path"], row["size_bytes"], row["sha256"])

    def read_checkpoint(self, req: BlobRead) -> BlobChunk:
        policy, version = split_checkpoint_name(req.name)
        row = self.index.checkpoint(policy, version)
        if row is None:
            raise StoreError("not_found", f"no checkpoint {req.name!r}")
        return self._chunk(req, self.layout.root / row["path"], row["size_bytes"], row["sha256"])

    def _chunk(self, req: BlobRead, path: Path, size: int, sha: str) -> BlobChunk:
        if req.offset > size:
            raise StoreError("bad_request", f"offset {req.offset} past the end ({size} bytes)")
        try:
            data = read_range(path, req.offset, req.length)
        except OSError as exc:
            raise StoreError("io", f"cannot read {req.name}: {exc}") from exc
        return BlobChunk(name=req.name, offset=req.offset, data=data, total_bytes=size, sha256=sha)

    def expire(self, ttl_s: float) -> None:
        """Forget uploads that received nothing for ``ttl_s`` seconds."""
        now = time.monotonic()
        with self._lock:
            for key in [k for k, u in self._uploads.items() if now - u.last_s > ttl_s]:
                del self._uploads[key]

    def list_checkpoints(self) -> Ok:
        """``Ok`` whose detail is a JSON list of {policy, version, sha256, size_bytes, ...}."""
        rows = [
            {
                **{
                    k: r[k]
                    for k in ("policy", "version", "sha256", "size_bytes", "created_unix_ns")
                },
                "announcement": _announcement_hex(r["sidecar_json"]),
            }
            for r in self.index.checkpoints()
        ]
        return Ok(detail=json.dumps(rows))

    def put_checkpoint(self, req: BlobPut) -> Ok:
        """Append one upload chunk (see the module docstring)."""
        policy, version = split_checkpoint_name(req.name)
        existing = self.index.checkpoint(policy, version)
        if existing is not None:
            if existing["sha256"] == req.sha256:
                return Ok(detail="exists")
            raise StoreError("conflict", f"checkpoint {req.name} exists with another sha256")
        if req.total_bytes > self.cfg.max_checkpoint_bytes:
            raise StoreError(
                "limit",
                f"checkpoint of {req.total_bytes} bytes exceeds "
                f"max_checkpoint_bytes={self.cfg.max_checkpoint_bytes}",
            )
        key = (req.name, req.sha256)
        with self._lock:
            up = self._uploads.get(key)
            if up is None:
                if req.offset != 0:
                    raise StoreError("out_of_order", f"upload of {req.name} must start at offset 0")
                if len(self._uploads) >= self.cfg.max_uploads:
                    raise StoreError("busy", f"{len(self._uploads)} uploads in progress")
                self._authorize(req, policy, version)  # before a byte is kept
                up = self._uploads[key] = _Upload(req.total_bytes, req.sidecar_json)
            if up.total_bytes != req.total_bytes:
                raise StoreError("conflict", "total_bytes differs from the upload's first chunk")
            end = req.offset + len(req.data)
            if req.offset < len(up.buf):
                if bytes(up.buf[req.offset : end]) != req.data:
                    raise StoreError("conflict", f"bytes at {req.offset} differ from the upload's")
                return Ok(detail="duplicate")
            if req.offset > len(up.buf):
                raise StoreError("out_of_order", f"expected offset {len(up.buf)}, got {req.offset}")
            up.buf += req.data
            up.last_s = time.monotonic()
            if len(up.buf) < up.total_bytes:
                return Ok(detail=f"{len(up.buf)}/{up.total_bytes}")
            del self._uploads[key]
        return self._finish(req, policy, version, up)

    def _authorize(self, req: BlobPut, policy: str, version: str) -> None:
        """With a verifier: the upload's sidecar must hold an announcement signed by the learner's
        key for this fleet that names exactly this blob; else ``unauthorized``. The bus cannot
        tell a queryable who is asking, so the signature is the uploader's credential."""
        if self.verifier is None:
            return
        hexed = _announcement_hex(req.sidecar_json)
        if not hexed:
            raise StoreError(
                "unauthorized",
                f"checkpoint {req.name}: its sidecar carries no "
                "signed announcement, and this store keeps only checkpoints its "
                "learner signed (store.checkpoint_public_key)",
            )
        try:  # MessageError is a ValueError, as is a bad hex digit
            ann = codec.decode(bytes.fromhex(hexed), CheckpointAnnouncement)
        except ValueError as exc:
            raise StoreError(
                "unauthorized",
                f"checkpoint {req.name}: the announcement in its sidecar does not decode: {exc}",
            ) from None
        try:
            self.verifier.verify(ann, self.fleet)
        except SignatureError as exc:
            raise StoreError("unauthorized", f"checkpoint {req.name}: {exc}") from None
        named = (ann.policy, ann.version, ann.sha256, ann.size_bytes)
        if named != (policy, version, req.sha256, req.total_bytes):
            raise StoreError(
                "unauthorized",
                f"checkpoint {req.name}: the signed announcement "
                f"names {ann.policy}/{ann.version} sha256 {ann.sha256[:12]} of "
                f"{ann.size_bytes} bytes, not this upload",
            )

    def _finish(self, req: BlobPut, policy: str, version: str, up: _Upload) -> Ok:
        if hashlib.sha256(up.buf).hexdigest() != req.sha256:
            raise StoreError("sha256", f"checkpoint {req.name} does not hash to its sha256")
        check_safetensors(up.buf)
        if up.sidecar_json:
            try:
                json.loads(up.sidecar_json)
            except ValueError:
                raise StoreError("bad_request", "sidecar_json is not JSON") from None
        path = self.layout.checkpoint(policy, version)
        try:
            self.dirs.ensure(path.parent)  # a new policy's directory is fsynced in its parent
            write_bytes_atomic(path.with_suffix(".json"), up.sidecar_json.encode())
            write_bytes_atomic(path, bytes(up.buf))
        except OSError as exc:
            raise StoreError("io", f"cannot write {req.name}: {exc}") from exc
        self.index.add_checkpoint(
            {
                "policy": policy,
                "version": version,
                "sha256": req.sha256,
                "size_bytes": len(up.buf),
                "sidecar_json": up.sidecar_json,
                "path": self.layout.relative(path),
                "created_unix_ns": time.time_ns(),
            }
        )
        return Ok(detail="stored")
