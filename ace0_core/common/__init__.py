"""Shared layer: console, errors, devices and precision, geometry, the frozen encoder, encoded images, evaluation."""
