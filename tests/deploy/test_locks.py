"""requirements/*.lock (what `make setup` installs, with --no-deps) agree with pyproject.toml's
pins and with what is installed: a pin changed in one place and not the other fails here."""

from __future__ import annotations

import importlib.metadata as md
import re
import subprocess
import sys
import tomllib

from tests.conftest import REPO

LOCKS = [REPO / "requirements" / "heavy.lock", REPO / "requirements" / "rest.lock"]
PIN = re.compile(r"^([A-Za-z0-9_.\-]+)(?:\[[^\]]*\])?==([^;\s]+)")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _pins(lines: list[str]) -> dict[str, str]:
    out = {}
    for line in lines:
        m = PIN.match(line.strip())
        if m:
            out[_norm(m[1])] = m[2]
    return out


def _locked() -> dict[str, str]:
    seen: dict[str, str] = {}
    for path in LOCKS:
        pins = _pins(path.read_text().splitlines())
        both = set(pins) & set(seen)
        assert not both, f"{sorted(both)} in more than one lock (two concurrent pip runs)"
        seen.update(pins)
    return seen


def test_every_pyproject_pin_is_locked_at_the_same_version() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = _pins(
        project["dependencies"]
        + project["optional-dependencies"]["test"]
        + project["optional-dependencies"]["lerobot"]
    )
    wanted["robosuite"] = "1.5.2"  # installed without its dependencies: docs/dependencies.md
    locked = _locked()
    wrong = {n: (v, locked.get(n)) for n, v in wanted.items() if locked.get(n) != v}
    assert not wrong, f"pyproject pin vs lock: {wrong}"


def test_the_environment_is_the_lock() -> None:
    """What runs is what is locked (a stale .venv after a lock change fails), and nothing the
    installed packages need is missing beyond robosuite's two known extras."""
    locked = _locked()
    stale = {}
    for name, version in locked.items():
        try:
            have = md.version(name)
        except md.PackageNotFoundError:
            if name == "atheris" and not sys.platform.startswith("linux"):
                continue
            have = None
        if have is None or have.split("+")[0] != version:
            stale[name] = (version, have)
    assert not stale, f"lock vs installed (run `make setup`): {stale}"
    check = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True)
    known = (
        "robosuite 1.5.2 requires mink",
        "robosuite 1.5.2 requires opencv-python,",
        "No broken requirements",
    )
    problems = [x for x in check.stdout.splitlines() if x.strip() and not x.startswith(known)]
    assert not problems, problems
