"""``autoil label``: answers fed on stdin become ``human`` tags in the store's tag log."""

from __future__ import annotations

import io
from pathlib import Path

from success.audit import audit
from success.config import SuccessConfig
from success.label_cmd import main as label_main
from success.store_root import StoreRoot
from tests.success.conftest import N_EPISODES


def test_labels_from_stdin(lift_root: Path, tmp_path: Path) -> None:
    out = io.StringIO()
    png_dir = tmp_path / "png"
    rc = label_main(
        ["--root", str(lift_root), "--png-dir", str(png_dir), "--operator", "ann"],
        inp=io.StringIO("s\nwhat\nf\nk\nq\n"),
        out=out,
    )
    text = out.getvalue()
    assert rc == 0 and "please answer s, f, k or q" in text and "\x1b[38;2;" in text
    assert "labelled 1 success, 1 failure; skipped 1" in text
    assert len(list(png_dir.glob("*.png"))) == 4  # s, f, k, and the one quit at
    human = StoreRoot(lift_root).latest_tags("human")
    assert sorted(t.label for t in human.values()) == ["failure", "success"]
    assert all(t.reason == "labelled by ann" for t in human.values())
    # the queue goes on where it stopped: the two labelled episodes are not asked again
    out2 = io.StringIO()
    assert label_main(["--root", str(lift_root), "--ascii"], inp=io.StringIO(""), out=out2) == 0
    first = out2.getvalue().split("episode ", 2)[1].split(":")[0]
    assert first not in human
    report = audit(StoreRoot(lift_root), "human", SuccessConfig())
    assert report["truth"] == "env" and report["n"] == 2 and report["untagged"] == N_EPISODES - 2


def test_labels_published_on_the_bus_reach_the_store(
    store_factory,
    lift_files,
) -> None:
    from episodes.format import read_episode
    from episodes.store_client import list_episodes, send_episode
    from tests.success.test_service import wait_until

    s = store_factory()
    episode = read_episode(lift_files[0])
    assert send_episode(s.client, episode).status == "committed"
    out = io.StringIO()
    rc = label_main(
        [
            "--root",
            str(s.root),
            "--ascii",
            "--connect",
            f"tcp/127.0.0.1:{s.port}",
            "--fleet",
            s.client.cfg.fleet,
        ],
        inp=io.StringIO("f\n"),
        out=out,
    )
    assert rc == 0 and "labelled 0 success, 1 failure" in out.getvalue()
    wait_until(lambda: list_episodes(s.client)[0].detector == "human")
    row = list_episodes(s.client)[0]
    history = s.service.index.tags(episode.meta.episode_id)
    assert row.label == "failure" and history[0]["detector"] == "human"
