"""Shared layer: image collections, pose files (transforms.json, COLMAP), atomic writes, a reconstruction's outputs."""
