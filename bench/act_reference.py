"""LeRobot's ACT (lerobot 0.4.4) parameter counts, by part, for bench/act_params.py.

Run by a Python that has lerobot (``make lerobot-venv``):

    .venv-lerobot/bin/python bench/act_reference.py --state-dim 9 --action-dim 7 --chunk 16 \\
        --decoder-layers 7 [--camera 84 84]

Prints one JSON object: part -> number of parameters (the backbone without pretrained weights).
"""

from __future__ import annotations

import argparse
import json

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--state-dim", type=int, required=True)
    p.add_argument("--action-dim", type=int, required=True)
    p.add_argument("--chunk", type=int, default=16)
    p.add_argument("--decoder-layers", type=int, default=7)
    p.add_argument("--camera", type=int, nargs=2, metavar=("H", "W"))
    args = p.parse_args()
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (args.state_dim,))}
    if args.camera:
        inputs["observation.images.cam"] = PolicyFeature(FeatureType.VISUAL, (3, *args.camera))
    else:  # LeRobot's ACT wants a camera or an environment state beside the robot state
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (1,))
    cfg = ACTConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (args.action_dim,))},
        chunk_size=args.chunk,
        n_action_steps=min(8, args.chunk),
        n_decoder_layers=args.decoder_layers,
        pretrained_backbone_weights=None,
    )
    m = ACTPolicy(cfg).model
    parts = {
        "cvae_encoder_layers": count(m.vae_encoder),
        "cvae_projections": sum(
            count(x)
            for x in (
                m.vae_encoder_cls_embed,
                m.vae_encoder_robot_state_input_proj,
                m.vae_encoder_action_input_proj,
                m.vae_encoder_latent_output_proj,
            )
        ),
        "encoder_layers": count(m.encoder),
        "decoder_layers": count(m.decoder),
        "input_projections": sum(
            count(x)
            for x in (
                m.encoder_robot_state_input_proj,
                m.encoder_latent_input_proj,
                *(
                    [m.encoder_env_state_input_proj]
                    if hasattr(m, "encoder_env_state_input_proj")
                    else []
                ),
                *([m.encoder_img_feat_input_proj] if args.camera else []),
            )
        ),
        "positions_and_queries": count(m.encoder_1d_feature_pos_embed) + count(m.decoder_pos_embed),
        "action_head": count(m.action_head),
        "backbone": count(m.backbone) if args.camera else 0,
    }
    parts["total"] = count(m)
    print(json.dumps(parts))


if __name__ == "__main__":
    main()
