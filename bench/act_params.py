"""ACT's architecture against LeRobot's port, side by side: parameters by part, same sizes.

    .venv/bin/python bench/act_params.py [--lerobot-python .venv-lerobot/bin/python]

Builds autoil's ACT (policies.act.model) and, through bench/act_reference.py in a Python that
has lerobot 0.4.4, LeRobot's, for two configurations — low-dim (a 19-D state, as the Lift configs
use) and one 84x84 camera + a 9-D robot state — with the reference sizes (d 512, 8 heads, FF 3200,
4 encoder + 4 CVAE-encoder layers, latent 32), chunk 16 and 7 decoder layers; prints a Markdown
table per configuration (what differs and why is in the table's notes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from policies.act.model import ACTModel, ACTModelConfig

HERE = Path(__file__).resolve().parent


def count(*modules) -> int:
    return sum(p.numel() for m in modules if m is not None for p in m.parameters())


def ours(state_dim: int, action_dim: int, cameras: tuple[str, ...]) -> dict[str, int]:
    m = ACTModel(ACTModelConfig(chunk_size=16, n_decoder_layers=7), state_dim, action_dim, cameras)
    return {
        "cvae_encoder_layers": count(m.vae_layers),
        "cvae_projections": count(m.vae_cls, m.vae_state, m.vae_action, m.vae_out),
        "encoder_layers": count(m.encoder),
        "decoder_layers": count(m.decoder, m.decoder_norm),
        "input_projections": count(m.state_in, m.latent_in, m.image_proj),
        "positions_and_queries": count(m.pos_1d, m.queries),
        "action_head": count(m.head),
        "backbone": count(m.backbones),
        "total": count(m),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--lerobot-python", default=str(HERE.parent / ".venv-lerobot/bin/python"))
    args = p.parse_args()
    if not Path(args.lerobot_python).exists():
        print(
            f"no {args.lerobot_python}: make lerobot-venv, or pass --lerobot-python",
            file=sys.stderr,
        )
        return 2
    for name, state, cams, ref_args in (
        ("low-dim, 19-D state", 19, (), []),
        ("84x84 camera + 9-D state", 9, ("cam",), ["--camera", "84", "84"]),
    ):
        ref = json.loads(
            subprocess.run(
                [
                    args.lerobot_python,
                    str(HERE / "act_reference.py"),
                    "--state-dim",
                    str(state),
                    "--action-dim",
                    "7",
                    "--chunk",
                    "16",
                    "--decoder-layers",
                    "7",
                    *ref_args,
                ],
                capture_output=True,
                text=True,
                check=True,
            )
            .stdout.strip()
            .splitlines()[-1]
        )
        mine = ours(state, 7, cams)
        print(f"\n{name}\n\n| part | autoil | LeRobot | difference |\n|---|---|---|---|")
        for part in mine:
            print(f"| {part} | {mine[part]:,} | {ref[part]:,} | {mine[part] - ref[part]:+,} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
