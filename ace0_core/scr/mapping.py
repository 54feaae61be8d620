"""Neural mapping: train the scene coordinate head on the training buffer.

Loss: reprojection error of the predicted scene coordinate under the current (refined) pose
and focal length, soft-clamped as w * tanh(e / w). Predictions behind the camera or with a
huge error are invalid and pulled towards the point at a prior depth on the pixel's ray. In
the seed round, entries with a depth prior are pulled to their back-projected depth point
until their reprojection error drops below a few pixels (the hybrid objective).
Optimiser: AdamW; learning rate warms up linearly, holds, and cools down once the early
stopping criterion (most errors small for many consecutive batches) fires.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from ace0_core.common.console import progress_bar
from ace0_core.scr.buffer import TrainingBuffer
from ace0_core.scr.head import SceneCoordinateHead
from ace0_core.scr.precision import Precision, autocast
from ace0_core.scr.refiners import FocalRefiner, PoseRefiner


@dataclass(frozen=True)
class MappingConfig:
    """Schedule and loss of one mapping round."""

    batch_size: int = 5120
    """Buffer entries per iteration."""
    lr_min: float = 5e-4
    """Learning rate at the start and the end of the schedule."""
    lr_max: float = 3e-3
    """Learning rate after the warm-up."""
    warmup_iterations: int = 1000
    """Iterations of linear warm-up from lr_min to lr_max."""
    max_iterations: int = 25000
    """Cap on iterations per mapping round."""
    cooldown_iterations: int = 5000
    """Iterations from lr_max down to lr_min once early stopping fires."""
    min_iterations: int = 1000
    """Early stopping cannot fire before this iteration."""
    early_stop_patience: int = 100
    """Consecutive batches that must satisfy the criterion."""
    early_stop_share: float = 0.7
    """Criterion: more than this share of the batch's reprojection errors ..."""
    early_stop_px: float = 10.0
    """... is below this many pixels."""
    soft_clamp_px: float = 50.0
    """w of the soft clamp w * tanh(e / w)."""
    min_depth: float = 0.1
    """Predictions closer than this (scene units) in front of the camera are invalid."""
    max_reprojection_px: float = 1000.0
    """Predictions with a larger reprojection error are invalid."""
    depth_switch_px: float = 10.0
    """Seed round: an entry switches from the depth target to reprojection below this error."""
    weight_decay: float = 0.01
    """AdamW weight decay of the head."""
    refine_poses: bool = True
    """Train the pose refiner MLP jointly with the head."""
    pose_frozen_iterations: int = 0
    """Keep the pose refiner frozen this long (5000 in the paper when starting from given poses)."""
    pose_lr: float = 1e-3
    """AdamW learning rate of the pose refiner."""
    pose_weight_decay: float = 0.01
    """AdamW weight decay of the pose refiner: biases it towards small updates."""
    refine_focal: bool = True
    """Train the shared focal scale jointly with the head."""
    focal_lr: float = 1e-3
    """AdamW learning rate of the focal refiner."""
    precision: Precision = "fp32"
    """The head's precision: bf16 autocast or fp32 (the loop sets it from --precision)."""
    seed: int = 0
    """Random seed of batch sampling and initialisation."""


MAPPING_PRESETS = {
    # The paper's schedule.
    "paper": MappingConfig(),
    # A CPU schedule: the paper's shape with a 25x shorter cap, half the batch and a higher peak
    # learning rate, since at the paper's rate a short schedule leaves the predicted depths short
    # of the truth. The polish, not the rounds, carries the final accuracy at this schedule.
    "cpu": MappingConfig(
        lr_max=1e-2,
        batch_size=2560,
        warmup_iterations=150,
        max_iterations=1000,
        cooldown_iterations=300,
        min_iterations=250,
        early_stop_patience=50,
    ),
}


@dataclass
class MappingResult:
    """What a mapping round produces."""

    head: SceneCoordinateHead
    poses: np.ndarray
    """(N, 4, 4) refined camera-to-world poses of the mapping images."""
    focal_scale: float
    """(1 + alpha) of the focal refiner after the round."""
    iterations: int
    seconds: float
    inlier_share: float
    """Share of reprojection errors below `early_stop_px` over the last batches."""


