from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus import config as cfglib
from bus.config import BusConfig
from bus.errors import ConfigError
from bus.flags import add_bus_flags, resolve


@dataclass(frozen=True)
class Demo:
    """A service config for the test."""

    root: str = "/tmp/x"
    episodes: int = 10
    rate_hz: float = 20.0
    cameras: tuple[str, ...] = ()


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_bus_flags(p)
    return p.parse_args(argv)


def test_layers_defaults_toml_overrides(tmp_path: Path) -> None:
    f = tmp_path / "x.toml"
    f.write_text('[demo]\nepisodes = 5\ncameras = ["agentview"]\n[bus]\nfleet = "lab"\n')
    r = resolve(
        parse(["--config", str(f), "--set", "demo.rate_hz=10", "--connect", "tcp/1.2.3.4:7447"])
    )
    demo = cfglib.load(Demo, r.data, "demo")
    assert demo == Demo(episodes=5, rate_hz=10.0, cameras=("agentview",))
    assert r.bus.fleet == "lab" and r.bus.connect == ("tcp/1.2.3.4:7447",)


def test_unknown_key_is_an_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="'episods'"):
        cfglib.load(Demo, {"demo": {"episods": 3}}, "demo")
    f = tmp_path / "x.toml"
    f.write_text("[bus]\nmoed = 'peer'\n")
    with pytest.raises(ConfigError, match="bus.*'moed'"):
        resolve(parse(["--config", str(f)]))


def test_type_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match="demo.episodes"):
        cfglib.load(Demo, {"demo": {"episodes": "many"}}, "demo")
    with pytest.raises(ConfigError, match="mode"):
        cfglib.load(BusConfig, {"bus": {"mode": "server"}}, "bus")


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        resolve(parse(["--config", str(tmp_path / "none.toml")]))
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        resolve(parse(["--config", str(bad)]))
    with pytest.raises(ConfigError, match="expected a .toml"):
        resolve(parse(["--config", str(tmp_path / "x.yaml")]))


def test_default_endpoints() -> None:
    assert BusConfig().endpoints() == (("tcp/127.0.0.1:7447",), ())
    assert BusConfig(mode="router").endpoints() == ((), ("tcp/127.0.0.1:7447",))
    assert BusConfig(listen=("tcp/127.0.0.1:1",)).endpoints() == ((), ("tcp/127.0.0.1:1",))
    with pytest.raises(ConfigError):
        BusConfig(fleet="a/b")


def test_config_hash_is_stable() -> None:
    assert cfglib.config_hash(Demo()) == cfglib.config_hash(Demo())
    assert cfglib.config_hash(Demo()) != cfglib.config_hash(Demo(episodes=11))
