"""Torch devices: the default one, a clear error for one the machine lacks, the hardware's name, and the
CPU threads the libraries beside torch may use."""

from __future__ import annotations

import os
import platform
from pathlib import Path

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


def cpu_threads() -> int:
    """The threads COLMAP and Ceres (pycolmap) run on: torch's CPU threads (OMP_NUM_THREADS, else the
    cores this process may run on). Their own default, every core of the machine, oversubscribes a
    process pinned to fewer (taskset, a container's cpuset); and with one thread a solve is repeatable."""
    return torch.get_num_threads()


def device_name(device: str | torch.device) -> str:
    """A name for the hardware behind `device`: the GPU's name, else the CPU model with its family and
    model numbers where /proc/cpuinfo has them: one model name covers several generations ("AMD EPYC"
    is Zen 3 as family 25 model 1, Zen 4 as family 25 model 17, Zen 5 as family 26), whose speeds differ."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_name(_cpuinfo_text())


def cpu_name(cpuinfo: str) -> str:
    """The CPU's model name, with "(family F, model M)" where `cpuinfo` (/proc/cpuinfo's text) gives them."""
    name = _cpuinfo(cpuinfo, "model name") or platform.processor() or platform.machine()
    family, model = _cpuinfo(cpuinfo, "cpu family"), _cpuinfo(cpuinfo, "model")
    return f"{name} (family {family}, model {model})" if family and model else name


def _cpuinfo_text() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux
        return ""


def _cpuinfo(text: str, key: str) -> str | None:
    """The value of the first line of /proc/cpuinfo's `text` whose key is `key`, or None."""
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep and name.strip() == key:
            return value.strip()
    return None


def cpu_kernels() -> str:
    """The instruction sets the CPU's torch kernels use, e.g. "AVX512 avx512_bf16" or "AVX2".

    torch's kernel level (`get_cpu_capability`, capped by ATEN_CPU_CAPABILITY), the CPU's bf16 units
    (AMX, AVX512-BF16) and oneDNN's cap (ONEDNN_MAX_CPU_ISA) where one is set: what makes bf16 fast
    or emulated, which the model name alone does not tell.
    """
    parts = [torch.backends.cpu.get_cpu_capability()]
    parts += sorted(set((_cpuinfo(_cpuinfo_text(), "flags") or "").split()) & {"amx_bf16", "avx512_bf16"})
    if os.environ.get("ONEDNN_MAX_CPU_ISA"):
        parts.append(f"(oneDNN capped at {os.environ['ONEDNN_MAX_CPU_ISA']})")
    return " ".join(parts)
