"""Signed checkpoint announcements: the learner signs, actors verify (Ed25519).

The learner holds the fleet's private key (PEM, PKCS#8, mode 0600); every actor holds the
matching public key. What is signed is the announcement's encoded bytes with ``signature``
empty, behind a domain-separation prefix and the fleet's name, so the signature covers the
fleet, the policy name, the version, the blob's sha256 and size, the spec, the step, the round,
the parents and the time. Because the sha256 is signed, the blob is bound too: a store (or
anyone on the bus) that swaps the weights or edits the announcement is caught by
:meth:`Verifier.verify`, and an announcement signed for one fleet does not verify on another.
Replays of an older announcement of the same fleet are refused by the follower (its time must
not go back: ``actors/checkpoints.py``).

    python -m bus.signing --out DIR      # DIR/checkpoint-signing.key (0600) + .pub

Pure functions of their inputs; keys go in through constructors (no global key ring).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, cast

from bus import codec
from bus.errors import ConfigError, ValidationError
from bus.messages import CheckpointAnnouncement

if TYPE_CHECKING:
    from types import ModuleType

    from cryptography.hazmat.primitives.asymmetric.ed25519 import (
        Ed25519PrivateKey,
        Ed25519PublicKey,
    )

DOMAIN = b"autoil/checkpoint-announcement/v2\x00"
SIGNATURE_BYTES = 64
KEY_NAME = "checkpoint-signing"


class SignatureError(ValidationError):
    """An announcement that is unsigned, signed by another key, or changed after signing."""

    code = "signature"


def signed_bytes(ann: CheckpointAnnouncement, fleet: str) -> bytes:
    """The bytes a signature covers: the prefix, the fleet's name and the announcement encoded
    without its signature."""
    return DOMAIN + fleet.encode() + b"\x00" + codec.encode(replace(ann, signature=b""))


# imported where used: only signing processes need it
def _crypto() -> tuple[ModuleType, ModuleType]:
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:  # pragma: no cover - it is a pinned dependency
        raise ConfigError(f"checkpoint signing needs the cryptography package: {exc}") from exc
    return serialization, ed25519


class Signer:
    """Signs announcements with an Ed25519 private key."""

    def __init__(self, private_key: object):
        self._key = cast("Ed25519PrivateKey", private_key)

    @classmethod
    def from_file(cls, path: str | Path) -> Signer:
        serialization, ed25519 = _crypto()
        try:
            key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"cannot read the checkpoint signing key {path}: {exc}") from exc
        if not isinstance(key, ed25519.Ed25519PrivateKey):
            raise ConfigError(f"{path} is not an Ed25519 private key")
        return cls(key)

    def sign(self, ann: CheckpointAnnouncement, fleet: str) -> CheckpointAnnouncement:
        """``ann`` with its ``signature`` set, for ``fleet``."""
        return replace(ann, signature=self._key.sign(signed_bytes(ann, fleet)))


class Verifier:
    """Verifies announcements against one Ed25519 public key."""

    def __init__(self, public_key: object):
        self._key = cast("Ed25519PublicKey", public_key)

    @classmethod
    def from_file(cls, path: str | Path) -> Verifier:
        serialization, ed25519 = _crypto()
        try:
            key = serialization.load_pem_public_key(Path(path).read_bytes())
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"cannot read the checkpoint public key {path}: {exc}") from exc
        if not isinstance(key, ed25519.Ed25519PublicKey):
            raise ConfigError(f"{path} is not an Ed25519 public key")
        return cls(key)

    def verify(self, ann: CheckpointAnnouncement, fleet: str) -> None:
        """Return if ``ann`` carries a valid signature of this key for ``fleet``; else raise
        SignatureError."""
        from cryptography.exceptions import InvalidSignature

        if not ann.signature:
            raise SignatureError(f"{ann.policy}/{ann.version}: the announcement is not signed")
        if len(ann.signature) != SIGNATURE_BYTES:
            raise SignatureError(
                f"{ann.policy}/{ann.version}: signature of "
                f"{len(ann.signature)} bytes, expected {SIGNATURE_BYTES}"
            )
        try:
            self._key.verify(ann.signature, signed_bytes(ann, fleet))
        except InvalidSignature:
            raise SignatureError(
                f"{ann.policy}/{ann.version}: bad signature (tampered, signed "
                f"by another key, or for a fleet other than {fleet!r})"
            ) from None


RISK = "any session allowed to announce checkpoints can make this fleet's cells run its weights"


def require_signing(
    authenticated: bool,
    has_key: bool,
    allowed: bool,
    need: str,
    allow_key: str,
    log: logging.Logger,
    risk: str = RISK,
) -> None:
    """Signing by default on secure fleets: on an ``authenticated`` fleet, running without a key
    (``need`` says which) is a ConfigError unless ``allowed`` (the config key ``allow_key``);
    then a loud warning at start that says the ``risk``."""
    if has_key or not authenticated:
        return
    if not allowed:
        raise ConfigError(
            f"this fleet authenticates its sessions, so {need}; set {allow_key} = "
            "true to run with unsigned checkpoints anyway"
        )
    log.warning("UNSIGNED CHECKPOINTS on an authenticated fleet (%s = true): %s", allow_key, risk)


def generate_keypair(out_dir: str | Path, name: str = KEY_NAME) -> tuple[Path, Path]:
    """Write ``OUT/NAME.key`` (private, mode 0600) and ``OUT/NAME.pub``; returns both paths."""
    serialization, ed25519 = _crypto()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = ed25519.Ed25519PrivateKey.generate()
    priv, pub = out / f"{name}.key", out / f"{name}.pub"
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(priv, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    pub.write_bytes(
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )
    return priv, pub


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m bus.signing", description="make the learner's checkpoint signing key pair"
    )
    p.add_argument("--out", required=True, help="directory for NAME.key (0600) and NAME.pub")
    p.add_argument("--name", default=KEY_NAME)
    args = p.parse_args(argv)
    priv, pub = generate_keypair(args.out, args.name)
    print(
        f"private key (learner.signing_key): {priv}\n"
        f"public key (actor.checkpoint_public_key): {pub}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
