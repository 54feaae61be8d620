"""Which images see the same part of the scene: a view graph from verified keypoint matches (not in the paper).

Each image is matched with its few most similar others (global descriptors), and a pair is an
edge where a fundamental matrix (no focal needed) explains enough of its mutual-nearest-neighbour
matches. The cost grows linearly with the images. The graph gives the loop a connected seed, tells
a collection that falls apart into parts with no shared views from one that does not, and checks
the final poses: a group of images posed from the wrong side of an object agrees with itself, but
not with the matches its images share with the rest (`contradicted_poses`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import poselib

from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import invert_pose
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


@dataclass(frozen=True)
class PoseCheckConfig:
    """When the poses of an edge's images agree with its matches (`contradicted_poses`)."""

    explained_px: float = 3.0
    """A match is explained by two poses within this distance (network pixels): Sampson distance to the
    epipolar line of their relative pose, or the transfer by their relative rotation alone (the images
    turn on the spot)."""
    agree_share: float = 0.5
    """Poses that explain at least this share of the edge's matches agree ..."""
    contradict_share: float = 0.15
    """... and below this share contradict; between the two they neither agree nor contradict (a group's
    contradicting edges must outnumber those, `groups_taken`). Measured on final poses: correct pairs
    explain a median 95-100% on britishmuseum_mold_cape, fox, templering, kitti and fern, 30-95% on
    opensfm_lund (its focal 12% off; edges on repeated facades down to 3%); pairs across a group posed
    from the other side of an object 4-10%."""
    min_contradicting: int = 2
    """A group is refused on at least this many contradicting edges: one edge can be a false match on
    repeated or symmetric structure (on britishmuseum_mold_cape one correct image's only edge matched
    the object's other side: 1% explained)."""
    strain_matches: int = 300
    """`strained_joiners`: an edge with this many verified matches is strong: its images see the same
    surface, so poses that explain under `agree_share` of its matches are wrong (on the final poses of
    every shared scene but a hand-held video, no strong edge of two images the loop posed explained
    under 50%) ..."""
    strain_noise: float = 0.02
    """... unless more than this share of the strong edges among the loop's own images explain as little
    (tum_fr1_rpy@300, poses a degree or two off: 7.6%); then such an edge says nothing."""


@dataclass
class ViewGraph:
    """Verified image pairs and their inlier counts."""

    num_images: int
    edges: dict[tuple[int, int], int]
    """(i, j) with i < j -> verified matches."""
    matches: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    """(i, j) -> keypoint indices (M, 2) of the verified matches in i and j."""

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
) -> ViewGraph:
    """The view graph of `images` (see the module docstring)."""
    edges, matches = {}, {}
    for i, j in likely_neighbours(images, config.neighbours):
        i1, i2 = matcher.match_indices(images, i, j)
        if len(i1) < config.min_inliers:
            continue
        _, info = poselib.estimate_fundamental(
            matcher.pixels(images, i, i1),
            matcher.pixels(images, j, i2),
            ransac_options(config.ransac_iterations, max_epipolar_error=config.epipolar_px),
            {},
        )
        inliers = np.asarray(info["inliers"], bool)
        if inliers.sum() >= config.min_inliers:
            edges[(i, j)] = int(inliers.sum())
            matches[(i, j)] = np.stack([i1[inliers], i2[inliers]], axis=1)
    return ViewGraph(len(images), edges, matches)


def contradicted_poses(
    shares: dict[tuple[int, int], float], posed: np.ndarray, config: PoseCheckConfig = PoseCheckConfig()
) -> np.ndarray:
    """(N,) bool: posed images whose poses the view graph's matches contradict.

    Each edge of two posed images agrees or contradicts by the share of its matches their poses
    explain (`edge_shares`, `PoseCheckConfig`); posed images linked by agreeing edges form groups
    (`groups_taken`), and the images of a group that contradicts a larger one are returned. An image
    without edges to check is not.
    """
    agree, contradict, between = [], [], []
    for pair, share in shares.items():
        (agree if share >= config.agree_share else contradict if share < config.contradict_share else between).append(
            pair
        )
    return posed & ~groups_taken(
        len(posed), agree, contradict, between, alone=True, min_against=config.min_contradicting
    )


def edge_shares(
    graph: ViewGraph,
    images: EncodedImages,
    matcher: KeypointMatcher,
    c2w: np.ndarray,
    posed: np.ndarray,
    focal_scale: float,
    config: PoseCheckConfig = PoseCheckConfig(),
) -> dict[tuple[int, int], float]:
    """The share of each edge's matches that the poses of its two images explain (`_explained`), for the
    edges of two `posed` images."""
    w2c = invert_pose(np.asarray(c2w, np.float64))
    shares = {}
    for (i, j), found in graph.matches.items():
        if not (posed[i] and posed[j]):
            continue
        k_i, k_j = (images.intrinsics(v).with_focal_scale(focal_scale).matrix for v in (i, j))
        x_i = np.c_[matcher.pixels(images, i, found[:, 0]), np.ones(len(found))] @ np.linalg.inv(k_i).T
        x_j = matcher.pixels(images, j, found[:, 1])
        relative = w2c[j] @ np.linalg.inv(w2c[i])
        shares[(i, j)] = float(np.mean(_explained(x_i, x_j, relative, k_j, config.explained_px)))
    return shares


