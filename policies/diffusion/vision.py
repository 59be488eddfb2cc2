"""Image encoder of Diffusion Policy, written from scratch (no torchvision).

Per camera: ResNet-18 trunk (no pretrained weights, no avg-pool / fc) with every BatchNorm
replaced by GroupNorm(C // 16 groups) -> spatial softmax (32 keypoints: expected x, y in
[-1, 1]) -> Linear(64 -> 64). Images are cropped (random in training, centred in eval) first.

Shapes: (N,3,H,W) float in [-1,1] -> (N, feature_dim).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(c // 16, c)


class BasicBlock(nn.Module):
    """Two 3x3 convs with GroupNorm; 1x1 strided projection on the skip when the shape changes."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        skip = x if self.downsample is None else self.downsample(x)
        return F.relu(out + skip)


class ResNet18Trunk(nn.Sequential):
    """(N,3,H,W) -> (N,512,ceil(H/32),ceil(W/32))."""

    def __init__(self, in_channels: int = 3):
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False),
            _gn(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        ]
        c = 64
        for width, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers.append(nn.Sequential(BasicBlock(c, width, stride), BasicBlock(width, width)))
            c = width
        super().__init__(*layers)


class SpatialSoftmax(nn.Module):
    """(N,C,H,W) -> (N, 2K): 1x1 conv to K maps, softmax over pixels, expected (x, y) each."""

    def __init__(self, c_in: int, h: int, w: int, num_kp: int = 32, temperature: float = 1.0):
        super().__init__()
        self.keypoints = nn.Conv2d(c_in, num_kp, 1)
        self.temperature = temperature
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("pos", torch.stack([xs.reshape(-1), ys.reshape(-1)], -1), False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(x).flatten(2)  # N,K,HW
        attn = torch.softmax(maps / self.temperature, dim=-1)
        return (attn @ self.pos.to(attn.dtype)).flatten(1)  # N,K*2


def crop(
    images: torch.Tensor,
    hw: tuple[int, int],
    generator: torch.Generator | None = None,
    random: bool = True,
) -> torch.Tensor:
    """(N,C,H,W) -> (N,C,h,w): an independent random window per image, or the centre window."""
    n, _, h_in, w_in = images.shape
    h, w = hw
    if (h, w) == (h_in, w_in):
        return images
    if not random:
        top, left = (h_in - h) // 2, (w_in - w) // 2
        return images[:, :, top : top + h, left : left + w]
    dev = images.device
    top = torch.randint(0, h_in - h + 1, (n,), generator=generator).to(dev)
    left = torch.randint(0, w_in - w + 1, (n,), generator=generator).to(dev)
    rows = (top[:, None] + torch.arange(h, device=dev))[:, None, :, None]  # N,1,h,1
    cols = (left[:, None] + torch.arange(w, device=dev))[:, None, None, :]  # N,1,1,w
    idx = torch.arange(n, device=dev)[:, None, None, None]
    return images.permute(0, 2, 3, 1)[idx, rows, cols].squeeze(1).permute(0, 3, 1, 2)


class ImageEncoder(nn.Module):
    """One camera: crop -> ResNet-18 (GroupNorm) -> spatial softmax -> Linear;
    (N,3,H,W) -> (N,F)."""

    def __init__(
        self, crop_hw: tuple[int, int] = (76, 76), num_kp: int = 32, feature_dim: int = 64
    ):
        super().__init__()
        self.crop_hw = tuple(crop_hw)
        self.trunk = ResNet18Trunk()
        fh, fw = (-(-crop_hw[0] // 32), -(-crop_hw[1] // 32))
        self.pool = SpatialSoftmax(512, fh, fw, num_kp)
        self.proj = nn.Linear(num_kp * 2, feature_dim)

    def forward(
        self, images: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        x = crop(images, self.crop_hw, generator, random=self.training)
        return self.proj(self.pool(self.trunk(x)))
