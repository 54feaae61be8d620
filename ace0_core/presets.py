"""Named bundles of engine settings: `cpu` (minutes on a laptop CPU) and `paper` (the published defaults)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from ace0_core.scr.config import ScrConfig
from ace0_core.scr.head import HEAD_PRESETS
from ace0_core.scr.mapping import MAPPING_PRESETS, scaled_schedule
from ace0_core.twoview import TwoViewCheckConfig


@dataclass(frozen=True)
class EnginePreset(ScrConfig):
    """Everything that sets the engine's speed/accuracy trade: the scene coordinate part and the loop's."""

    two_view: TwoViewCheckConfig = TwoViewCheckConfig()
    refit_from_scratch: bool = True
    """ACE0's final refit with a new head (the paper) or with the last round's head trained further."""
    num_seeds: int = 5
    """Seed images ACE0 tries (the paper: 5)."""
    seed_enough: float = 1.0
    """A seed trial whose model registers at least this share of the other images ends the trials
    (`seed_trials_end`; 1.0: only when every image registers)."""
    refit_scale: float = 1.0
    """The final refit's iteration counts relative to a mapping round's."""
    seed_batch_size: int | None = None
    """Mapping batch of the seed trials (None: the rounds' batch). A seed maps one or two images."""
    map_scale: float = 1.0
    """`ace0 map`'s iteration counts relative to a round's: a map is trained once and no polish follows."""
    min_new_share: float = 0.0
    """The loop also ends after a round that registers fewer new images than this share of the images
    to pose (`loop_ends`; 0: only the paper's rule, under 1% growth): the polish's PnP on its tracks and
    the extension pose the rest instead of a round per straggler."""

    @property
    def trial_batch_size(self) -> int:
        """The seed trials' mapping batch."""
        return self.seed_batch_size or self.mapping.batch_size

    def for_map(self) -> "EnginePreset":
        """The settings `ace0 map` trains a supervised scene model with."""
        if self.map_scale == 1.0:
            return self
        return replace(self, mapping=scaled_schedule(self.mapping, self.map_scale))


PRESETS = {
    # The cpu preset: a 128-wide head (scr.head), a 25x shorter schedule at half the batch
    # (scr.mapping), the refit warm and half a round long
    # (at this schedule a new head ends less converged than the last round's, and the polish
    # carries the final accuracy), 3 seeds whose trials map at half the batch (a seed maps one
    # or two images) and end at the first that registers half the others; the loop ends after a
    # round that adds under a tenth of the images (the polish poses the rest); `ace0 map`, with no
    # polish after it, trains 2.5 rounds' schedule.
    # Measurements behind these choices: docs/experiments.md.
    "cpu": EnginePreset(
        head=HEAD_PRESETS["cpu"],
        mapping=MAPPING_PRESETS["cpu"],
        refit_from_scratch=False,
        num_seeds=3,
        seed_enough=0.5,
        refit_scale=0.5,
        seed_batch_size=1280,
        map_scale=2.5,
        min_new_share=0.1,
    ),
    "paper": EnginePreset(head=HEAD_PRESETS["paper"], mapping=MAPPING_PRESETS["paper"]),
}
