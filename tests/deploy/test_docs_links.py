"""The docs stand alone in a clone: every relative Markdown link points at a file inside the
repository that exists (links to ../shared/... broke in a standalone clone)."""

from __future__ import annotations

import re
import subprocess

from tests.conftest import REPO

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def test_every_relative_link_resolves_inside_the_repository() -> None:
    files = subprocess.run(
        ["git", "ls-files", "*.md"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    assert "README.md" in files
    bad = []
    for name in files:
        path = REPO / name
        text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # not in code blocks
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a web page or an anchor
            resolved = (path.parent / target.split("#")[0]).resolve()
            if not resolved.is_relative_to(REPO.resolve()):
                bad.append(f"{name}: {target} (outside the repository)")
            elif not resolved.exists():
                bad.append(f"{name}: {target} (no such file)")
    assert not bad, "\n".join(bad)
