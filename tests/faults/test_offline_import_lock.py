"""``autoil episodes import --root`` takes the store root's lock (``replay_store.durable``), the
one a serving store takes: while a store serves that root the offline import is refused before it
writes anything, naming the holder and the way (``--connect``); once the store is gone the same
import goes through. Two offline imports into one root exclude each other the same way."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from autoil.commands.episodes_cmd import main as episodes_main
from episodes.format import write_episode
from episodes.synthetic import synthetic_episode
from replay_store.durable import StoreLock


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = episodes_main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_offline_import_is_refused_while_a_store_serves_the_root(
    store_factory, tmp_path: Path, capsys, record
) -> None:
    folder = tmp_path / "demos"
    for i in range(2):
        write_episode(folder / f"ep{i}.mcap", synthetic_episode(f"imp-{i}", 5, seed=i))
    s = store_factory()  # a store serving s.root, holding its lock
    me = f"pid {os.getpid()} on host {socket.gethostname()}"
    argv = ("import", "--format", "mcap", str(folder), "--root", str(s.root))
    before = sorted(p.relative_to(s.root) for p in s.root.rglob("*") if p.is_file())
    rc, out, err = run(capsys, *argv)
    assert rc == 2 and out == "", (rc, out, err)
    assert "in use by another store" in err and str(s.root) in err and me in err, err
    assert "--connect" in err, err
    after = sorted(p.relative_to(s.root) for p in s.root.rglob("*") if p.is_file())
    assert after == before, "the refused import wrote into the served root"
    s.service.lock.release()  # what the store's close() does last: the root is free
    with StoreLock(s.root):  # another offline import (or a reindex) holds it now
        rc, _, err = run(capsys, *argv)
        assert rc == 2 and "in use by another store" in err, err
    rc, out, err = run(capsys, *argv)
    assert rc == 0, err
    assert len(list((s.root / "episodes").rglob("imp-*.mcap"))) == 2
    StoreLock(s.root).release()  # the import released the lock when it ended
    record(
        "disk",
        "offline import into a root a store is serving",
        "autoil episodes import --format mcap FOLDER --root ROOT while a store serves ROOT; "
        "then while another offline import holds ROOT's lock; then with ROOT free",
        "refused twice with exit 2 before writing anything, naming the root, the holder and "
        "--connect; the import went through once the root was free and released its lock",
        inputs=2,
    )
