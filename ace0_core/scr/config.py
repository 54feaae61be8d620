"""The scene coordinate part of the engine's settings: head, training buffer, mapping schedule, registration."""

from __future__ import annotations

from dataclasses import dataclass, replace

from ace0_core.scr.buffer import BufferConfig
from ace0_core.scr.head import HeadConfig
from ace0_core.scr.mapping import MappingConfig
from ace0_core.scr.precision import Precision
from ace0_core.scr.registration import RegistrationConfig


@dataclass(frozen=True)
class ScrConfig:
    """What trains a scene coordinate regressor from posed images and relocalizes against it."""

    head: HeadConfig
    mapping: MappingConfig
    buffer: BufferConfig = BufferConfig()
    registration: RegistrationConfig = RegistrationConfig()

    def with_precision(self, precision: Precision, encoder: Precision | None = None):
        """The same settings with the head trained (mapping) and applied (registration) in `precision`,
        and the training buffer's encoder passes in `encoder` (default: `precision`)."""
        return replace(
            self,
            mapping=replace(self.mapping, precision=precision),
            registration=replace(self.registration, precision=precision),
            buffer=replace(self.buffer, precision=precision if encoder is None else encoder),
        )
