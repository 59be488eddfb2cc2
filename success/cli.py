"""``autoil success [train|audit|status]``: the service, or one of its tools.

autoil success [bus flags] [--detector TASK=NAME]     run the tagging service
autoil success train --root STORE [--out FILE]         fit the success classifier
autoil success audit --root STORE --detector NAME      confusion matrix vs ground truth
autoil success status [bus flags] [--json]             rolling rates and alarms
"""

from __future__ import annotations

import importlib

TOOLS = {"train": "success.train", "audit": "success.audit", "status": "success.status_cmd"}


def main(argv: list[str] | None = None) -> int:
    argv = list(argv or [])
    if argv and argv[0] in TOOLS:
        return int(importlib.import_module(TOOLS[argv[0]]).main(argv[1:]) or 0)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
    from success.service import main as service_main

    return service_main(argv)
