"""Named bundles of engine settings: `cpu` (minutes on a laptop CPU) and `paper` (the published defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from ace0_core.buffer import BufferConfig
from ace0_core.head import HEAD_PRESETS, HeadConfig
from ace0_core.mapping import MAPPING_PRESETS, MappingConfig
from ace0_core.registration import RegistrationConfig


@dataclass(frozen=True)
class EnginePreset:
    """Everything that sets the engine's speed/accuracy trade."""

    head: HeadConfig
    mapping: MappingConfig
    buffer: BufferConfig = BufferConfig()
    registration: RegistrationConfig = RegistrationConfig()


PRESETS = {
    "cpu": EnginePreset(head=HEAD_PRESETS["cpu"], mapping=MAPPING_PRESETS["cpu"]),
    "paper": EnginePreset(head=HEAD_PRESETS["paper"], mapping=MAPPING_PRESETS["paper"]),
}
