"""Shared layer: console, errors, devices, geometry, the frozen encoder, encoded images, evaluation."""
