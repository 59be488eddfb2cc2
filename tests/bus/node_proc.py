"""A tiny autoil process for the bus tests: echo queryable, event publisher, heartbeat.

``python -m tests.bus.node_proc ID MODE [bus flags]``; MODE ``serve`` ticks its heartbeat from
the main loop forever, ``hang`` stops ticking after one second (the main loop blocks).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from bus.flags import add_bus_flags, resolve
from bus.liveness import Heartbeat
from bus.messages import Ok
from bus.session import Bus


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("id")
    p.add_argument("behaviour", choices=("serve", "hang"))
    add_bus_flags(p)
    args = p.parse_args(argv)
    cfg = resolve(args).bus
    with Bus(cfg, "testnode", args.id) as bus:
        bus.queryable(
            f"{bus.keys.root}/test/echo/{args.id}",
            Ok,
            lambda _k, req: Ok(detail=f"echo:{req.detail}"),
        )
        hb = Heartbeat(bus)
        print("ready", flush=True)
        t0 = time.monotonic()
        n = 0
        while True:
            if args.behaviour == "hang" and time.monotonic() - t0 > 1.0:
                threading.Event().wait()  # the main loop is stuck; Zenoh's threads live on
            hb.tick()
            bus.put(f"{bus.keys.root}/test/events/{args.id}", Ok(detail=str(n)))
            n += 1
            time.sleep(0.1)


if __name__ == "__main__":
    sys.exit(main())
