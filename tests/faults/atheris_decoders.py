"""libFuzzer harness (atheris) for the decoders: ``python tests/faults/atheris_decoders.py -runs=N``.

Any exception other than the typed ones is a crash; libFuzzer's ``-timeout`` catches hangs.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

with atheris.instrument_imports():
    from bus import codec
    from bus.errors import MessageError
    from episodes.format import EpisodeFileError, episode_from_bytes
    from replay_store.blobs import check_safetensors
    from replay_store.errors import StoreError

from policies.checkpoint import CheckpointError, meta_of_bytes  # torch: not instrumented


def one_input(data: bytes) -> None:
    which = data[0] % 4 if data else 0
    body = data[1:]
    try:
        if which <= 1:
            codec.decode(body)
        elif which == 2:
            episode_from_bytes(body)
        else:
            check_safetensors(body)
            meta_of_bytes(body)
    except (MessageError, EpisodeFileError, StoreError, CheckpointError):
        pass


def main() -> None:
    corpus = Path(tempfile.mkdtemp(prefix="autoil-atheris-"))
    from tests.bus import samples

    for i, msg in enumerate(samples.SAMPLES):
        (corpus / f"seed-{i}").write_bytes(b"\0" + codec.encode(msg))
    atheris.Setup([sys.argv[0], *sys.argv[1:], str(corpus)], one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
