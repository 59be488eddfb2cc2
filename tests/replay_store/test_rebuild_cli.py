"""Reindex from files, quarantine of leftovers, and the ``autoil episodes`` tools (no bus)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from autoil.commands.episodes_cmd import main as episodes_main
from bus.keys import Keys
from bus.messages import EpisodeQuery, Tag
from episodes.format import write_episode
from episodes.store_client import episode_chunks
from episodes.synthetic import synthetic_episode
from replay_store.config import Layout, StoreConfig
from replay_store.index import Index
from replay_store.ingest import Ingestor
from replay_store.rebuild import TagLog, startup_scan


def populate(root: Path, n: int = 3) -> None:
    """Ingest ``n`` episodes through the real Ingestor and record tags like the service does."""
    layout = Layout(root)
    layout.make_dirs()
    announced: list = []
    with Index(layout.index_path) as index:
        ing = Ingestor(
            StoreConfig(root=str(root)), Keys(), index, announced.append, lambda *a: None
        )
        for i in range(n):
            for chunk in episode_chunks(synthetic_episode(f"ep-{i}", 12, seed=i), 5):
                ack = ing.handle(Keys().ingest("cell-0", chunk.episode_id, chunk.seq), chunk)
            assert ack.status == "committed"
        log = TagLog(layout.tags_log)
        for eid, label in (("ep-0", "failure"), ("ep-0", "success"), ("ep-1", "failure")):
            tag = Tag(episode_id=eid, label=label, score=0.5, detector="env")  # type: ignore
            now = time.time_ns()
            log.append(tag, now)
            index.add_tag(tag, now)
    assert len(announced) == n


def listing(root: Path, capsys: pytest.CaptureFixture[str], *flags: str) -> list[dict]:
    capsys.readouterr()
    assert episodes_main(["list", "--root", str(root), "--json", *flags]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def test_list_show_verify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    populate(tmp_path)
    rows = listing(tmp_path, capsys)
    assert [r["episode_id"] for r in rows] == ["ep-0", "ep-1", "ep-2"]
    assert rows[0]["latest_tag"] == {"label": "success", "score": 0.5, "detector": "env"}
    assert rows[2]["latest_tag"] is None and rows[0]["path"] == "episodes/Lift/ep-0.mcap"
    assert {"seed", "round", "extra", "size_bytes", "sha256", "control_hz"} <= set(rows[0])
    assert [r["episode_id"] for r in listing(tmp_path, capsys, "--label", "failure")] == ["ep-1"]
    assert episodes_main(["show", "--root", str(tmp_path), "ep-0"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["steps"] == 12 and len(shown["tags"]) == 2
    assert shown["arrays"]["obs/robot0_eef_pos"]["shape"] == [12, 3]
    assert episodes_main(["verify", "--root", str(tmp_path)]) == 0
    path = tmp_path / "episodes" / "Lift" / "ep-1.mcap"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    capsys.readouterr()
    assert episodes_main(["verify", "--root", str(tmp_path)]) == 1
    assert "ep-1" in capsys.readouterr().out


def test_reindex_from_files_keeps_tags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    populate(tmp_path)
    before = listing(tmp_path, capsys)
    (tmp_path / "episodes" / "Lift" / "ep-9.mcap.partial").write_bytes(b"half")
    (tmp_path / "episodes" / "Lift" / "junk.mcap").write_bytes(b"not an mcap file")
    with open(tmp_path / "tags.jsonl", "a") as f:
        f.write('{"episode_id": "ep-2", "label": "succ')  # torn last line
    assert episodes_main(["reindex", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "quarantined episodes/Lift/ep-9.mcap.partial" in out and "3 tag(s)" in out
    assert listing(tmp_path, capsys) == before  # commit times kept from the old index
    for p in tmp_path.glob("index.sqlite*"):
        p.unlink()
    assert episodes_main(["reindex", "--root", str(tmp_path)]) == 0
    after = listing(tmp_path, capsys)

    def drop(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "committed_unix_ns"} for r in rows]

    assert sorted(drop(after), key=lambda r: r["episode_id"]) == drop(before)
    assert (tmp_path / "quarantine" / "episodes" / "Lift" / "ep-9.mcap.partial").exists()
    assert (tmp_path / "quarantine" / "episodes" / "Lift" / "junk.mcap").exists()
    assert episodes_main(["verify", "--root", str(tmp_path)]) == 0


def test_startup_scan_indexes_stray_files(tmp_path: Path) -> None:
    layout = Layout(tmp_path)
    layout.make_dirs()
    ep = synthetic_episode("ep-stray", 4)
    write_episode(layout.episode("Lift", "ep-stray"), ep)  # renamed, then crashed before indexing
    layout.episode("Lift", "ep-half").with_suffix(".mcap.partial").write_bytes(b"x")
    with Index(layout.index_path) as index:
        report = startup_scan(layout, index)
        assert report.episodes == 1 and report.quarantined == ["episodes/Lift/ep-half.mcap.partial"]
        rows, total = index.query(EpisodeQuery())
        assert total == 1 and rows[0]["episode_id"] == "ep-stray"
