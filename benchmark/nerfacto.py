"""nerfstudio's Nerfacto for the benchmark: the same model, but building it offline does not fail.

Nerfacto's constructor builds torchmetrics' LPIPS, whose AlexNet backbone loads torchvision's
ImageNet weights from the torch hub cache or downloads them; offline and without the cache
that raises and no Nerfacto can be built. Here the standard LPIPS is used whenever its
weights can be had; otherwise an `UnavailableLPIPS` scores NaN and carries the reason.
No other weights are ever substituted (`benchmark.lpips_weights` puts the standard ones in the
cache offline, checked). Importing this module imports nerfstudio.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchmetrics.image.lpip as lpip
from nerfstudio.models.nerfacto import NerfactoModel


class UnavailableLPIPS(torch.nn.Module):
    """Stands in for LPIPS when its weights cannot be had: every score is NaN, with `reason`."""

    def __init__(self, reason: str) -> None:
        super().__init__()
        self.reason = reason

    def forward(self, preds: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return torch.tensor(float("nan"))


_STANDARD_LPIPS = lpip.LearnedPerceptualImagePatchSimilarity


def standard_lpips(**kwargs) -> torch.nn.Module:
    """torchmetrics' AlexNet LPIPS, or `UnavailableLPIPS` if torchvision's ImageNet AlexNet
    weights are neither in the torch hub cache nor downloadable."""
    try:
        return _STANDARD_LPIPS(**kwargs)
    except (OSError, RuntimeError) as err:
        cache = Path(torch.hub.get_dir()) / "checkpoints"
        reason = " ".join(str(err).split()) or type(err).__name__
        return UnavailableLPIPS(
            f"torchvision's ImageNet AlexNet weights are not in {cache} and could not be downloaded ({reason}); "
            "python3 -m benchmark.lpips_weights (or ./install.sh) puts checked standard weights there"
        )


class BenchmarkNerfactoModel(NerfactoModel):
    """nerfstudio's Nerfacto with its LPIPS from `standard_lpips`."""

    def populate_modules(self) -> None:
        # NerfactoModel.populate_modules imports the LPIPS class from torchmetrics' module
        # when it runs, so pointing that name at standard_lpips for the call is enough.
        lpip.LearnedPerceptualImagePatchSimilarity = standard_lpips
        try:
            super().populate_modules()
        finally:
            lpip.LearnedPerceptualImagePatchSimilarity = _STANDARD_LPIPS
