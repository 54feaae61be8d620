"""The ACE0 paper's learned part: scene coordinate head, training buffer, mapping, refiners, registration, relocalizer."""
