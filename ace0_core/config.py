"""The options of a reconstruction, declared once: `ace0 reconstruct` and `ns-process-data ace0` nest them.

`ReconstructionConfig` is one flat dataclass made of two groups, which `--help` shows apart: the
everyday options (`ReconstructionOptions`, beside the command's own) and the ablations and tuning
knobs (`AdvancedOptions`, under "advanced options"). `OPTION_GROUPS` tells tyro to split it so.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec, StructFieldSpec, StructTypeInfo

from ace0_core.common.device import check_device, default_device
from ace0_core.common.errors import Ace0Error
from ace0_core.io.images import MIN_IMAGES
from ace0_core.presets import PRESETS, EnginePreset
from ace0_core.scr.mapping import scaled_schedule
from ace0_core.scr.precision import Precision, PrecisionChoice, resolve_precision


def help_default(words: str, metavar: Optional[str] = None) -> Any:
    """`--help`'s "(default: ...)" in words, where the value would not say it (None) or depends on the machine."""
    return tyro.conf.arg(help_behavior_hint=f"(default: {words})", metavar=metavar)


@dataclass(frozen=True)
class ComputeOptions:
    """Where the head runs and in which precision (every `ace0` command and `ns-process-data ace0`)."""

    device: Annotated[str, help_default("cuda if available, else cpu")] = field(default_factory=default_device)
    """Torch device, e.g. cuda, cuda:1 or cpu."""
    precision: PrecisionChoice = "auto"
    """Precision of the head and of the encoder passes that fill its training buffer: auto measures fp32 and bf16 for each on this device once and uses the faster."""

    def resolve(self) -> Precision:
        """Check the device (a one-line error if it is unusable) and settle the head's `auto` by measurement."""
        check_device(self.device)
        return resolve_precision(self.precision, self.device)

    def resolve_encoder(self) -> Precision:
        """The precision of the training buffer's encoder passes: `auto` settled by measuring the encoder."""
        check_device(self.device)
        return resolve_precision(self.precision, self.device, part="encoder")


@tyro.conf.configure(tyro.conf.DisallowNone)
@dataclass(frozen=True)
class ReconstructionOptions(ComputeOptions):
    """The options a user decides: device, preset, masks, camera, which images."""

    preset: Annotated[Optional[Literal["cpu", "paper"]], help_default("paper with a cuda --device, else cpu")] = None
    """paper: the published schedules (for a GPU); cpu: 128-wide head, 25x shorter schedules."""
    masks: Annotated[Optional[Path], help_default("none, every pixel is used", "DIR")] = None
    """Folder of one mask per image, <image stem>.png, white = keep, black = ignore (e.g. the backdrop of a turntable): masked pixels take part in nothing."""
    focal: Annotated[
        Optional[float], help_default("from the images' EXIF, else self-calibrated from image pairs", "PX")
    ] = None
    """Initial focal length in pixels of the original images."""
    fixed_focal: bool = False
    """Keep the focal length fixed instead of refining it."""
    max_images: Annotated[Optional[int], help_default("all")] = None
    """Use at most this many images, spread evenly over the sorted names."""
    skip_corrupt: bool = False
    """Leave out unreadable images with a warning instead of stopping."""
    allow_partial: bool = False
    """Exit with status 0 even where fewer than half of the images end reliably posed (the results are written either way)."""


