"""Named bundles of engine settings: `cpu` (minutes on a laptop CPU) and `paper` (the published defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from ace0_core.buffer import BufferConfig
from ace0_core.head import HEAD_PRESETS, HeadConfig
from ace0_core.mapping import MAPPING_PRESETS, MappingConfig
from ace0_core.registration import RegistrationConfig
from ace0_core.twoview import TwoViewCheckConfig


@dataclass(frozen=True)
class EnginePreset:
    """Everything that sets the engine's speed/accuracy trade."""

    head: HeadConfig
    mapping: MappingConfig
    buffer: BufferConfig = BufferConfig()
    registration: RegistrationConfig = RegistrationConfig()
    two_view: TwoViewCheckConfig = TwoViewCheckConfig()
    refit_from_scratch: bool = True
    """ACE0's final refit with a new head (the paper) or with the last round's head trained further."""
    num_seeds: int = 5
    """Seed images ACE0 tries (the paper: 5)."""
    refit_scale: float = 1.0
    """The final refit's iteration counts relative to a mapping round's."""
    seed_batch_size: int | None = None
    """Mapping batch of the seed trials (None: the rounds' batch). A seed maps one or two images."""


PRESETS = {
    # Warm refit: at the 10x shorter schedule a new head ends less converged than the last
    # round's (fox: median rotation 2.09 deg after the last round, 2.73 after a refit from scratch).
    # The refit is as long as a round: a 3x longer one took fox from 70% to 88% within 5 deg / 5%
    # (median 2.15 -> 1.88 deg), but after the bundle-adjustment polish the short refit is as good
    # (100%, 0.65 deg against 100%, 0.70 deg; the same loop state) and about 600 s quicker on one core.
    # Half a round (1250 iterations) is enough before the polish: fox 100%, 0.37 deg (1x: 0.39 deg).
    # Seed trials map one or two images: half the batch (2560) costs 40% less per iteration and
    # their models registered as many images on fox (27/25/15% against 25/25/19%).
    "cpu": EnginePreset(head=HEAD_PRESETS["cpu"], mapping=MAPPING_PRESETS["cpu"], refit_from_scratch=False,
                        num_seeds=3, refit_scale=0.5, seed_batch_size=2560),
    "paper": EnginePreset(head=HEAD_PRESETS["paper"], mapping=MAPPING_PRESETS["paper"]),
}
