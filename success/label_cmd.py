"""``autoil label``: the human success detector's queue — a person labels episodes one by one.

    autoil label --root STORE [--task Lift] [--png-dir DIR] [--ascii] [--connect tcp/H:P]

Shows the next episode of the store root without a tag of ``--detector`` (default ``human``):
its metadata (not the simulator's verdict, which would bias the person) and its final frames
rendered in the terminal (ANSI colour half-blocks; ``--ascii`` for plain characters), and with
``--png-dir`` saves them as a PNG and prints its path. Then asks ``[s]uccess/[f]ailure/[k]skip/
[q]uit`` on stdin (one answer per line; end of input = quit).

Where labels go: without bus flags they are appended to ``STORE/tags.jsonl`` in the store's own
format (a stopped store's index learns them on ``autoil episodes reindex``; audit and train read
the log directly). With ``--connect``/``--listen`` they are published as ``Tag`` on
``tags/{episode_id}`` instead, and the running store records them (log and index) itself.
"""

from __future__ import annotations

import argparse
import getpass
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from bus.errors import BusError, ConfigError, MessageError
from bus.flags import add_bus_flags, resolve, setup_logging
from bus.keys import check_id
from bus.messages import Tag
from episodes.format import Episode, EpisodeFileError
from success.detectors.base import final_frames
from success.store_root import EpisodeRef, StoreRoot

RAMP = " .:-=+*#%@"


