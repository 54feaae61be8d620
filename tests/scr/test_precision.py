"""Precision of the head and of the buffer's encoder: fp32 and bf16 agree, and `auto` picks the faster by measurement, cached per device."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ace0_core.scr import precision as precision_module
from ace0_core.scr.head import HeadConfig, seeded_head
from ace0_core.scr.precision import BF16_MARGIN, autocast, resolve_precision


def _fit(precision: str, steps: int = 150):
    """A tiny head fitted in `precision` to a fixed affine map of its input -> (head, input, target)."""
    torch.manual_seed(0)
    head = seeded_head(HeadConfig(in_dim=64, width=32, num_blocks=1), seed=0)
    x = torch.randn(512, 64)
    target = x[:, :3] * 0.5 + 1.0
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    for _ in range(steps):
        with autocast("cpu", precision):
            out = head(x)
        loss = (out.float() - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head, x, target


def _predict(head, x, precision: str) -> np.ndarray:
    with torch.no_grad(), autocast("cpu", precision):
        return head(x).float().numpy()


def test_a_head_trained_in_fp32_or_bf16_fits_equally_well():
    errors = {}
    for precision in ("fp32", "bf16"):
        head, x, target = _fit(precision)
        errors[precision] = float(np.abs(_predict(head, x, precision) - target.numpy()).mean())
    start = float(np.abs(_predict(_fit("fp32", steps=0)[0], x, "fp32") - target.numpy()).mean())
    assert errors["fp32"] < 0.3 * start and errors["bf16"] < 0.3 * start, (start, errors)
    assert abs(errors["fp32"] - errors["bf16"]) < 0.1 * start, (start, errors)


def test_one_head_applied_in_fp32_and_bf16_agrees_within_one_percent():
    head, x, target = _fit("fp32")
    fp32, bf16 = _predict(head, x, "fp32"), _predict(head, x, "bf16")
    assert np.abs(fp32 - bf16).mean() < 0.01 * np.abs(fp32).mean()


@pytest.mark.parametrize(
    "fp32_s, bf16_s, expected", [(0.1, 3.7, "fp32"), (0.18, 0.05, "bf16"), (0.1, 0.1 * BF16_MARGIN * 1.01, "fp32")]
)
def test_auto_picks_the_measured_faster_precision_and_caches_it(tmp_path, monkeypatch, fp32_s, bf16_s, expected):
    monkeypatch.setenv("ACE0_CACHE_DIR", str(tmp_path))
    timings = {"fp32": fp32_s, "bf16": bf16_s}
    calls = []

    def timer(device, precision):
        calls.append(precision)
        return timings[precision]

    assert resolve_precision("auto", "cpu", timer=timer) == expected
    assert sorted(calls) == ["bf16", "fp32"]
    cached = json.loads((tmp_path / "precision.json").read_text())
    (entry,) = cached.values()
    assert entry["precision"] == expected and entry["fp32_s"] == fp32_s
    # Measured once per device: the second call reads the cache.
    assert resolve_precision("auto", "cpu", timer=timer) == expected and len(calls) == 2


def test_auto_measures_again_where_the_cpu_kernels_are_capped_to_another_instruction_set(tmp_path, monkeypatch):
    # The same CPU model name with its bf16 units off (ONEDNN_MAX_CPU_ISA=AVX2) is another machine
    # for the choice: a cached bf16 must not carry over to kernels that emulate it.
    monkeypatch.setenv("ACE0_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    assert resolve_precision("auto", "cpu", timer=lambda d, p: {"fp32": 0.18, "bf16": 0.05}[p]) == "bf16"
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert resolve_precision("auto", "cpu", timer=lambda d, p: {"fp32": 0.11, "bf16": 1.5}[p]) == "fp32"
    assert len(json.loads((tmp_path / "precision.json").read_text())) == 2


def test_an_explicit_precision_is_used_as_given_without_measuring(tmp_path, monkeypatch):
    monkeypatch.setenv("ACE0_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(precision_module, "time_head_steps", lambda *a: pytest.fail("measured"))
    monkeypatch.setattr(precision_module, "time_encoder_passes", lambda *a: pytest.fail("measured"))
    assert resolve_precision("bf16", "cpu") == "bf16" and resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu", part="encoder") == "bf16"
    assert not (tmp_path / "precision.json").exists()


def test_the_timer_measures_both_precisions():
    assert 0 < precision_module.time_head_steps(
        "cpu", "fp32", steps=1, batch=64, config=HeadConfig(width=16, num_blocks=1)
    )
    assert 0 < precision_module.time_head_steps(
        "cpu", "bf16", steps=1, batch=64, config=HeadConfig(width=16, num_blocks=1)
    )


def test_the_encoder_is_measured_and_cached_apart_from_the_head(tmp_path, monkeypatch):
    # A CPU may run the head's matrix products faster in bf16 and the encoder's convolutions not:
    # each part gets its own measured choice, and one part's cached choice never answers for the other.
    monkeypatch.setenv("ACE0_CACHE_DIR", str(tmp_path))
    assert resolve_precision("auto", "cpu", timer=lambda d, p: {"fp32": 0.18, "bf16": 0.05}[p]) == "bf16"
    slow_bf16 = {"fp32": 0.03, "bf16": 0.04}
    assert resolve_precision("auto", "cpu", lambda d, p: slow_bf16[p], part="encoder") == "fp32"
    assert resolve_precision("auto", "cpu", lambda d, p: pytest.fail("measured"), part="encoder") == "fp32"
    assert resolve_precision("auto", "cpu", timer=lambda d, p: pytest.fail("measured")) == "bf16"
    assert len(json.loads((tmp_path / "precision.json").read_text())) == 2


def test_the_encoder_timer_measures_both_precisions():
    assert 0 < precision_module.time_encoder_passes("cpu", "fp32", passes=1, size=(64, 96))
    assert 0 < precision_module.time_encoder_passes("cpu", "bf16", passes=1, size=(64, 96))
