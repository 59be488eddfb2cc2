"""Training-step time of our ConditionalUnet1D vs the reference's, same process, same batch.

One step = forward of the noise predictor on a noised batch, epsilon-MSE, backward, AdamW step,
for the config's U-Net (default configs/lift.toml: down_dims [256,512,1024], embedding 256,
Da 7, global cond To x 19) at batch 256. With ``--reference DIR`` (a checkout of
real-stanford/diffusion_policy with ``einops`` importable, e.g. ``--reference-path`` for a pip
``--target`` directory) the reference ConditionalUnet1D, built with the same hyper-parameters
and loaded with the same weights, is timed interleaved with ours; ratio = ours / reference.

Run: ``.venv/bin/python bench/train_step.py [--config configs/lift.toml] [--batch 256]
[--iters 5] [--device cpu|cuda] [--reference /tmp/dp --reference-path /tmp/refdeps]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import torch

from bus.config import read_toml
from learner.train import load_experiment
from policies.diffusion.unet import ConditionalUnet1D, n_parameters


def build_reference(ours: ConditionalUnet1D, cfg, da: int, gc: int) -> torch.nn.Module:
    from diffusion_policy.model.diffusion.conditional_unet1d import ConditionalUnet1D as Ref

    ref = Ref(
        input_dim=da,
        global_cond_dim=gc,
        diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
        down_dims=list(cfg.down_dims),
        kernel_size=cfg.kernel_size,
        n_groups=cfg.n_groups,
        cond_predict_scale=cfg.cond_predict_scale,
    )
    ours_sd = ours.state_dict()
    ref.load_state_dict(
        {k: ours_sd[k.replace(".block.", ".").replace(".conv.", ".")] for k in ref.state_dict()}
    )
    return ref


def step_fn(net: torch.nn.Module, reference: bool):
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)

    def step(x: torch.Tensor, t: torch.Tensor, g: torch.Tensor, eps: torch.Tensor) -> None:
        pred = net(x, t, global_cond=g) if reference else net(x, t, g)
        loss = torch.nn.functional.mse_loss(pred, eps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/lift.toml")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--obs-dim", type=int, default=19, help="Do per step (Lift low-dim: 19)")
    p.add_argument("--reference", help="checkout of real-stanford/diffusion_policy")
    p.add_argument("--reference-path", action="append", default=[], help="extra sys.path (einops)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_experiment(read_toml(args.config)).policy
    da, gc, dev = 7, args.obs_dim * cfg.n_obs_steps, torch.device(args.device)
    torch.manual_seed(0)
    ours = ConditionalUnet1D(
        da,
        gc,
        cfg.diffusion_step_embed_dim,
        cfg.down_dims,
        cfg.kernel_size,
        cfg.n_groups,
        cfg.cond_predict_scale,
    ).to(dev)
    nets = {"ours": step_fn(ours, False)}
    if args.reference:
        sys.path.insert(0, args.reference)  # its packages after ours: our numpy, torch, PIL win
        sys.path.extend(args.reference_path)
        ref = build_reference(ours, cfg, da, gc).to(dev)
        nets["reference"] = step_fn(ref, True)
    x = torch.randn(args.batch, cfg.horizon, da, device=dev)
    t = torch.randint(0, 100, (args.batch,), device=dev)
    g = torch.randn(args.batch, gc, device=dev)
    eps = torch.randn_like(x)
    times: dict[str, list[float]] = {k: [] for k in nets}
    for i in range(args.iters + 1):  # interleaved; the first round is warm-up
        for name, step in nets.items():
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            step(x, t, g, eps)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i:
                times[name].append(time.perf_counter() - t0)
    print(
        f"train step, {args.config}: down_dims {list(cfg.down_dims)}, {n_parameters(ours):,} "
        f"parameters, batch {args.batch}, {args.device}, {args.threads} threads, "
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}"
    )
    for name, ts in times.items():
        print(
            f"  {name:<9} median {statistics.median(ts) * 1e3:8.1f} ms  min {min(ts) * 1e3:8.1f} ms"
            f"  ({len(ts)} steps)"
        )
    if "reference" in times:
        ratio = statistics.median(times["ours"]) / statistics.median(times["reference"])
        print(f"  ratio ours / reference (median): {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