@contextlib.contextmanager
def deterministic_algorithms():
    """Same seed, same result: CPU index backward (the pose refiner's gather of each entry's
    pose) accumulates in thread order otherwise, and two runs of one ACE0 round differed."""
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before)


def _lr_at(it: int, cfg: MappingConfig, cooldown_start: int | None) -> float:
    if cooldown_start is not None:
        done = min(1.0, (it - cooldown_start) / max(1, cfg.cooldown_iterations))
        return cfg.lr_max + (cfg.lr_min - cfg.lr_max) * done
    if it < cfg.warmup_iterations:
        return cfg.lr_min + (cfg.lr_max - cfg.lr_min) * it / cfg.warmup_iterations
    return cfg.lr_max


def reprojection(
    points: torch.Tensor, c2w: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (B, 3) in cameras (B, 4, 4) with focal (B, 2), principal point (B, 2).

    Returns (camera-frame points (B, 3), projected pixels (B, 2)).
    """
    rot, centre = c2w[:, :3, :3], c2w[:, :3, 3]
    cam = torch.einsum("bji,bj->bi", rot, points - centre)  # R^T (X - C)
    z = cam[:, 2:].clamp(min=1e-6)
    return cam, cam[:, :2] / z * focal + principal


def train_scene_model(
    buffer: TrainingBuffer,
    initial_poses: np.ndarray,
    intrinsics: np.ndarray,
    config: MappingConfig = MappingConfig(),
    head: SceneCoordinateHead | None = None,
    focal_refiner: FocalRefiner | None = None,
    prior_depth: float = 10.0,
    device: str | torch.device = "cpu",
    description: str = "mapping",
    fixed_poses: np.ndarray | None = None,
) -> MappingResult:
    """Train a head on `buffer` with the mapping images' poses as pseudo ground truth.

    initial_poses: (N, 4, 4) camera-to-world of the mapping images (buffer's image_index).
    intrinsics: (N, 4) fx, fy, cx, cy at the buffer's resolution, before the focal scale.
    head: warm start (trained further in place); None starts a new one centred on the cameras.
    focal_refiner: carried over between rounds (trained in place when refine_focal).
    fixed_poses: (N,) bool, mapping images whose poses the pose refiner leaves as given.
    """
    device = torch.device(device)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    poses0 = torch.as_tensor(initial_poses, dtype=torch.float32, device=device)
    if head is None:
        from ace0_core.scr.head import HeadConfig, seeded_head

        head = seeded_head(HeadConfig(in_dim=buffer.features.shape[1]), config.seed, poses0[:, :3, 3].mean(0).cpu())
    head = head.to(device).train()
    focal_refiner = (focal_refiner or FocalRefiner()).to(device)
    pose_refiner = PoseRefiner(poses0).to(device)
    fixed = None if fixed_poses is None else torch.as_tensor(np.asarray(fixed_poses, bool), device=device)
    refine_poses = config.refine_poses and len(poses0) > 1 and not (fixed is not None and bool(fixed.all()))

    def refined_poses() -> torch.Tensor:
        poses = pose_refiner()
        return poses if fixed is None else torch.where(fixed[:, None, None], poses0, poses)

    k = torch.as_tensor(intrinsics, dtype=torch.float32, device=device)

    opt = torch.optim.AdamW(head.parameters(), lr=config.lr_min, weight_decay=config.weight_decay, foreach=True)
    pose_opt = torch.optim.AdamW(pose_refiner.parameters(), lr=config.pose_lr, weight_decay=config.pose_weight_decay)
    focal_opt = torch.optim.AdamW(focal_refiner.parameters(), lr=config.focal_lr, weight_decay=config.pose_weight_decay)
    head_precision = autocast(device, config.precision)

    feats_all = buffer.features.to(device)
    pixels_all = buffer.pixels.to(device)
    owner_all = buffer.image_index.to(device)
    depth_all = buffer.depth.to(device) if buffer.depth is not None else None
    n = len(buffer)
    order = torch.randperm(n, generator=generator).to(device)
    cursor, streak, cooldown_start = 0, 0, None
    shares: list[float] = []
    start = time.perf_counter()
    it = 0
    with progress_bar() as bar, deterministic_algorithms():
        task = bar.add_task(description, total=config.max_iterations, info="")
        for it in range(config.max_iterations):
            if cursor + config.batch_size > n:
                order = torch.randperm(n, generator=generator).to(device)
                cursor = 0
            idx = order[cursor : cursor + config.batch_size]
            cursor += config.batch_size
            lr = _lr_at(it, config, cooldown_start)
            for group in opt.param_groups:
                group["lr"] = lr

            pose_active = refine_poses and it >= config.pose_frozen_iterations
            poses = refined_poses() if pose_active else poses0
            scale = focal_refiner() if config.refine_focal else torch.ones((), device=device)
            owner = owner_all.index_select(0, idx)
            with head_precision:
                points = head(feats_all.index_select(0, idx).float())
            k_batch = k.index_select(0, owner)
            focal = k_batch[:, :2] * scale
            principal = k_batch[:, 2:]
            pixels = pixels_all.index_select(0, idx)
            cam, proj = reprojection(points.float(), poses[owner], focal, principal)
            err = (proj - pixels).norm(dim=1)
            valid = (cam[:, 2] > config.min_depth) & (err < config.max_reprojection_px)
            # Invalid predictions are pulled to the point at the prior depth on the pixel's ray.
            ray = torch.cat([(pixels - principal) / focal, torch.ones_like(err)[:, None]], dim=1)
            depth_target = torch.full_like(err, prior_depth)
            use_depth = ~valid
            if depth_all is not None:
                depth = depth_all.index_select(0, idx)
                has_depth = torch.isfinite(depth)
                depth_target = torch.where(has_depth, depth, depth_target)
                use_depth = use_depth | (has_depth & (err > config.depth_switch_px))
            w = config.soft_clamp_px
            reproj_loss = torch.where(use_depth, torch.zeros_like(err), w * torch.tanh(err / w))
            dist_loss = torch.where(use_depth, (cam - ray * depth_target[:, None]).norm(dim=1), torch.zeros_like(err))
            loss = (reproj_loss + dist_loss).mean()

            opt.zero_grad(set_to_none=True)
            pose_opt.zero_grad(set_to_none=True)
            focal_opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if pose_active:
                pose_opt.step()
            if config.refine_focal:
                focal_opt.step()

            share = float(((err < config.early_stop_px) & valid).float().mean())
            shares.append(share)
            streak = streak + 1 if share > config.early_stop_share else 0
            converged = it >= config.min_iterations and streak >= config.early_stop_patience
            # Without early stopping the cool-down still ends the schedule at the cap.
            if cooldown_start is None and (converged or it >= config.max_iterations - config.cooldown_iterations):
                cooldown_start = it
                bar.update(task, total=min(config.max_iterations, it + config.cooldown_iterations))
            if it % 25 == 0:
                bar.update(task, completed=it + 1, info=f"loss {loss.item():.2f} inliers {share:.0%}")
            if cooldown_start is not None and it - cooldown_start >= config.cooldown_iterations:
                break
    with torch.no_grad():
        final = (refined_poses() if refine_poses else poses0).double().cpu().numpy()
    return MappingResult(
        head=head.eval(),
        poses=final,
        focal_scale=focal_refiner().item(),
        iterations=it + 1,
        seconds=time.perf_counter() - start,
        inlier_share=float(np.mean(shares[-100:])) if shares else 0.0,
    )


def scaled_schedule(config: MappingConfig, factor: float) -> MappingConfig:
    """The same schedule shape with every iteration count multiplied by `factor`."""

    def s(v: int) -> int:
        return max(1, int(round(v * factor)))

    return replace(
        config,
        warmup_iterations=s(config.warmup_iterations),
        max_iterations=s(config.max_iterations),
        cooldown_iterations=s(config.cooldown_iterations),
        min_iterations=s(config.min_iterations),
        early_stop_patience=s(config.early_stop_patience),
        pose_frozen_iterations=s(config.pose_frozen_iterations) if config.pose_frozen_iterations else 0,
    )
