"""Typed statistics of each stage of a reconstruction, as stats.json and the checkpoints store them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, Union

import numpy as np


def finite_or_none(value: float | None) -> float | None:
    """JSON has no NaN: a missing statistic is null."""
    return float(value) if value is not None and np.isfinite(value) else None


@dataclass
class SeedTrialStats:
    """One seed trial: a seed model mapped from the seed image (and its partner)."""

    seed: str
    """The seed image."""
    registration_rate: float
    """Share of the other images the seed model registered."""
    iterations: int
    seconds: float
    """Mapping time."""
    round: int = 0


@dataclass
class RoundStats:
    """One round of the loop: map the registered images, then register every image."""

    round: int
    mapped: int
    """Images the head was trained on."""
    registered: int
    """Images registered after the round."""
    iterations: int
    seconds: float
    """Mapping time."""
    focal_scale: float
    two_view_corrected: int
    """New registrations the two-view check turned."""
    registration_seconds: float = 0.0
    match_registered: int = 0
    """Images posed from keypoint matches to mapped images (--match-register), included in `registered`."""
    inlier_share: float = 0.0
    """Share of the mapping's reprojection errors under 10 px over its last 100 batches."""


@dataclass
class RefitStats:
    """The final refit of the head on all registered images, and their final registration."""

    registered: int
    reliable: int
    iterations: int
    seconds: float
    focal_scale: float
    registration_seconds: float = 0.0
    round: Literal["refit"] = "refit"


@dataclass
class PolishStats:
    """The bundle-adjustment polish on SIFT tracks (not in the paper)."""

    polished: int
    joined: int
    """Images ACE0 left unregistered that the polish posed."""
    reposed: int
    """Posed images the tracks contradicted that the polish posed anew on them."""
    points: int
    observations: int
    error_before_px: float | None
    error_after_px: float | None
    seconds: float
    focal_scale: float
    radial: float = 0.0
    """Radial distortion term k the polish refined with the focal (0: none refined)."""
    round: Literal["polish"] = "polish"


@dataclass
class ExtendStats:
    """The extension by COLMAP's incremental registration (not in the paper)."""

    joined: int
    """Images without a pose that joined."""
    kept: int
    """Images posed before that anchored COLMAP's loop and stayed in its model."""
    reposed: int
    """Posed images the two-view geometries did not confirm (a pair disagreed, or none could be checked) and COLMAP's loop posed anew."""
    points: int
    seconds: float
    focal_scale: float
    radial: float = 0.0
    """Radial distortion term k after COLMAP's adjustment."""
    model: Literal["continued", "from scratch", "from scratch, its own frame"] = "continued"
    """COLMAP's loop continued ACE0's model, or its mapper posed the collection from its own initial pair
    (in the posed images' frame, or in its own where its model contradicted them)."""
    parts: dict[str, float] = field(default_factory=dict)
    """Where `seconds` went: COLMAP's SIFT, its matching and verification, and the rest (its loop, its
    adjustment and the checks of the posed images)."""
    round: Literal["extend"] = "extend"


StageStats = Union[SeedTrialStats, RoundStats, RefitStats, PolishStats, ExtendStats]


@dataclass
class RunInfo:
    """Where a reconstruction ran and how long each stage took."""

    device: str
    machine: str
    """CPU model or GPU name."""
    threads: int
    precision: str
    seconds: dict[str, float] = field(default_factory=dict)
    """Seconds per stage: calibrate, seed, grow, refit, polish, extend, export, total."""
    cpu_kernels: str = ""
    """The CPU kernels' instruction sets (`common.device.cpu_kernels`), e.g. "AVX512 avx512_bf16"."""
    engine: dict = field(default_factory=dict)
    """What the preset and the options made of the engine: preset, head width, batches, schedule, seeds, refit."""


def stats_to_dict(stats: StageStats) -> dict:
    return dataclasses.asdict(stats)


def stats_from_dict(entry: dict) -> StageStats:
    """The typed statistics of a stats.json / checkpoint entry (its "round" says the stage)."""
    kind = entry.get("round")
    cls = (
        {"refit": RefitStats, "polish": PolishStats, "extend": ExtendStats}.get(kind)
        if isinstance(kind, str)
        else (SeedTrialStats if kind == 0 else RoundStats)
    )
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in entry.items() if k in names})
