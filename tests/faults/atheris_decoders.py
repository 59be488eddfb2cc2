"""libFuzzer harness (atheris) for the decoders:
``python tests/faults/atheris_decoders.py -runs=N``.

Any exception other than the typed ones is a crash; libFuzzer's ``-timeout`` catches hangs.

Memory: libFuzzer's ``-rss_limit_mb`` reads ``getrusage().ru_maxrss``, and Linux carries a
process's peak RSS across ``exec`` from the process it was spawned by: a harness started by a
2 GB pytest "used" 2 GB before its first input. So the harness first re-executes itself in a
forked grandchild (which starts its own count), instruments only our decoders and the two parsers
they call (instrumenting every transitive import took ~35 s and ~30 MB), measures its RSS after the
imports, and sets the limit to that baseline plus ``HEADROOM_MB`` unless one is given.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

CLEAN_ENV = "AUTOIL_ATHERIS_CLEAN"
HEADROOM_MB = 512
"""What one input may allocate beyond the harness's own baseline before libFuzzer calls it an
OOM."""


def _restart_with_own_rss_count() -> None:
    """Run the rest of this script in a forked child that execs itself (see the module docstring);
    the parent only waits and passes the exit status on."""
    if os.environ.get(CLEAN_ENV) == "1":
        return
    pid = os.fork()
    if pid == 0:
        os.environ[CLEAN_ENV] = "1"
        os.execv(sys.executable, [sys.executable, *sys.argv])
    _, status = os.waitpid(pid, 0)
    sys.exit(os.waitstatus_to_exitcode(status))


def _rss_mb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 2**20


if __name__ == "__main__":
    _restart_with_own_rss_count()

import atheris  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

with atheris.instrument_imports(include=["bus", "episodes", "replay_store", "msgpack", "mcap"]):
    from bus import codec
    from bus.errors import MessageError
    from episodes.format import EpisodeFileError, episode_from_bytes
    from replay_store.blobs import check_safetensors
    from replay_store.errors import StoreError

from policies.checkpoint import CheckpointError, meta_of_bytes  # noqa: E402  (torch: not instrumented)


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


def _episode_seed() -> bytes:
    from episodes.format import episode_bytes
    from episodes.synthetic import synthetic_episode

    return episode_bytes(synthetic_episode("atheris-1", 4, images=("agentview",), image_hw=(4, 4)))


def _checkpoint_seed() -> bytes:
    import numpy as np
    from safetensors.numpy import save

    return save({"w": np.zeros(4, np.float32)}, metadata={"autoil": '{"format": "x"}'})


def main() -> None:
    # libFuzzer exits the process itself: a temporary corpus would outlive it, so the test names
    # one inside its own tmp_path
    named = os.environ.get("AUTOIL_ATHERIS_CORPUS")
    corpus = Path(named) if named else Path(tempfile.mkdtemp(prefix="autoil-atheris-"))
    corpus.mkdir(parents=True, exist_ok=True)
    from tests.bus import samples

    for i, msg in enumerate(samples.SAMPLES):
        (corpus / f"seed-{i}").write_bytes(b"\0" + codec.encode(msg))
    # seeds that pass the first format check of the file parsers, so mutations reach past it
    (corpus / "seed-episode").write_bytes(b"\2" + _episode_seed())
    (corpus / "seed-checkpoint").write_bytes(b"\3" + _checkpoint_seed())
    args = sys.argv[1:]
    baseline = _rss_mb()
    if not any(a.startswith("-rss_limit_mb=") for a in args):
        args.append(f"-rss_limit_mb={baseline + HEADROOM_MB}")
    print(
        f"atheris harness: baseline RSS {baseline} MB; "
        f"{next(a for a in args if a.startswith('-rss_limit_mb='))}",
        flush=True,
    )
    atheris.Setup([sys.argv[0], *args, str(corpus)], one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
