"""Supervised ACE on real scenes: map the even frames with their reference poses, relocalize the odd ones.

    python -m benchmark.supervised --scenes ../shared/scenes/fox ... --presets cpu paper

Prints and writes (``--output``, JSON) per scene and preset: share within 5 deg/5%, median
rotation and centre error of the odd frames after similarity alignment, mapping time,
registration ms per image (encoding excluded) and the peak resident memory of the process.
"""

from __future__ import annotations

import json
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from ace0_core.common.console import CONSOLE
from ace0_core.common.errors import exit_on_user_error
from ace0_core.common.evaluation import evaluate_poses
from ace0_core.io.images import load_image_collection, with_cameras
from ace0_core.io.poses import read_transforms
from ace0_core.presets import PRESETS
from ace0_core.scr.relocalizer import map_scene, relocalize


def run_scene(scene: Path, preset: str, device: str = "cpu") -> dict:
    """Map even reference frames, relocalize odd ones; returns the metrics as a dict."""
    frames = {f.name: f for f in read_transforms(scene / "reference.json")}
    paths = [p for p in sorted((scene / "images").iterdir()) if p.name in frames]
    cams = {n: f.intrinsics for n, f in frames.items()}
    train = with_cameras(load_image_collection(paths[0::2]), cams)
    query = with_cameras(load_image_collection(paths[1::2]), cams)
    start = time.perf_counter()
    model, result = map_scene(train, {n: f.c2w for n, f in frames.items()}, PRESETS[preset].for_map(), device)
    mapping_s = time.perf_counter() - start
    reg = relocalize(model, query, device)
    metrics = evaluate_poses(
        {n: reg.poses[i] for i, n in enumerate(query.names)}, {n: frames[n].c2w for n in query.names}
    )
    return {
        "scene": scene.name,
        "preset": preset,
        "mapped": len(train),
        "queries": len(query),
        "share_5deg_5pct": metrics.share_5deg_5pct,
        "median_rotation_deg": metrics.median_rotation_deg,
        "median_centre_error": metrics.median_centre_error,
        "registered": int(reg.registered.sum()),
        "mapping_seconds": mapping_s,
        "mapping_iterations": result.iterations,
        "registration_ms_per_image": 1000 * reg.seconds_per_image,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


@dataclass
class SupervisedBenchmark:
    """Supervised ACE (map even frames with reference poses, relocalize odd frames) on scene folders."""

    scenes: list[Path] = field(default_factory=list)
    """Scene folders with images/ and reference.json."""
    presets: list[Literal["cpu", "paper"]] = field(default_factory=lambda: ["cpu"])
    """Engine presets to run."""
    device: str = "cpu"
    """Torch device."""
    output: Path | None = None
    """Optional JSON file for the results."""

    def main(self) -> None:
        rows = []
        for scene in self.scenes:
            for preset in self.presets:
                row = run_scene(scene, preset, self.device)
                rows.append(row)
                CONSOLE.print(json.dumps(row))
        if self.output is not None:
            self.output.write_text(json.dumps(rows, indent=2) + "\n")


@exit_on_user_error
def entrypoint() -> None:
    tyro.cli(SupervisedBenchmark).main()


if __name__ == "__main__":
    entrypoint()
