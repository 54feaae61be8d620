"""The state between ACE0 rounds, saved after each round so a killed run resumes."""

from __future__ import annotations

import io
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ace0_core.io.files import atomic_write_bytes
from ace0_core.scr.head import HeadConfig, SceneCoordinateHead
from ace0_core.stats import StageStats, stats_from_dict, stats_to_dict

STATE_DIR = "state"


@dataclass
class LoopState:
    """Everything the next round needs: the head, poses, confidences and the focal scale."""

    round: int
    """The last finished round (0 = seed)."""
    head: SceneCoordinateHead
    poses: np.ndarray
    """(N, 4, 4) camera-to-world from the last registration (identity if never registered)."""
    inliers: np.ndarray
    """(N,) inlier counts of the last registration."""
    registered: np.ndarray
    """(N,) bool."""
    joined_round: np.ndarray
    """(N,) int, -1 if never registered."""
    focal_alpha: float = 0.0
    """The focal refiner's alpha, carried between rounds."""
    prior_depth: float = 3.0
    """Depth invalid predictions are pulled to (scene units)."""
    stats: list[StageStats] = field(default_factory=list)
    """Per-stage statistics so far (seed trials, rounds)."""
    anchored: np.ndarray | None = None
    """(N,) bool: images whose poses came from --init-from and stay as given (None: none)."""
    loop_done: bool = False
    """The mapping/registration loop has ended (what is left is the final refit)."""
    focal_per_diagonal: float | None = None
    """Self-calibrated initial focal over the image diagonal (None: --focal or the default guess)."""
    focal_from_sweep: bool = False
    """The initial focal came from the multi-view sweep (image pairs could not fix it): mapping keeps
    it fixed, as the refiner drifts where the focal is weakly observed; the polish refines it."""
    focal_source: str = ""
    """Where the initial focal came from (`sfm.calibration.FocalStart.source`)."""
    focal_uncertain: bool = False
    """No two pieces of evidence agreed on the initial focal (`FocalStart.uncertain`)."""
    focal_pass: int = 1
    """1, or 2 for a second pass from the focal the first pass's tracks found (`reconstruct._second_start`)."""
    names: list[str] | None = None
    """The images' file names, in the run's order (None: a state saved before they were kept)."""

    def __post_init__(self):
        if self.anchored is None:
            self.anchored = np.zeros(len(self.poses), bool)

    def save(self, folder: Path) -> Path:
        """Write `folder/state/round_XXX.pt` atomically."""
        path = Path(folder) / STATE_DIR / f"round_{self.round:03d}.pt"
        blob = {
            k: getattr(self, k)
            for k in (
                "round",
                "poses",
                "inliers",
                "registered",
                "joined_round",
                "focal_alpha",
                "prior_depth",
                "stats",
                "anchored",
                "focal_per_diagonal",
                "focal_from_sweep",
                "focal_source",
                "focal_uncertain",
                "focal_pass",
                "loop_done",
                "names",
            )
        }
        blob["stats"] = [stats_to_dict(s) for s in self.stats]
        blob["head_config"] = asdict(self.head.config)
        blob["head"] = self.head.state_dict()
        buf = io.BytesIO()
        torch.save(blob, buf)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def latest(cls, folder: Path) -> "LoopState | None":
        """The last saved state in `folder`, or None."""
        files = sorted((Path(folder) / STATE_DIR).glob("round_*.pt"))
        if not files:
            return None
        blob = torch.load(files[-1], map_location="cpu", weights_only=False)
        head = SceneCoordinateHead(HeadConfig(**blob.pop("head_config")))
        head.load_state_dict(blob.pop("head"))
        blob["stats"] = [stats_from_dict(s) for s in blob["stats"]]
        return cls(head=head, **blob)
