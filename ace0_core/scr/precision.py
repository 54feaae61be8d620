"""Precision of the scene coordinate head and of the training buffer's encoder passes (fp32 or bf16
autocast), each chosen by measuring it on this device.

bf16 is several times faster than fp32 where the hardware has it (CUDA tensor cores, AMX or
AVX-512-BF16 on a CPU) and many times slower where it is emulated (AVX2-only CPUs, ARM), so no
CPU feature is assumed: `auto` times a few head training and inference steps (and, for the
encoder, a few encoder passes) in each precision once per device and torch version and caches the
faster under ~/.cache/ace0 (or $ACE0_CACHE_DIR).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Callable, Literal

import torch

from ace0_core.common.console import CONSOLE
from ace0_core.common.device import cpu_kernels, device_name
from ace0_core.common.encoder import make_encoder
from ace0_core.io.files import atomic_write_text
from ace0_core.scr.head import HeadConfig, seeded_head

Precision = Literal["fp32", "bf16"]
PrecisionChoice = Literal["auto", "fp32", "bf16"]

BF16_MARGIN = 0.9
"""bf16 is chosen only when it takes less than this share of fp32's time (it also rounds more)."""


def autocast(device: str | torch.device, precision: Precision):
    """The context the head runs in: bf16 autocast, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _cache_file() -> Path:
    root = os.environ.get("ACE0_CACHE_DIR") or Path.home() / ".cache" / "ace0"
    return Path(root) / "precision.json"


def _seconds_per_call(device: str | torch.device, call: Callable[[], object], calls: int) -> float:
    """Mean seconds of `calls` runs of `call` on `device`, after one that warms up kernels and allocations."""
    spent = 0.0
    for step in range(calls + 1):
        start = time.perf_counter()
        call()
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        if step:
            spent += time.perf_counter() - start
    return spent / calls


def time_head_steps(
    device: str | torch.device,
    precision: Precision,
    steps: int = 3,
    batch: int = 2560,
    config: HeadConfig = HeadConfig(),
) -> float:
    """Seconds per step of a scene coordinate head (forward + backward + AdamW, then one inference pass)."""
    head = seeded_head(config, 0).to(device)
    opt = torch.optim.AdamW(head.parameters(), 1e-3)
    x = torch.randn(batch, config.in_dim, device=device)

    def step() -> None:
        with autocast(device, precision):
            loss = head(x).float().square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad(), autocast(device, precision):
            head(x)

    return _seconds_per_call(device, step, steps)


def time_encoder_passes(
    device: str | torch.device, precision: Precision, passes: int = 2, size: tuple[int, int] = (480, 640)
) -> float:
    """Seconds per pass of the frozen encoder over one image of `size` (height, width)."""
    encoder = make_encoder("xfeat", device)
    image = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0)).to(device)

    def encode() -> None:
        with torch.no_grad(), autocast(device, precision):
            encoder(image)

    return _seconds_per_call(device, encode, passes)


def _device_key(device: str | torch.device) -> str:
    """What the measurement holds for: the hardware, torch, and on a CPU the kernels' instruction sets.

    One CPU model name covers processors with and without bf16 units ("AMD EPYC" is Zen 3 with
    AVX2 only and Zen 4 with AVX512-BF16), and a home folder may be shared by several machines:
    each is measured apart.
    """
    key = f"{device_name(device)} | torch {torch.__version__}"
    if torch.device(device).type == "cpu":
        key += f" | {cpu_kernels()}"
    return key


_PARTS = {"head": (time_head_steps, "a head step"), "encoder": (time_encoder_passes, "an encoder pass")}
"""Each part `resolve_precision` chooses for: its timer, and what one timed call is in words."""


def resolve_precision(
    choice: PrecisionChoice,
    device: str | torch.device,
    timer: Callable[[str | torch.device, Precision], float] | None = None,
    use_cache: bool = True,
    part: Literal["head", "encoder"] = "head",
) -> Precision:
    """`choice` if fp32 or bf16; for auto the measured faster one (bf16 needs < BF16_MARGIN x fp32's time)
    for `part`: the head (timed by `time_head_steps`) or the encoder (`time_encoder_passes`).

    The measurement is cached per device (`_device_key`), torch version and part; `timer` replaces the
    part's timer in tests.
    """
    if choice != "auto":
        return choice
    own_timer, step = _PARTS[part]
    timer = timer or own_timer
    key = _device_key(device) + ("" if part == "head" else f" | {part}")  # the head's key predates the parts
    cache = _cache_file()
    known: dict = {}
    if use_cache and cache.is_file():
        try:
            known = json.loads(cache.read_text())
        except (OSError, ValueError):
            known = {}
        if key in known and known[key].get("precision") in ("fp32", "bf16"):
            return known[key]["precision"]
    with CONSOLE.status(f"measuring the {part}'s fp32 and bf16 speed on {device_name(device)} (once per device)"):
        fp32, bf16 = timer(device, "fp32"), timer(device, "bf16")
    precision: Precision = "bf16" if bf16 < BF16_MARGIN * fp32 else "fp32"
    CONSOLE.print(
        f"{part} precision: {precision} ({step} took {1000 * fp32:.0f} ms in fp32, {1000 * bf16:.0f} ms in bf16 "
        f"on {device_name(device)})"
    )
    if use_cache:
        known[key] = {"precision": precision, "fp32_s": fp32, "bf16_s": bf16}
        try:
            atomic_write_text(cache, json.dumps(known, indent=2) + "\n")
        except OSError:
            pass  # an unwritable cache only means measuring again next time
    return precision