def strained_joiners(
    graph: ViewGraph,
    shares: dict[tuple[int, int], float],
    joiners: np.ndarray,
    config: PoseCheckConfig = PoseCheckConfig(),
) -> np.ndarray:
    """(N,) bool: images posed after the loop (`joiners`: by PnP on tracks, each from the ones before)
    where that chain bent: a joiner in a strong edge (`PoseCheckConfig.strain_matches`) whose poses explain
    under `agree_share` of its matches, and the joiners linked to it by edges among joiners (a chain is
    bent as a whole, each link agreeing with the next). `shares`: `edge_shares` of the posed images.
    Nothing is strained where the strong edges among the other images explain as little too often
    (`strain_noise`).

    Where the two ends of such a chain meet, or it closes on the loop's images, the last edge shows the
    drift that every edge along it hides, as a group posed from the wrong side shows it on all its edges
    with the rest (`contradicted_poses`)."""
    strong = {pair: share for pair, share in shares.items() if len(graph.matches[pair]) >= config.strain_matches}
    involved = {pair: bool(joiners[pair[0]] or joiners[pair[1]]) for pair in strong}
    settled = np.array([share for pair, share in strong.items() if not involved[pair]])
    out = np.zeros(len(joiners), bool)
    if not len(settled) or np.mean(settled < config.agree_share) > config.strain_noise:
        return out
    for pair, share in strong.items():
        if involved[pair] and share < config.agree_share:
            out[list(pair)] = True
    out &= joiners
    for chain in graph.components(among=joiners):
        out[chain] = out[chain].any()
    return out


def _explained(rays_i: np.ndarray, x_j: np.ndarray, relative: np.ndarray, k_j: np.ndarray, px: float) -> np.ndarray:
    """(M,) bool: matches (rays (M, 3) of image i, pixels (M, 2) of image j) that j's pose relative to
    i's explains within `px`: by the epipolar line, or by the rotation alone."""
    rotation, t = relative[:3, :3], relative[:3, 3]
    rotated = rays_i @ rotation.T
    transfer = rotated @ k_j.T
    with np.errstate(divide="ignore", invalid="ignore"):
        by_rotation = np.linalg.norm(transfer[:, :2] / transfer[:, 2:] - x_j, axis=1) < px
        # The epipolar line of each ray in j's pixels: F x = K_j^-T [t]x R ray.
        lines = np.cross(t, rotated) @ np.linalg.inv(k_j)
        h_j = np.c_[x_j, np.ones(len(x_j))]
        distance = np.abs(np.sum(lines * h_j, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
    return by_rotation | (distance < px)


def groups_taken(
    n: int,
    agree,
    disagree,
    between=(),
    alone: bool = False,
    min_against: int = 1,
    weights=None,
    min_weight: float = 0.0,
) -> np.ndarray:
    """(N,) bool: the images of the groups that stand. Images linked by `agree` pairs form groups,
    taken largest first unless at least `min_against` `disagree` pairs link one to the groups taken
    before, they outnumber its `between` pairs with them (pairs that neither agree nor disagree) and
    their `weights` (one per `disagree` pair, e.g. its matches; 1 each if None) sum to at least
    `min_weight`. A pair across two groups does not agree: it would have joined them. An image in no
    agreeing pair stands in no group, or with `alone` is a group of its own (last)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.asarray(agree, np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    linked = np.ones(n, bool)
    if not alone:
        linked[:] = False
        linked[edges.reshape(-1)] = True
    sizes = np.bincount(component[linked], minlength=component.max() + 1)
    against = component[np.asarray(disagree, np.int64).reshape(-1, 2)].T
    neutral = component[np.asarray(between, np.int64).reshape(-1, 2)].T
    taken = np.zeros(len(sizes), bool)

    weight = np.ones(against.shape[1]) if weights is None else np.asarray(weights, np.float64)

    def with_taken(pairs, group):
        a, b = pairs
        return ((a == group) & taken[b]) | ((b == group) & taken[a])

    for group in np.argsort(-sizes, kind="stable")[: np.count_nonzero(sizes)]:
        refusing = with_taken(against, group)
        count = int(np.sum(refusing))
        taken[group] = (
            count < max(1, min_against)
            or count <= int(np.sum(with_taken(neutral, group)))
            or float(np.sum(weight[refusing])) < min_weight
        )
    return linked & taken[component]
