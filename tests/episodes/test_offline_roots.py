"""One rule for offline readers: a store root or any folder of episode files (episodes.folders).

Every command that reads episodes offline takes both; a directory that is neither gets one error
that says what it wanted; ``reindex`` on a folder says how to make a store root of it, and
``import --format mcap`` does it.
"""

from __future__ import annotations

import json
import re

import pytest

from autoil.commands.episodes_cmd import main as episodes_main
from bus.messages import Tag
from episodes.folders import NotEpisodesError, episode_files
from episodes.format import read_episode, write_episode
from episodes.synthetic import synthetic_episode
from success.store_root import StoreRoot


@pytest.fixture()
def folder(tmp_path):
    """What ``autoil demo --out`` leaves: episode files in a plain folder (one nested deeper),
    a leftover .partial, and a tags.jsonl."""
    d = tmp_path / "demos"
    for i in range(3):
        sub = d / "more" if i == 2 else d
        write_episode(sub / f"ep{i}.mcap", synthetic_episode(f"ep-{i}", 6, seed=i, source="human"))
    (d / "ep9.mcap.partial").write_bytes(b"half")
    tag = Tag(episode_id="ep-1", label="failure", score=0.1, detector="human", t_unix_ns=5)
    row = {**tag.__dict__, "received_ns": 7}
    (d / "tags.jsonl").write_text(json.dumps(row) + "\n")
    return d


def run(capsys, *argv):
    rc = episodes_main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_folder_files_and_errors(folder, tmp_path):
    assert [p.name for p in episode_files(folder)] == ["ep0.mcap", "ep1.mcap", "ep2.mcap"]
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing"):
        with pytest.raises(NotEpisodesError, match="store root"):
            episode_files(bad)


def test_store_root_reader_takes_a_folder(folder):
    root = StoreRoot(folder)
    refs = root.episodes()
    assert sorted(r.episode_id for r in refs) == ["ep-0", "ep-1", "ep-2"]
    assert root.read(refs[0]).meta.n_steps == 6
    assert root.latest_tags("human")["ep-1"].label == "failure"


def test_list_show_verify_on_a_folder(folder, capsys):
    rc, out, _ = run(capsys, "list", "--root", str(folder), "--json")
    rows = [json.loads(line) for line in out.splitlines()]
    assert rc == 0 and sorted(r["episode_id"] for r in rows) == ["ep-0", "ep-1", "ep-2"]
    assert {r["episode_id"]: (r["latest_tag"] or {}).get("label") for r in rows}[
        "ep-1"
    ] == "failure"
    rc, out, _ = run(capsys, "list", "--root", str(folder), "--label", "failure", "--json")
    assert [json.loads(x)["episode_id"] for x in out.splitlines()] == ["ep-1"]
    rc, out, _ = run(capsys, "show", "--root", str(folder), "ep-2")
    assert rc == 0 and json.loads(out)["steps"] == 6
    rc, out, _ = run(capsys, "verify", "--root", str(folder))
    assert rc == 1 and out.splitlines()[0] == "ep9.mcap.partial: leftover partial file", out
    (folder / "ep9.mcap.partial").unlink()
    rc, out, _ = run(capsys, "verify", "--root", str(folder))
    assert rc == 0, out
    (folder / "junk.mcap").write_bytes(b"not an episode")
    rc, out, _ = run(capsys, "verify", "--root", str(folder))
    assert rc == 1 and "junk.mcap" in out


def _usage_error(capsys, *argv: str) -> str:
    """An input error: exit 2 with one line on stderr (as every command's); that line."""
    try:
        code = episodes_main(list(argv))
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1, (code, err)
    return err


def test_neither_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "nothing").mkdir()
    for sub in ("list", "verify"):
        err = _usage_error(capsys, sub, "--root", str(tmp_path / "nothing"))
        assert re.search("neither a store root .* nor a folder of episode", err), err


def test_reindex_on_a_typo_creates_nothing(tmp_path, capsys):
    """``reindex --root /typo`` made an empty store there and said 0 episodes."""
    err = _usage_error(capsys, "reindex", "--root", str(tmp_path / "typo"))
    assert "no such directory" in err and not (tmp_path / "typo").exists()
    (tmp_path / "empty").mkdir()
    err = _usage_error(capsys, "reindex", "--root", str(tmp_path / "empty"))
    assert "not a store root" in err and list((tmp_path / "empty").iterdir()) == []


