"""The LPIPS the benchmark reports is the standard metric: torchmetrics' AlexNet LPIPS, with the weights
in the torch hub cache, reproduces the reference implementation's distances on its example images;
and weights that do not are refused, leaving nothing behind."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ace0_core.common.errors import Ace0Error
from benchmark.lpips_weights import has_check_images, install_state_dict, reference_distances, weights_path

CHECK_IMAGES = Path(__file__).resolve().parents[2].parent / "shared" / "lpips_check"

pytestmark = [
    pytest.mark.skipif(
        not has_check_images(CHECK_IMAGES), reason=f"the LPIPS reference images are not in {CHECK_IMAGES}"
    ),
    pytest.mark.skipif(
        not weights_path().is_file(),
        reason=f"no AlexNet weights at {weights_path()}: run python3 -m benchmark.lpips_weights (or ./install.sh)",
    ),
]


def test_the_installed_weights_give_the_reference_distances():
    d0, d1 = reference_distances(CHECK_IMAGES)
    assert (round(d0, 3), round(d1, 3)) == (0.722, 0.138)


@pytest.fixture(scope="module")
def installed_state_dict() -> dict[str, torch.Tensor]:
    return torch.load(weights_path(), map_location="cpu", weights_only=True)


def test_install_accepts_the_standard_weights(tmp_path, installed_state_dict):
    target = tmp_path / "checkpoints" / weights_path().name
    d0, d1 = install_state_dict(installed_state_dict, target, CHECK_IMAGES)
    assert (round(d0, 3), round(d1, 3)) == (0.722, 0.138)
    assert [p.name for p in target.parent.iterdir()] == [target.name]  # no scratch files left


def test_install_refuses_weights_one_percent_off(tmp_path, installed_state_dict):
    perturbed = dict(installed_state_dict)
    perturbed["features.0.weight"] = 1.01 * perturbed["features.0.weight"]
    target = tmp_path / "checkpoints" / weights_path().name
    with pytest.raises(Ace0Error, match="not the reference"):
        install_state_dict(perturbed, target, CHECK_IMAGES)
    assert list(target.parent.iterdir()) == []