@tyro.conf.configure(tyro.conf.DisallowNone)
@dataclass(frozen=True)
class AdvancedOptions:
    """Ablations and tuning knobs: the preset sets what matters; these are for studying the method."""

    seed: int = 0
    """Random seed; the same seed on the same machine gives the same result."""
    self_calibrate: bool = True
    """Without --focal or an EXIF focal, estimate the initial focal from image pairs, or a multi-view sweep where they disagree (--no-self-calibrate: 70% of the image diagonal)."""
    depth_prior: Literal["two-view", "constant"] = "two-view"
    """Seed depth: triangulated with the best-matching partner image, or a constant depth."""
    seed_choice: Literal["random", "connected"] = "random"
    """Seed images to try: random (the paper), or the best-connected images of the largest part of the keypoint-match view graph (not in the paper)."""
    num_seeds: Annotated[Optional[int], help_default("the preset's, 3 for cpu, 5 for paper")] = None
    """Seed images to try."""
    short_side: int = 480
    """Images are resized so their shorter side has this many pixels for the network."""
    max_rounds: int = 50
    """Safety cap on mapping/registration rounds."""
    min_new_share: Annotated[Optional[float], help_default("the preset's, 0.1 for cpu, 0 for paper")] = None
    """Also end the loop after a round that registers fewer new images than this share of the images to pose (with --init-from: of those without a given pose): fewer rounds, the polish's PnP on its tracks poses the rest (not in the paper; 0: only the paper's rule, under 1% growth)."""
    short_rounds: bool = True
    """A round that maps few images the last round did not runs a shorter schedule from the warm head: 4x its share of new images, at least half; when the seed model registers 90% of the images or more, no round: the final refit maps them (not in the paper; --no-short-rounds: every round in full, as in the paper)."""
    schedule_scale: float = 1.0
    """Multiply every mapping iteration count (below 1: a quicker, rougher result)."""
    batch_size: Annotated[Optional[int], help_default("the preset's, 2560 for cpu, 5120 for paper")] = None
    """Training-buffer entries per mapping iteration (smaller: less GPU memory, rougher steps); the seed trials' batch keeps its ratio to it."""
    refit_scale: Annotated[Optional[float], help_default("the preset's, 0.5 for cpu, 1 for paper")] = None
    """The final refit's iterations relative to a round's."""
    refit_from_scratch: Annotated[Optional[bool], help_default("the preset's, no for cpu, yes for paper")] = None
    """Final refit with a new head, or with the last round's head trained further."""
    buffer_passes: Annotated[Optional[int], help_default("the preset's, 10")] = None
    """Augmented passes per image in the training buffer."""
    refine_poses: Annotated[Optional[bool], help_default("only with --refine-only")] = None
    """Train ACE0's pose refiner with the head (it bends two-view-checked poses)."""
    two_view_check: bool = True
    """Turn a new registration to the two-view rotation to its nearest mapped image if they disagree (not in the paper)."""
    match_register: bool = False
    """Each round, pose the images the head cannot register from keypoint matches to mapped images, with the head's scene coordinates there (not in the paper)."""
    polish: bool = True
    """After ACE0, bundle-adjust the poses, focal and a radial term on SIFT keypoint tracks, with COLMAP's bundle adjuster via pycolmap unless --polish-solver own (not in the paper)."""
    polish_register: bool = True
    """The polish also poses the images ACE0 left unregistered, by PnP on its tracks (not in the paper)."""
    polish_solver: Literal["colmap", "own"] = "colmap"
    """The polish's least-squares solver: colmap (COLMAP's sparse Ceres bundle adjuster, via pycolmap) or own (a dense Levenberg-Marquardt in numpy, whose steps cost the cube of the images)."""
    extend: bool = True
    """Images still without a pose after the polish join by COLMAP's SIFT features, matching and incremental registration (pycolmap), continuing ACE0's model (not in the paper); a seed that registers no other image then stands as a two-view seed."""