def test_reindex_on_a_folder_says_how_and_import_does_it(folder, tmp_path, capsys):
    err = _usage_error(capsys, "reindex", "--root", str(folder))
    assert "import --format mcap FOLDER --root STORE" in err
    assert not (folder / "episodes").exists() and not (folder / "index.sqlite").exists()
    store = tmp_path / "store"
    rc, out, err = run(capsys, "import", "--format", "mcap", str(folder), "--root", str(store))
    summary = json.loads(out)
    assert rc == 0 and summary["imported"] == 3 and summary["tags"] == 1, err
    rc, out, _ = run(capsys, "list", "--root", str(store), "--label", "failure", "--json")
    assert [json.loads(x)["episode_id"] for x in out.splitlines()] == ["ep-1"]
    back = read_episode(store / "episodes" / "Lift" / "ep-0.mcap")
    assert back.meta == read_episode(folder / "ep0.mcap").meta
    rc, out, _ = run(capsys, "import", "--format", "mcap", str(folder), "--root", str(store))
    assert json.loads(out)["already_there"] == ["ep-0", "ep-1", "ep-2"]
    rc, out, _ = run(capsys, "verify", "--root", str(store))
    assert rc == 0, out


def test_import_of_a_folder_with_a_bad_file_writes_nothing(folder, tmp_path, capsys):
    (folder / "bad.mcap").write_bytes(b"garbage")
    store = tmp_path / "store"
    rc, _, err = run(capsys, "import", "--format", "mcap", str(folder), "--root", str(store))
    assert rc == 2 and "bad.mcap" in err
    assert not list(store.rglob("*.mcap"))


def test_success_audit_takes_a_folder(folder, capsys):
    from success.audit import main as audit_main

    rc = audit_main(["--root", str(folder), "--detector", "human", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    (folder.parent / "none").mkdir()
    assert audit_main(["--root", str(folder.parent / "none"), "--detector", "human"]) == 2
    assert "nor a folder of episode files" in capsys.readouterr().err


def test_export_and_import_list_their_formats(capsys):
    rc, _, err = run(capsys, "export")
    assert rc == 2 and "--format lerobot" in err and "--format foxglove" in err
    rc, out, _ = run(capsys, "import", "--help")
    assert rc == 0 and "--format mcap" in out
    rc, _, err = run(capsys, "export", "--format", "csv", "--root", ".")
    assert rc == 2 and "unknown --format 'csv'" in err


@pytest.fixture()
def damaged(folder):
    """The folder with a truncated episode file and a garbage one beside the good ones."""
    good = (folder / "ep0.mcap").read_bytes()
    (folder / "cut.mcap").write_bytes(good[: len(good) // 2])
    (folder / "junk.mcap").write_bytes(b"not an episode at all")
    return folder


@pytest.mark.parametrize(
    "argv",
    [
        ["list"],
        ["show", "ep-0"],
        ["export", "--format", "foxglove", "--out", "OUT"],
        ["export", "--format", "lerobot", "--out", "OUT"],
        ["export", "--format", "robomimic", "--out", "OUT/x.hdf5"],
    ],
    ids=lambda a: "-".join(a[:3]),
)
def test_unreadable_files_in_a_folder_are_an_error_or_skipped_by_name(
    damaged, tmp_path, capsys, argv
):
    """Such a folder listed '(3 of 3)' and exported with exit 0, silently; now one rule: an
    error naming the files (nothing written), or with --skip-unreadable each listed on stderr."""
    args = [str(tmp_path / "out" / a[4:]) if a.startswith("OUT") else a for a in argv]
    args[0:1] = [args[0], "--root", str(damaged)]
    err = _usage_error(capsys, *args)
    assert "cut.mcap" in err and "junk.mcap" in err and "--skip-unreadable" in err, err
    assert not (tmp_path / "out").exists()
    rc, out, err = run(capsys, *args, "--skip-unreadable")
    skipped = [line for line in err.splitlines() if line.startswith("skipped ")]
    assert {line.split(":")[0] for line in skipped} == {"skipped cut.mcap", "skipped junk.mcap"}
    if argv[0] == "list":
        assert rc == 0 and "(3 of 3)" in out, out
    elif argv[0] == "show":
        assert rc == 0 and "ep-0" in out
    else:  # synthetic episodes are not simulated: robomimic refuses them, by their own reason
        assert rc == 0 or (argv[2] == "robomimic" and "not simulated" in err), err
