"""Torch devices: the default one, and a clear error for one the machine lacks."""

from __future__ import annotations

import torch

from ace0_core.common.errors import Ace0Error


def default_device() -> str:
    """cuda when a GPU is present, else cpu."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def check_device(device: str) -> str:
    """Refuse a CUDA device on a machine without one, with the fix."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise Ace0Error(f"--device {device} asked for, but no CUDA GPU is available: pass --device cpu")
    return device
