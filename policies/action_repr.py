"""How a policy represents the rotation in its actions (``[policy] action_rotation``).

Cell actions (actors.sim.action_space) are ``[position (3), axis-angle (3), rest...]``. An
absolute target orientation as an axis-angle vector jumps where its angle crosses pi (the vector
flips to the antipode: the same pose, a far-apart regression target), so the reference learns
absolute rotations as 6-D: the first two rows of the rotation matrix (Zhou et al. 2019), mapped
back by Gram-Schmidt. ``ActionRepr`` does that for dims 3:6:

* ``axis_angle`` (default): the cell's actions as they are (Da dims);
* ``rotation_6d``: ``[position, 6-D rotation, rest]`` (Da + 3 dims): ``encode`` before the
  normaliser (training batches and the statistics it is fitted on), ``decode`` after sampling.

Both directions are differentiable torch code (batched over any leading axes); the decoded
axis-angle has angle in [0, pi].
"""

from __future__ import annotations

import numpy as np
import torch

ACTION_ROTATIONS = ("axis_angle", "rotation_6d")


def rotvec_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues; exact near 0)."""
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    theta = theta2.sqrt()
    small = theta2 < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)  # sin t / t
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / (safe * safe))
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def matrix_to_rotvec(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle, angle in [0, pi] (through the unit
    quaternion of largest-pivot form, robust at every angle)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 |q_i|^2 candidates for (w, x, y, z); the largest is the stable pivot
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    ).clamp_min(0)
    d = [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]]
    s = [m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]]
    cand = torch.stack(
        [
            torch.stack([sq[..., 0], d[0], d[1], d[2]], -1),
            torch.stack([d[0], sq[..., 1], s[0], s[1]], -1),
            torch.stack([d[1], s[0], sq[..., 2], s[2]], -1),
            torch.stack([d[2], s[1], s[2], sq[..., 3]], -1),
        ],
        -2,
    )  # (..., 4, 4): row i is 4 q_i q, exact for the pivot row
    pivot = sq.argmax(-1)
    q = torch.gather(cand, -2, pivot[..., None, None].expand(*pivot.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0: angle in [0, pi]
    w, xyz = q[..., 0], q[..., 1:]
    sin_half = xyz.norm(dim=-1)
    angle = 2 * torch.atan2(sin_half, w)
    scale = torch.where(sin_half < 1e-7, 2 / w.clamp_min(1e-12), angle / sin_half.clamp_min(1e-12))
    return xyz * scale[..., None]


def matrix_to_6d(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two rows."""
    return m[..., :2, :].reshape(*m.shape[:-2], 6)


def six_d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (any 6-D input gives a rotation)."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], -2)


class ActionRepr:
    """The policy-side form of ``action_dim``-dim cell actions under ``rotation``."""

    def __init__(self, rotation: str, action_dim: int):
        if rotation not in ACTION_ROTATIONS:
            raise ValueError(f"action_rotation must be one of {ACTION_ROTATIONS}, got {rotation!r}")
        if rotation == "rotation_6d" and action_dim < 6:
            raise ValueError(
                f"action_rotation rotation_6d needs actions [position, axis-angle, "
                f"...] (>= 6 dims), these have {action_dim}"
            )
        self.rotation, self.cell_dim = rotation, int(action_dim)
        self.dim = self.cell_dim + (3 if rotation == "rotation_6d" else 0)
        """Dims the policy models."""

    def encode(self, a: torch.Tensor) -> torch.Tensor:
        """(..., cell_dim) cell actions -> (..., dim)."""
        if self.rotation == "axis_angle":
            return a
        six = matrix_to_6d(rotvec_to_matrix(a[..., 3:6]))
        return torch.cat([a[..., :3], six, a[..., 6:]], -1)

    def decode(self, x: torch.Tensor) -> torch.Tensor:
        """(..., dim) -> (..., cell_dim) cell actions."""
        if self.rotation == "axis_angle":
            return x
        rot = matrix_to_rotvec(six_d_to_matrix(x[..., 3:9]))
        return torch.cat([x[..., :3], rot, x[..., 9:]], -1)

    def encode_np(self, a: np.ndarray) -> np.ndarray:
        """``encode`` of a float numpy array (e.g. the normaliser's statistics data)."""
        return (
            self.encode(torch.as_tensor(np.asarray(a, dtype=np.float64)))
            .numpy()
            .astype(np.asarray(a).dtype)
        )
