"""Latency of one action chunk (B=1, To=2 -> Ta=8) with DDIM-10 and DDPM-100, p50 / p99.

Times ``DiffusionPolicy.predict_action`` (normalise, encode, the reverse process, unnormalise)
for the config's policy with random weights and a fitted normaliser on a 19-D low-dim
observation (or the config's cameras at 84x84). With ``--reference DIR`` (a checkout of
real-stanford/diffusion_policy; ``--reference-path`` for ``einops``, ``diffusers`` 0.11 and
``huggingface_hub`` installed with ``pip --target`` outside the project) the reference's low-dim
policy (``DiffusionUnetLowdimPolicy``, global conditioning, its diffusers DDIM / DDPM
schedulers with the same betas) is built with the same U-Net weights and a fitted normaliser
and timed interleaved with ours, chunk for chunk, in one process on the same thread count:
ratio = ours / reference (low-dim configs; the reference's image policy is not built here).

Run: ``.venv/bin/python bench/inference.py [--config configs/lift.toml] [--device cpu|cuda]
[--repeat 20] [--reference /tmp/dp --reference-path /tmp/refdeps]``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np
import torch

from bus.config import read_toml
from bus.messages import PolicySpec, TensorSpec
from learner.train import load_experiment
from policies.diffusion import DiffusionConfig, DiffusionPolicy

LOWDIM = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def build_policy(cfg: DiffusionConfig, image_hw: tuple[int, int] = (84, 84)) -> DiffusionPolicy:
    """An untrained policy of ``cfg`` for 7-D actions, low-dim keys of LOWDIM's sizes and
    ``image_hw`` cameras, its normaliser fitted on random data."""
    obs = {k: TensorSpec((LOWDIM.get(k, 3),), "float32") for k in cfg.obs_keys}
    obs |= {k: TensorSpec((*image_hw, 3), "uint8") for k in cfg.image_keys}
    policy = DiffusionPolicy(
        cfg,
        PolicySpec(
            obs=obs,
            action_dim=7,
            n_obs_steps=cfg.n_obs_steps,
            horizon=cfg.horizon,
            n_action_steps=cfg.n_action_steps,
        ),
    )
    rng = np.random.default_rng(0)
    policy.normalizer.fit(
        {k: rng.normal(size=(100, *obs[k].shape)) for k in cfg.obs_keys}
        | {"action": rng.uniform(-1, 1, (100, 7))}
    )
    return policy


def fake_obs(policy: DiffusionPolicy, b: int, t: int) -> dict[str, torch.Tensor]:
    """Random observations (B, T, ...) of the policy's spec: uint8 images, normal low-dim."""
    return {
        k: (
            torch.randint(0, 256, (b, t, *s.shape), dtype=torch.uint8)
            if s.dtype == "uint8"
            else torch.randn(b, t, *s.shape)
        )
        for k, s in policy.spec.obs.items()
    }


def make_policy(config_path: str, device: torch.device) -> DiffusionPolicy:
    return build_policy(load_experiment(read_toml(config_path)).policy).to(device).eval()


def make_reference(policy: DiffusionPolicy, sampler: str, steps: int) -> object:
    """The reference's low-dim policy with ``policy``'s U-Net weights and normaliser ranges."""
    import types

    sys.modules.setdefault("zarr", types.SimpleNamespace(Array=type("Array", (), {})))
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler
    from diffusers.schedulers.scheduling_ddpm import DDPMScheduler
    from diffusion_policy.model.common.normalizer import LinearNormalizer
    from diffusion_policy.policy.diffusion_unet_lowdim_policy import DiffusionUnetLowdimPolicy
    from train_step import build_reference  # bench/train_step.py: the weight mapping

    cfg = policy.config
    do = policy.obs_encoder.output_dim
    kind = {
        "num_train_timesteps": cfg.num_train_timesteps,
        "beta_schedule": cfg.beta_schedule,
        "clip_sample": cfg.clip_sample,
        "prediction_type": "epsilon",
    }
    scheduler = (
        DDIMScheduler(**kind, set_alpha_to_one=True, steps_offset=0)
        if sampler == "ddim"
        else DDPMScheduler(**kind, variance_type="fixed_small")
    )
    ref = DiffusionUnetLowdimPolicy(
        build_reference(policy.model, cfg, 7, do * cfg.n_obs_steps),
        scheduler,
        horizon=cfg.horizon,
        obs_dim=do,
        action_dim=7,
        n_action_steps=cfg.n_action_steps,
        n_obs_steps=cfg.n_obs_steps,
        num_inference_steps=steps,
        obs_as_global_cond=True,
    )
    rng = np.random.default_rng(0)
    normalizer = LinearNormalizer()
    normalizer.fit(
        {
            "obs": torch.tensor(rng.normal(size=(100, do)), dtype=torch.float32),
            "action": torch.tensor(rng.uniform(-1, 1, (100, 7)), dtype=torch.float32),
        }
    )
    ref.set_normalizer(normalizer)
    return ref.eval()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/lift.toml")
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reference", help="checkout of real-stanford/diffusion_policy")
    p.add_argument(
        "--reference-path",
        action="append",
        default=[],
        help="extra sys.path (einops, diffusers 0.11, huggingface_hub)",
    )
    args = p.parse_args(argv)
    if args.reference:
        sys.path.insert(0, args.reference)  # its packages after ours: our numpy, torch, PIL win
        sys.path.extend(args.reference_path)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    policy = make_policy(args.config, dev)
    gen = torch.Generator().manual_seed(0)
    obs = {k: v.to(dev) for k, v in fake_obs(policy, 1, 2).items()}
    print(
        f"inference, {args.config}: down_dims {list(policy.config.down_dims)}, "
        f"{sum(x.numel() for x in policy.model.parameters()):,} U-Net parameters, B=1, "
        f"{args.device}, {args.threads} threads, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}"
    )
    for sampler, steps, repeat in (
        ("ddim", 10, args.repeat),
        ("ddpm", 100, max(3, args.repeat // 4)),
    ):
        runs = {"ours": lambda s=sampler, n=steps: policy.predict_action(obs, gen, s, n)}
        if args.reference:
            ref = make_reference(policy, sampler, steps).to(dev)
            flat = {"obs": torch.cat([obs[k] for k in policy.config.obs_keys], dim=-1).float()}
            runs["reference"] = lambda r=ref, f=flat: r.predict_action(f)
        times: dict[str, list[float]] = {name: [] for name in runs}
        with torch.no_grad():
            for i in range(repeat + 1):  # interleaved: the same load for both
                for name, run in runs.items():
                    if dev.type == "cuda":
                        torch.cuda.synchronize()
                    t0 = time.perf_counter()
                    run()
                    if dev.type == "cuda":
                        torch.cuda.synchronize()
                    if i:
                        times[name].append(time.perf_counter() - t0)
        for name, ts in times.items():
            p50, p99 = np.percentile(ts, 50) * 1e3, np.percentile(ts, 99) * 1e3
            print(
                f"  {sampler.upper()}-{steps:<3} {name:9} p50 {p50:8.1f} ms  p99 {p99:8.1f} ms  "
                f"({repeat} chunks)"
            )
        if "reference" in times:
            ratio = np.median(times["ours"]) / np.median(times["reference"])
            print(f"  {sampler.upper()}-{steps:<3} ratio ours / reference (median): {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
