"""The scene model: an MLP that maps one encoder feature to one 3D scene coordinate.

Applied per feature (a 1x1 convolution in the paper, a linear layer on (N, C) rows here).
It predicts a homogeneous 4-vector (x, y, z, h); the scene coordinate is (x, y, z) / h plus
the mean camera centre of the mapping poses, with h = softplus(.) kept in [h_min, h_max] so
that far points need only small outputs and the division never explodes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from ace0_core.common.errors import Ace0Error


@dataclass(frozen=True)
class HeadConfig:
    """Shape of the scene coordinate head."""

    in_dim: int = 64
    """Feature dimension of the encoder."""
    width: int = 256
    """Channels of every hidden layer."""
    num_blocks: int = 3
    """Residual blocks of two layers each between the input and output layers."""
    h_min: float = 0.01
    """Lower bound of the homogeneous coordinate: |scene coordinate - mean| <= |xyz| / h_min."""
    h_max: float = 4.0
    """Upper bound of the homogeneous coordinate."""

    @property
    def num_layers(self) -> int:
        return 1 + 2 * self.num_blocks + 2


HEAD_PRESETS = {
    # 9 layers of 128: about 10x cheaper than the paper's head per step, what a CPU without
    # bf16 hardware trains in minutes.
    "cpu": HeadConfig(width=128, num_blocks=3),
    # The paper's head: 9 layers, 512 channels (~4 MB in fp16).
    "paper": HeadConfig(width=512, num_blocks=3),
}


class _ResidualBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.fc2(F.relu(self.fc1(x))))


def seeded_head(config: HeadConfig, seed: int, mean=None) -> "SceneCoordinateHead":
    """A freshly initialised head that depends only on `seed` (not on what ran before)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return SceneCoordinateHead(config, mean=mean)


class SceneCoordinateHead(nn.Module):
    """Features (N, C) -> scene coordinates (N, 3) in world units."""

    def __init__(self, config: HeadConfig = HeadConfig(), mean: torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.input = nn.Linear(config.in_dim, w)
        self.blocks = nn.ModuleList(_ResidualBlock(w) for _ in range(config.num_blocks))
        self.out_hidden = nn.Linear(w, w)
        self.out = nn.Linear(w, 4)
        self.register_buffer("mean", torch.zeros(3) if mean is None else torch.as_tensor(mean, dtype=torch.float32))
        # softplus(raw_h) starts near 1 so the first predictions sit at the mean camera centre.
        with torch.no_grad():
            self.out.bias[3] = 0.5413  # softplus^-1(1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.input(features))  # (N, W)
        for block in self.blocks:
            x = block(x)
        hidden = F.relu(self.out_hidden(x))
        # The output layer runs in fp32 even under autocast: bf16 keeps 8 significant bits,
        # which would quantise a coordinate 2 units from the mean to 1.5 cm steps.
        with torch.autocast(hidden.device.type, enabled=False):
            out = self.out(hidden.float())  # (N, 4)
        h = F.softplus(out[:, 3:]).clamp(self.config.h_min, self.config.h_max)  # (N, 1)
        return out[:, :3] / h + self.mean

    def predict_map(self, feature_map: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
        """Dense prediction: (C, h, w) -> (h * w, 3) scene coordinates, row-major cells."""
        rows = feature_map.flatten(1).T  # (h*w, C)
        param = next(self.parameters())
        out = [self(rows[i : i + chunk].to(param.device, param.dtype)) for i in range(0, len(rows), chunk)]
        return torch.cat(out)

    def save(self, path: Path, extra: dict | None = None) -> None:
        """Save weights (fp16) with the config and `extra` metadata (e.g. the encoder's name)."""
        import io

        from ace0_core.io.files import atomic_write_bytes

        state = {k: (v.half() if v.is_floating_point() and k != "mean" else v) for k, v in self.state_dict().items()}
        buf = io.BytesIO()
        torch.save({"config": asdict(self.config), "state_dict": state, "extra": extra or {}}, buf)
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path, device: str | torch.device = "cpu") -> tuple["SceneCoordinateHead", dict]:
        """Load a head saved by `save`: -> (head in fp32 on `device`, extra metadata)."""
        path = Path(path)
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            head = cls(HeadConfig(**blob["config"]))
            head.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()})
        except FileNotFoundError:
            raise Ace0Error(
                f"no scene model at {path}: pass the --model folder written by `ace0 map` or `ace0 reconstruct`"
            ) from None
        except Exception as err:  # noqa: BLE001 - any unreadable file gets the same one-line message
            raise Ace0Error(
                f"{path} is not a readable ACE0 scene model ({type(err).__name__}): re-create it with `ace0 map`"
            ) from None
        return head.to(device).eval(), blob.get("extra", {})

    def round_to_fp16(self) -> "SceneCoordinateHead":
        """Round the weights to fp16 precision in place, so predictions equal a saved-and-loaded copy."""
        with torch.no_grad():
            for name, tensor in self.state_dict().items():
                if tensor.is_floating_point() and name != "mean":
                    tensor.copy_(tensor.half().float())
        return self
