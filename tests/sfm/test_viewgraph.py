"""The view graph: images of one scene are connected, two scenes with no shared views are never joined."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from ace0_core.sfm.matching import KeypointMatcher
from ace0_core.sfm.viewgraph import ViewGraph, build_view_graph


@pytest.fixture(scope="module")
def two_scenes(synthetic_scene, encode, tmp_path_factory):
    """8 views of one synthetic world and 5 of another (different textures and boxes), in one folder."""
    folder = tmp_path_factory.mktemp("two_scenes")
    (folder / "images").mkdir()
    for prefix, (n, seed, arc) in {"a": (8, 1, 90), "b": (5, 7, 60)}.items():
        _, source = synthetic_scene(n, 320, 240, name=f"world{seed}", trajectory="orbit", seed=seed, arc_deg=arc)
        for path in sorted((source / "images").iterdir()):
            shutil.copy(path, folder / "images" / f"{prefix}_{path.name}")
    return encode(folder, short_side=240)


def test_two_worlds_are_two_parts_and_each_is_connected(two_scenes):
    graph = build_view_graph(two_scenes, KeypointMatcher())
    names = two_scenes.names
    parts = [[names[i][0] for i in part] for part in graph.components()]
    assert all(names[i][0] == names[j][0] for i, j in graph.edges)  # no edge across the worlds
    assert parts[0] == ["a"] * 8  # one world's orbit is one connected part
    assert all(set(part) == {"b"} for part in parts[1:]) and sum(map(len, parts[1:])) == 5
    assert len(graph.edges) >= 7 + 2  # a chain through each world at least
    # With world b and one image of world a outside a reconstruction, only their edges are verified,
    # and they give the same separate parts as the whole graph.
    outside = np.array([n[0] == "b" for n in names])
    outside[0] = True
    partial = build_view_graph(two_scenes, KeypointMatcher(), involving=outside)
    assert partial.edges == {e: w for e, w in graph.edges.items() if outside[e[0]] or outside[e[1]]}
    parts = [p.tolist() for p in graph.separate_parts(~outside)]
    assert [p.tolist() for p in partial.separate_parts(~outside)] == parts and parts


def test_components_among_a_subset_and_links():
    graph = ViewGraph(6, {(0, 1): 80, (1, 2): 70, (3, 4): 90, (2, 5): 60})
    assert [p.tolist() for p in graph.components()] == [[0, 1, 2, 5], [3, 4]]
    keep = np.array([False, True, True, True, True, True])
    assert [p.tolist() for p in graph.components(among=keep)] == [[1, 2, 5], [3, 4]]
    assert graph.linked(np.array([5]), np.array([2])) and not graph.linked(np.array([3, 4]), np.array([0, 1, 2]))
    assert graph.degree().tolist() == [80, 150, 130, 90, 90, 60]
    assert graph.best_connected(2).tolist() == [1, 2]
    # 3 and 4 have no match to the registered images: a part of their own; 5 matches 2, so it is not.
    registered = np.array([True, True, True, False, False, False])
    assert [p.tolist() for p in graph.separate_parts(registered)] == [[3, 4]]
    assert graph.separate_parts(registered, min_size=3) == []
