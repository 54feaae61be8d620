"""Writing a reconstruction's folder: poses, point cloud, camera frustums, plot, statistics."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from ace0_core.common.geometry import format_pose_line
from ace0_core.io.files import atomic_write_bytes, atomic_write_text
from ace0_core.io.poses import PosedFrame, write_transforms
from ace0_core.io.result import (
    CAMERAS_FILE,
    PLOT_FILE,
    POINT_CLOUD_FILE,
    POSES_FILE,
    STATS_FILE,
    TRANSFORMS_FILE,
    Reconstruction,
)


def ply_bytes(vertices: np.ndarray, colors: np.ndarray, faces: np.ndarray | None = None) -> bytes:
    """A binary little-endian PLY of coloured vertices (and optional triangles)."""
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    vtype = np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)])
    v = np.empty(len(vertices), vtype)
    v["xyz"], v["rgb"] = vertices, colors
    out = io.BytesIO()
    out.write(("\n".join(header) + "\n").encode())
    out.write(v.tobytes())
    if faces is not None:
        ftype = np.dtype([("n", "u1"), ("idx", "<i4", 3)])
        f = np.empty(len(faces), ftype)
        f["n"], f["idx"] = 3, faces
        out.write(f.tobytes())
    return out.getvalue()


def _round_colors(rounds: np.ndarray) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    top = max(1, int(rounds.max()))
    return np.array([cmap(max(r, 0) / top)[:3] for r in rounds])


def frustum_mesh(rec: Reconstruction, size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera frustums of registered images as triangles, coloured by the round they joined."""
    verts, cols, faces = [], [], []
    rgb = (_round_colors(rec.joined_round) * 255).astype(np.uint8)
    for i in np.flatnonzero(rec.registered):
        k = rec.intrinsics[i]
        corners = np.array([[0, 0], [k.width, 0], [k.width, k.height], [0, k.height]], float)
        rays = np.c_[(corners - [k.cx, k.cy]) / [k.fx, k.fy], np.ones(4)] * size
        local = np.vstack([np.zeros(3), rays])
        world = local @ rec.poses[i][:3, :3].T + rec.poses[i][:3, 3]
        base = len(verts) * 5
        verts.append(world)
        cols.append(np.repeat(rgb[i][None], 5, 0))
        faces += [[base, base + 1 + a, base + 1 + (a + 1) % 4] for a in range(4)]
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3), int)
    return np.concatenate(verts), np.concatenate(cols), np.array(faces)


def plot_reconstruction(rec: Reconstruction, path: Path) -> None:
    """Top view and side view of the points and camera centres, cameras coloured by round."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reg = np.flatnonzero(rec.registered)
    centres = rec.poses[reg, :3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, (a, b, title) in zip(axes, [(0, 2, "top view (x, z)"), (0, 1, "front view (x, y)")]):
        if len(rec.points):
            pts = rec.points[
                np.random.default_rng(0).choice(len(rec.points), min(len(rec.points), 30000), replace=False)
            ]
            ax.scatter(pts[:, a], pts[:, b], s=0.3, c="0.6", alpha=0.5, linewidths=0)
        sc = ax.scatter(
            centres[:, a],
            centres[:, b],
            c=rec.joined_round[reg],
            cmap="viridis",
            s=18,
            vmin=0,
            vmax=max(1, rec.joined_round.max()),
            edgecolors="k",
            linewidths=0.3,
        )
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        if b == 1:
            ax.invert_yaxis()  # OpenCV y points down
    fig.colorbar(sc, ax=axes, label="round joined (0 = seed)", shrink=0.8)
    fig.suptitle(f"ACE0: {int(rec.registered.sum())}/{len(rec)} registered, {int(rec.reliable.sum())} reliable")
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def write_reconstruction(rec: Reconstruction, folder: Path) -> None:
    """Write transforms.json, poses.txt, point_cloud.ply, cameras.ply, reconstruction.png, stats.json."""
    folder = Path(folder)
    frames = [
        PosedFrame(
            name=name,
            file_path=os.path.relpath(Path(path).resolve(), folder.resolve()),
            c2w=rec.poses[i],
            intrinsics=rec.intrinsics[i],
            radial=rec.radial,
            confidence=float(rec.confidence[i]),
            extra={
                "registered": bool(rec.registered[i]),
                "reliable": bool(rec.reliable[i]),
                "round": int(rec.joined_round[i]),
            },
        )
        for i, (name, path) in enumerate(zip(rec.names, rec.paths))
    ]
    write_transforms(folder / TRANSFORMS_FILE, frames, {"ply_file_path": POINT_CLOUD_FILE})
    lines = [
        format_pose_line(n, rec.poses[i], rec.intrinsics[i].fx, rec.confidence[i]) for i, n in enumerate(rec.names)
    ]
    atomic_write_text(folder / POSES_FILE, "\n".join(lines) + "\n")
    atomic_write_bytes(folder / POINT_CLOUD_FILE, ply_bytes(rec.points, rec.colors))
    reg = rec.poses[rec.registered, :3, 3]
    extent = float(np.median(np.linalg.norm(reg - reg.mean(0), axis=1))) if len(reg) > 1 else 1.0
    atomic_write_bytes(folder / CAMERAS_FILE, ply_bytes(*frustum_mesh(rec, 0.1 * max(extent, 1e-3))))
    plot_reconstruction(rec, folder / PLOT_FILE)
    stats = {
        "registered": int(rec.registered.sum()),
        "reliable": int(rec.reliable.sum()),
        "images": len(rec),
        "focal": [k.fx for k in rec.intrinsics][:1],
        "radial": rec.radial,
        "run": rec.run,
        "separate_parts": rec.parts,
        "focal_source": rec.focal_source,
        "checks": rec.checks,
        "failures": rec.failures,
        "stage_posed": rec.stage_posed,
        "rounds": rec.rounds,
    }
    atomic_write_text(folder / STATS_FILE, json.dumps(stats, indent=2) + "\n")
