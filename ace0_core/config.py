"""The options of a reconstruction, declared once: `ace0 reconstruct` and `ns-process-data ace0` nest them."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Optional

from ace0_core.common.device import check_device, default_device
from ace0_core.common.errors import Ace0Error
from ace0_core.presets import PRESETS, EnginePreset
from ace0_core.scr.mapping import scaled_schedule
from ace0_core.scr.precision import Precision, PrecisionChoice, resolve_precision


@dataclass(frozen=True)
class ComputeOptions:
    """Where the head runs and in which precision (every `ace0` command and `ns-process-data ace0`)."""

    device: str = field(default_factory=default_device)
    """Torch device, e.g. cuda, cuda:1 or cpu (default: cuda if available)."""
    precision: PrecisionChoice = "auto"
    """Precision of the head: auto measures fp32 and bf16 on this device once and uses the faster."""

    def resolve(self) -> Precision:
        """Check the device (a one-line error if it is unusable) and settle `auto` by measurement."""
        check_device(self.device)
        return resolve_precision(self.precision, self.device)


@dataclass(frozen=True)
class ReconstructionConfig(ComputeOptions):
    """Settings of an ACE0 reconstruction (the options of `ace0 reconstruct` and `ns-process-data ace0`)."""

    preset: Optional[Literal["cpu", "paper"]] = None
    """paper: the published schedules (for a GPU); cpu: 128-wide head, 25x shorter schedules (default without cuda)."""
    focal: Optional[float] = None
    """Initial focal length in pixels of the original images (default: self-calibrated from image pairs)."""
    self_calibrate: bool = True
    """Without --focal, estimate the initial focal from image pairs, or a multi-view sweep where they disagree."""
    fixed_focal: bool = False
    """Keep the focal length fixed instead of refining it."""
    max_images: Optional[int] = None
    """Use at most this many images, spread evenly over the sorted names."""
    seed: int = 0
    """Random seed; the same seed on the same machine gives the same result."""
    depth_prior: Literal["two-view", "constant"] = "two-view"
    """Seed depth: triangulated with the best-matching partner image, or a constant depth."""
    seed_choice: Literal["random", "connected"] = "random"
    """Seed images to try: random (the paper), or the best-connected images of the largest part of the keypoint-match view graph (not in the paper)."""
    num_seeds: Optional[int] = None
    """Seed images to try (default: the preset's, 3 for cpu, 5 for paper)."""
    short_side: int = 480
    """Images are resized so their shorter side has this many pixels for the network."""
    max_rounds: int = 50
    """Safety cap on mapping/registration rounds."""
    min_new_share: float = 0.0
    """Also end the loop after a round that registers fewer new images than this share of all images, e.g. 0.05: fewer rounds, the polish poses the rest, less accurate poses (not in the paper; 0: only the paper's rule, under 1% growth)."""
    skip_corrupt: bool = False
    """Leave out unreadable images with a warning instead of stopping."""
    schedule_scale: float = 1.0
    """Multiply every mapping iteration count (below 1: a quicker, rougher result)."""
    refit_scale: Optional[float] = None
    """The final refit's iterations relative to a round's (default: the preset's, 0.5 for cpu, 1 for paper)."""
    refit_from_scratch: Optional[bool] = None
    """Final refit with a new head or with the last round's head trained further (default: the preset's)."""
    buffer_passes: Optional[int] = None
    """Augmented passes per image in the training buffer (default: the preset's)."""
    refine_poses: Optional[bool] = None
    """Train ACE0's pose refiner with the head (default: only with --refine-only; it bends two-view-checked poses)."""
    two_view_check: bool = True
    """Turn a new registration to the two-view rotation to its nearest mapped image if they disagree (not in the paper)."""
    match_register: bool = False
    """Each round, pose the images the head cannot register from keypoint matches to mapped images, with the head's scene coordinates there (not in the paper)."""
    polish: bool = True
    """After ACE0, bundle-adjust the poses and focal on SIFT keypoint tracks (not in the paper)."""
    polish_register: bool = True
    """The polish also poses the images ACE0 left unregistered, by PnP on its tracks (not in the paper)."""
    polish_solver: Literal["colmap", "own"] = "colmap"
    """The polish's least-squares solver: colmap (COLMAP's sparse Ceres bundle adjuster, via pycolmap) or own (a dense Levenberg-Marquardt in numpy, whose steps cost the cube of the images)."""
    extend: bool = True
    """Images still without a pose after the polish join by COLMAP's features, matching and incremental registration, continuing ACE0's model (not in the paper); a seed that registers no other image then stands as a two-view seed."""

    @property
    def preset_name(self) -> str:
        return self.preset or ("paper" if self.device.startswith("cuda") else "cpu")

    @property
    def engine(self) -> EnginePreset:
        """The preset with this config's schedule, buffer and (once resolved) precision."""
        preset = PRESETS[self.preset_name]
        mapping = scaled_schedule(preset.mapping, self.schedule_scale) if self.schedule_scale != 1.0 else preset.mapping
        buffer = replace(preset.buffer, max_passes=self.buffer_passes) if self.buffer_passes else preset.buffer
        engine = replace(preset, mapping=mapping, buffer=buffer)
        return engine if self.precision == "auto" else engine.with_precision(self.precision)


@dataclass(frozen=True)
class StartOptions:
    """How a run starts: from scratch, from given poses, or where a killed run stopped."""

    init_from: Optional[Path] = None
    """Register onto given poses (COLMAP sparse model folder or transforms.json), kept as given with their cameras."""
    refine_only: bool = False
    """With --init-from: refine the given poses and focal instead of keeping them; add no other images."""
    resume: bool = False
    """Continue a killed run in the output folder from its last finished round."""
    overwrite: bool = False
    """Write into a non-empty output folder, replacing the files of an earlier run; other files are kept."""

    def check(self) -> "StartOptions":
        """One-line errors for combinations that cannot work."""
        if self.refine_only and self.init_from is None:
            raise Ace0Error("--refine-only needs --init-from: pass the COLMAP model or transforms.json to refine")
        if self.resume and self.overwrite:
            raise Ace0Error(
                "--resume and --overwrite exclude each other: resume continues the run in the output "
                "folder, overwrite starts it again"
            )
        return self
