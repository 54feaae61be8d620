"""Pose and calibration refinement, trained jointly with the scene model during mapping."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def gram_schmidt(rot: torch.Tensor) -> torch.Tensor:
    """Nearest-looking rotation from (N, 3, 3) matrices: orthonormalise columns 1 and 2, cross for 3."""
    a, b = rot[..., :, 0], rot[..., :, 1]
    x = F.normalize(a, dim=-1)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


class PoseRefiner(nn.Module):
    """MLP that maps each mapping image's initial pose (12 numbers) to 12 additive offsets.

    6 layers of 128 channels with a skip from layer 1 to layer 3, offsets scaled by 0.1, the
    rotation re-orthonormalised (Gram-Schmidt). Sharing one network across all poses lets the
    weight decay of AdamW bias every pose towards small updates. Translations are handled in
    a normalised frame (centred on the mean camera, unit median distance) so the offset scale
    means the same in every scene. The last layer starts at zero: the refined poses start
    exactly at the initial ones.
    """

    def __init__(self, initial_c2w: torch.Tensor, width: int = 128) -> None:
        super().__init__()
        centres = initial_c2w[:, :3, 3]
        self.register_buffer("center", centres.mean(0))
        spread = (centres - centres.mean(0)).norm(dim=1).median()
        self.register_buffer("scale", torch.clamp(spread, min=1e-6))
        self.register_buffer("initial", self._normalise(initial_c2w))  # (N, 12)
        self.layers = nn.ModuleList([nn.Linear(12, width)] + [nn.Linear(width, width) for _ in range(4)])
        self.out = nn.Linear(width, 12)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def _normalise(self, c2w: torch.Tensor) -> torch.Tensor:
        rot = c2w[:, :3, :3].reshape(-1, 9)
        t = (c2w[:, :3, 3] - self.center) / self.scale
        return torch.cat([rot, t], dim=1)

    def forward(self) -> torch.Tensor:
        """The refined camera-to-world poses (N, 4, 4)."""
        x = self.initial
        h1 = F.relu(self.layers[0](x))
        h2 = F.relu(self.layers[1](h1))
        h = F.relu(self.layers[2](h2 + h1))  # the skip from layer 1 into layer 3
        for layer in self.layers[3:]:
            h = F.relu(layer(h))
        refined = x + 0.1 * self.out(h)  # (N, 12)
        rot = gram_schmidt(refined[:, :9].reshape(-1, 3, 3))
        t = refined[:, 9:] * self.scale + self.center
        n = len(x)
        pose = torch.zeros(n, 4, 4, dtype=x.dtype, device=x.device)
        pose[:, :3, :3] = rot
        pose[:, :3, 3] = t
        pose[:, 3, 3] = 1.0
        return pose


class FocalRefiner(nn.Module):
    """One scalar alpha shared by all images: f = f_init * (1 + alpha). Carried over rounds."""

    def __init__(self, alpha: float = 0.0) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.tensor(float(alpha)))

    def forward(self) -> torch.Tensor:
        """The focal scale factor (1 + alpha), a 0-d tensor."""
        return 1.0 + self.alpha
