"""``autoil viewer`` (autoil/commands/viewer_cmd.py) as a user runs it."""

from __future__ import annotations

from tests.conftest import free_port


def test_a_viewer_against_nothing_says_so_and_fails(tmp_path) -> None:
    """``autoil viewer`` pointed where no fleet runs logged "0 samples" and exited 0."""
    import subprocess
    import sys

    from tests.conftest import REPO

    ep = f"tcp/127.0.0.1:{free_port()}"
    argv = ["viewer", "--save", str(tmp_path / "t.rrd"), "--duration", "2", "--connect", ep]
    res = subprocess.run(
        [sys.executable, "-m", "autoil.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"no process of fleet 'default' was seen at {ep}" in res.stderr