def _resample(img: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Nearest-neighbour (rows, cols, 3) of an (H,W,3) image."""
    h, w = img.shape[:2]
    return img[np.linspace(0, h - 1, rows).astype(int)][:, np.linspace(0, w - 1, cols).astype(int)]


def render_ansi(img: np.ndarray, width: int) -> str:
    """(H,W,3) uint8 -> ``width`` columns of 24-bit colour half blocks (two rows per line)."""
    h, w = img.shape[:2]
    rows = max(2, int(round(h * width / w)) // 2 * 2)
    small = _resample(img, rows, width)
    lines = []
    for top, bot in zip(small[0::2], small[1::2]):
        cells = [
            f"\x1b[38;2;{t[0]};{t[1]};{t[2]}m\x1b[48;2;{b[0]};{b[1]};{b[2]}m\u2580"
            for t, b in zip(top, bot)
        ]
        lines.append("".join(cells) + "\x1b[0m")
    return "\n".join(lines)


def render_ascii(img: np.ndarray, width: int) -> str:
    """(H,W,3) uint8 -> ``width`` columns of a luminance ramp (rows halved for character shape)."""
    h, w = img.shape[:2]
    rows = max(1, int(round(h * width / w / 2)))
    small = _resample(img, rows, width)
    lum = small.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    idx = np.clip((lum / 256.0 * len(RAMP)).astype(int), 0, len(RAMP) - 1)
    return "\n".join("".join(RAMP[i] for i in row) for row in idx)


def save_png(frames: np.ndarray, path: Path, scale: int = 4) -> Path:
    """The frames (n,H,W,3) side by side, upscaled ``scale`` times, as a PNG at ``path``."""
    from PIL import Image

    strip = np.concatenate(list(frames), axis=1).repeat(scale, 0).repeat(scale, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(strip).save(path)
    return path


def queue(root: StoreRoot, detector: str, task: str | None) -> Iterator[EpisodeRef]:
    """Episodes without a tag of ``detector``, oldest commit first."""
    done = set(root.latest_tags(detector))
    return (ref for ref in root.episodes(task) if ref.episode_id not in done)


def show(episode: Episode, args: argparse.Namespace, out: TextIO) -> None:
    m = episode.meta
    print(
        f"\nepisode {m.episode_id}: task {m.task}, cell {m.cell}, source {m.source}, "
        f"policy {m.policy_version}, {m.n_steps} steps, round {m.round}",
        file=out,
    )
    frames = final_frames(episode, args.camera, min(args.frames, m.n_steps))
    draw = render_ascii if args.ascii else render_ansi
    parts = [draw(f, args.width).split("\n") for f in frames]
    print("\n".join("  ".join(row) for row in zip(*parts)), file=out)
    if args.png_dir:
        print(f"final frames: {save_png(frames, args.png_dir / f'{m.episode_id}.png')}", file=out)


def ask(inp: TextIO, out: TextIO) -> str:
    """``s``, ``f``, ``k`` or ``q`` from the next valid line; ``q`` at end of input."""
    while True:
        print("[s]uccess/[f]ailure/[k]skip/[q]uit? ", end="", file=out, flush=True)
        line = inp.readline()
        if not line:
            return "q"
        answer = line.strip().lower()[:1]
        if answer in ("s", "f", "k", "q"):
            return answer
        print(f"  {line.strip()!r}: please answer s, f, k or q", file=out)


def label_loop(
    root: StoreRoot,
    args: argparse.Namespace,
    record: Callable[[Tag], None],
    inp: TextIO,
    out: TextIO,
) -> dict[str, int]:
    """Ask about each queued episode until the queue ends, ``--limit`` or quit; the counts."""
    counts = {"success": 0, "failure": 0, "skipped": 0, "unreadable": 0}
    for ref in queue(root, args.detector, args.task):
        if args.limit is not None and counts["success"] + counts["failure"] >= args.limit:
            break
        try:
            episode = root.read(ref)
            show(episode, args, out)
        except (EpisodeFileError, MessageError) as exc:
            print(f"\nepisode {ref.episode_id}: unreadable ({exc}); skipped", file=out)
            counts["unreadable"] += 1
            continue
        answer = ask(inp, out)
        if answer == "q":
            break
        if answer == "k":
            counts["skipped"] += 1
            continue
        label = "success" if answer == "s" else "failure"
        record(
            Tag(
                episode_id=ref.episode_id,
                label=label,
                score=1.0 if label == "success" else 0.0,
                detector=args.detector,
                detector_version="1",
                t_unix_ns=time.time_ns(),
                reason=f"labelled by {args.operator}",
                cell=ref.cell,
                policy_version=ref.policy_version,
            )
        )
        counts[label] += 1
    return counts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoil label", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root",
        required=True,
        type=Path,
        help="store root or any folder of episode files (read offline)",
    )
    p.add_argument("--detector", default="human", help="tag detector name to record")
    p.add_argument("--task", help="only this task's episodes")
    p.add_argument("--camera", default="agentview_image")
    p.add_argument("--frames", type=int, default=2, help="final frames to show")
    p.add_argument("--width", type=int, default=32, help="terminal columns per frame")
    p.add_argument("--ascii", action="store_true", help="plain characters, no ANSI colour")
    p.add_argument("--png-dir", type=Path, help="also save the final frames as PNG here")
    p.add_argument("--limit", type=int, help="stop after this many labels")
    p.add_argument("--operator", default=getpass.getuser(), help="who labels (in the reason)")
    add_bus_flags(p)
    return p


def main(
    argv: list[str] | None = None, inp: TextIO | None = None, out: TextIO | None = None
) -> int:
    args = build_parser().parse_args(argv)
    inp, out = inp or sys.stdin, out or sys.stdout
    setup_logging(args.verbose - 1)
    try:
        check_id(args.detector, "detector")
        root = StoreRoot(args.root)
        if not (args.connect or args.listen):
            counts = label_loop(root, args, root.append_tag, inp, out)
        else:
            from bus.session import Bus

            with Bus(resolve(args).bus, "label", f"label-{time.time_ns()}") as bus:
                time.sleep(0.5)  # let the session reach the store before the first tag
                counts = label_loop(
                    root, args, lambda t: bus.put(bus.keys.tag(t.episode_id), t), inp, out
                )
                time.sleep(0.2)
    except (BusError, ConfigError, FileNotFoundError, MessageError) as exc:
        print(f"autoil label: {exc}", file=sys.stderr)
        return 2
    print(
        f"\nlabelled {counts['success']} success, {counts['failure']} failure; "
        f"skipped {counts['skipped']}, unreadable {counts['unreadable']}",
        file=out,
    )
    return 0
