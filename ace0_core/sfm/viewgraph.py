"""Which images see the same part of the scene: a view graph from verified keypoint matches (not in the paper).

Each image is matched with its few most similar others (global descriptors), and a pair is an
edge where a fundamental matrix (no focal needed) explains enough of its mutual-nearest-neighbour
matches. The cost grows linearly with the images. The graph gives the loop a connected seed and
tells a collection that falls apart into parts with no shared views from one that does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from ace0_core.common.features import EncodedImages
from ace0_core.sfm.matching import RANSAC_ITERATIONS, KeypointMatcher, likely_neighbours, ransac_options


@dataclass(frozen=True)
class ViewGraphConfig:
    """How the view graph is built."""

    neighbours: int = 5
    """Each image is matched with this many most similar others."""
    min_inliers: int = 120
    """A pair is an edge with this many matches (of 2048 keypoints) consistent with one fundamental matrix
    (a fundamental matrix, with 7 degrees of freedom, finds up to about 90 such matches between unrelated views)."""
    epipolar_px: float = 2.0
    """Epipolar threshold of the fundamental-matrix RANSAC (network pixels)."""
    ransac_iterations: int = RANSAC_ITERATIONS
    """RANSAC iterations per pair (an edge's inlier ratio is high; unrelated pairs need not run long)."""


@dataclass
class ViewGraph:
    """Verified image pairs and their inlier counts."""

    num_images: int
    edges: dict[tuple[int, int], int]
    """(i, j) with i < j -> verified matches."""

    def degree(self) -> np.ndarray:
        """(N,) verified matches summed over each image's edges."""
        degree = np.zeros(self.num_images, np.int64)
        for (i, j), inliers in self.edges.items():
            degree[i] += inliers
            degree[j] += inliers
        return degree

    def components(self, among: np.ndarray | None = None) -> list[np.ndarray]:
        """Connected parts (image indices, sorted), largest first; `among` (N,) bool keeps only the
        edges between those images (the others are left out)."""
        keep = np.ones(self.num_images, bool) if among is None else np.asarray(among, bool)
        parent = np.arange(self.num_images)

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i, j in self.edges:
            if keep[i] and keep[j]:
                parent[root(i)] = root(j)
        groups: dict[int, list[int]] = {}
        for i in np.flatnonzero(keep):
            groups.setdefault(root(int(i)), []).append(int(i))
        return sorted((np.array(g) for g in groups.values()), key=lambda g: (-len(g), g[0]))

    def linked(self, group: np.ndarray, others: np.ndarray) -> bool:
        """Whether any edge joins an image of `group` to one of `others` (index arrays)."""
        a, b = set(group.tolist()), set(others.tolist())
        return any((i in a and j in b) or (i in b and j in a) for i, j in self.edges)

    def best_connected(self, count: int) -> np.ndarray:
        """The `count` images of the largest part with the most verified matches, best first."""
        largest = self.components()[0]
        return largest[np.argsort(-self.degree()[largest], kind="stable")[:count]]

    def separate_parts(self, registered: np.ndarray, min_size: int = 2) -> list[np.ndarray]:
        """Groups of at least `min_size` unregistered images connected among themselves and not to
        any registered one (`registered`: (N,) bool): parts a reconstruction shares no views with."""
        registered = np.asarray(registered, bool)
        posed = np.flatnonzero(registered)
        parts = self.components(among=~registered)
        return [part for part in parts if len(part) >= min_size and not self.linked(part, posed)]


def build_view_graph(
    images: EncodedImages,
    matcher: KeypointMatcher,
    config: ViewGraphConfig = ViewGraphConfig(),
    involving: np.ndarray | None = None,
) -> ViewGraph:
    """The view graph of `images` (see the module docstring). involving: (N,) bool; only the
    candidate pairs with at least one such image are verified (enough for `separate_parts` of the
    images outside a reconstruction, at a cost that grows with their number, not with N)."""
    edges = {}
    for i, j in likely_neighbours(images, config.neighbours):
        if involving is not None and not (involving[i] or involving[j]):
            continue
        i1, i2 = matcher.match_indices(images, i, j)
        if len(i1) < config.min_inliers:
            continue
        _, info = poselib.estimate_fundamental(
            matcher.pixels(images, i, i1),
            matcher.pixels(images, j, i2),
            ransac_options(config.ransac_iterations, max_epipolar_error=config.epipolar_px),
            {},
        )
        inliers = int(np.sum(info["inliers"]))
        if inliers >= config.min_inliers:
            edges[(i, j)] = inliers
    return ViewGraph(len(images), edges)