@dataclass(frozen=True)
class ReconstructionConfig(ReconstructionOptions, AdvancedOptions):
    """Settings of an ACE0 reconstruction (the options of `ace0 reconstruct` and `ns-process-data ace0`)."""

    @property
    def preset_name(self) -> str:
        return self.preset or ("paper" if self.device.startswith("cuda") else "cpu")

    def check(self) -> "ReconstructionConfig":
        """One-line errors for option values that cannot work (a zero would otherwise read as "the preset's")."""
        at_least_one = {
            "--num-seeds": self.num_seeds,
            "--batch-size": self.batch_size,
            "--buffer-passes": self.buffer_passes,
            "--max-rounds": self.max_rounds,
        }
        for flag, value in at_least_one.items():
            if value is not None and value < 1:
                raise Ace0Error(f"{flag} {value} is below 1: pass a whole number of at least 1, or leave it out")
        for flag, value in {"--schedule-scale": self.schedule_scale, "--refit-scale": self.refit_scale}.items():
            if value is not None and not value > 0:
                raise Ace0Error(f"{flag} {value} is not positive: pass a factor above 0, e.g. 0.5, or leave it out")
        if self.max_images is not None and self.max_images < MIN_IMAGES:
            raise Ace0Error(
                f"--max-images {self.max_images} leaves too few images: a reconstruction needs at least {MIN_IMAGES}"
            )
        if self.focal is not None and not self.focal > 0:
            raise Ace0Error(f"--focal {self.focal} is not positive: pass a focal length in pixels, or leave it out")
        if self.min_new_share is not None and not 0 <= self.min_new_share < 1:
            raise Ace0Error(f"--min-new-share {self.min_new_share} is outside [0, 1): pass a share such as 0.05, or 0")
        return self

    @property
    def engine(self) -> EnginePreset:
        """The preset with this config's schedule, batch, buffer, seeds, refit and (once resolved) precision."""
        preset = PRESETS[self.preset_name]
        mapping = scaled_schedule(preset.mapping, self.schedule_scale) if self.schedule_scale != 1.0 else preset.mapping
        buffer = replace(preset.buffer, max_passes=self.buffer_passes) if self.buffer_passes else preset.buffer
        engine = replace(preset, mapping=mapping, buffer=buffer)
        given = {
            "num_seeds": self.num_seeds,
            "refit_scale": self.refit_scale,
            "refit_from_scratch": self.refit_from_scratch,
            "min_new_share": self.min_new_share,
        }
        engine = replace(engine, **{name: value for name, value in given.items() if value is not None})
        if self.batch_size is not None:
            ratio = self.batch_size / preset.mapping.batch_size
            seed_batch = max(1, round(preset.seed_batch_size * ratio)) if preset.seed_batch_size else None
            engine = replace(engine, mapping=replace(mapping, batch_size=self.batch_size), seed_batch_size=seed_batch)
        return engine if self.precision == "auto" else engine.with_precision(self.precision)


OPTION_GROUPS = ConstructorRegistry()
"""`tyro.cli(..., registry=OPTION_GROUPS)` shows a `ReconstructionConfig` field marked
`tyro.conf.arg(name="")` as its everyday options among the command's own and its
`AdvancedOptions` under "advanced options", with the flag names of the fields."""


@OPTION_GROUPS.struct_rule
def _everyday_and_advanced(info: StructTypeInfo) -> Optional[StructConstructorSpec]:
    """A `ReconstructionConfig` as two nested groups, "options" (no prefix) and "advanced", its defaults split between them."""
    if info.type is not ReconstructionConfig:
        return None
    default = info.default if isinstance(info.default, ReconstructionConfig) else ReconstructionConfig()

    def part(group: type) -> Any:
        return group(**{f.name: getattr(default, f.name) for f in fields(group)})

    def join(options: ReconstructionOptions, advanced: AdvancedOptions) -> ReconstructionConfig:
        return ReconstructionConfig(**{f.name: getattr(g, f.name) for g in (options, advanced) for f in fields(g)})

    return StructConstructorSpec(
        instantiate=join,
        fields=(
            StructFieldSpec(
                "options", Annotated[ReconstructionOptions, tyro.conf.arg(name="")], part(ReconstructionOptions)
            ),
            StructFieldSpec("advanced", Annotated[AdvancedOptions, tyro.conf.OmitArgPrefixes], part(AdvancedOptions)),
        ),
    )


@tyro.conf.configure(tyro.conf.DisallowNone)
@dataclass(frozen=True)
class StartOptions:
    """How a run starts: from scratch, from given poses, or where a killed run stopped."""

    init_from: Annotated[Optional[Path], help_default("none, start from the images alone")] = None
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
