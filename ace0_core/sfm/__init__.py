"""Classical geometry added to ACE0: keypoint matching, triangulation, focal self-calibration, the bundle-adjustment polish."""
