"""Every JSON5 file in broker_cfg/ loads as a Zenoh config; the loopback one runs a router."""

from __future__ import annotations

from pathlib import Path

import pytest
import zenoh

from bus.config import BusConfig
from bus.session import Bus, zenoh_config
from tests.conftest import REPO, free_port

FILES = sorted((REPO / "broker_cfg").glob("*.json5"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_broker_configs_parse(path: Path) -> None:
    zenoh_config(BusConfig(zenoh_config=str(path)))


def test_router_from_file_and_client(tmp_path: Path) -> None:
    port = free_port()
    text = (REPO / "broker_cfg" / "loopback-router.json5").read_text().replace("7447", str(port))
    f = tmp_path / "r.json5"
    f.write_text(text)
    with Bus(BusConfig(mode="router", zenoh_config=str(f)), "router", "r"), Bus(
        BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)), "c", "c1"
    ) as client:
        assert ("router", "r") in client.alive()


def test_bad_zenoh_file_is_a_config_error(tmp_path: Path) -> None:
    from bus.errors import ConfigError

    f = tmp_path / "bad.json5"
    f.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        zenoh_config(BusConfig(zenoh_config=str(f)))
    assert zenoh  # imported for the real library
