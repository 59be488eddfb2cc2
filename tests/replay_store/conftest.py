"""Fixtures: a real store (in this process, real Zenoh on loopback) and a client bus."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus.config import BusConfig, free_port
from bus.session import Bus
from episodes.store_client import wait_for_store
from replay_store.config import StoreConfig
from replay_store.service import StoreService


@dataclass
class Running:
    service: StoreService
    store_bus: Bus
    client: Bus
    root: Path
    port: int


def client_config(port: int, fleet: str) -> BusConfig:
    return BusConfig(connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet, query_timeout_s=5.0)


@pytest.fixture
def store_factory(tmp_path: Path) -> Iterator:
    """``make(**store_config_overrides) -> Running``; everything is closed after the test."""
    opened: list[tuple[threading.Event, threading.Thread, StoreService, Bus, Bus]] = []

    def make(**overrides: object) -> Running:
        port = free_port()
        fleet = f"t{port}"
        root = tmp_path / f"store-{port}"
        cfg = StoreConfig(root=str(root), **overrides)  # type: ignore[arg-type]
        store_bus = Bus(
            BusConfig(listen=(f"tcp/127.0.0.1:{port}",), fleet=fleet, heartbeat_interval_s=0.2),
            "store",
            "store-0",
        )
        service = StoreService(cfg, store_bus)
        service.start()
        stop = threading.Event()
        thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
        thread.start()
        client = Bus(client_config(port, fleet), "test", f"client-{port}")
        opened.append((stop, thread, service, store_bus, client))
        wait_for_store(client)
        return Running(service, store_bus, client, root, port)

    yield make
    for stop, thread, service, store_bus, client in opened:
        client.close()
        stop.set()
        thread.join(timeout=5)
        store_bus.close()
        service.close()
