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
    # With world b outside a reconstruction of world a, world b is a separate part.
    outside = np.array([n[0] == "b" for n in names])
    separate = graph.separate_parts(~outside)
    assert separate and all(outside[part].all() for part in separate)
    assert all(len(graph.matches[e]) == w for e, w in graph.edges.items())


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


def test_a_group_posed_turned_contradicts_its_matches_with_the_rest(synthetic_scene, encode):
    """True poses explain every edge's matches; three neighbouring views turned 40 deg as a group agree
    with each other but not with the rest, and only they are found."""
    from scipy.spatial.transform import Rotation

    from ace0_core.common.geometry import Similarity, camera_centers
    from ace0_core.sfm.viewgraph import contradicted_poses, edge_shares

    scene, folder = synthetic_scene(10, 320, 240, name="pose_check", trajectory="orbit", seed=1, arc_deg=120)
    images = encode(folder, scene=scene)
    matcher = KeypointMatcher()
    graph = build_view_graph(images, matcher)
    order = {name: i for i, name in enumerate(images.names)}
    c2w = np.stack([scene.c2w[scene.names.index(name)] for name in images.names])
    step = np.array([scene.trajectory_index[scene.names.index(name)] for name in order])
    posed = np.ones(len(c2w), bool)

    def check(poses, focal_scale):
        return contradicted_poses(edge_shares(graph, images, matcher, poses, posed, focal_scale), posed)

    assert not check(c2w, 1.0).any()
    wrong = np.isin(step, [6, 7, 8])
    centre = camera_centers(c2w[wrong]).mean(0)
    turn = Similarity(1.0, Rotation.from_euler("y", 40, degrees=True).as_matrix(), np.zeros(3))
    turned = c2w.copy()
    turned[wrong] = turn.apply_to_poses(c2w[wrong])
    turned[wrong, :3, 3] += centre - turn.apply_to_points(centre)
    np.testing.assert_array_equal(check(turned, 1.0), wrong)
    # A focal 10% off still explains the true poses' matches (a polished focal is closer than that).
    assert not check(c2w, 1.1).any()


def test_a_group_is_refused_where_its_contradictions_outnumber_the_rest_of_its_evidence():
    from ace0_core.sfm.viewgraph import groups_taken

    agree = [(0, 1), (1, 2), (3, 4)]
    both = np.ones(6, bool)
    both[5] = False  # in no agreeing pair: in no group
    assert groups_taken(6, agree, []).tolist() == both.tolist()
    assert groups_taken(6, agree, [(2, 3)]).tolist() == [True, True, True, False, False, False]
    # Pairs that neither agree nor contradict weigh against the contradictions ...
    assert groups_taken(6, agree, [(2, 3)], [(1, 3)]).tolist() == both.tolist()
    # ... until the contradictions outnumber them.
    assert groups_taken(6, agree, [(2, 3), (0, 4)], [(1, 3)]).tolist() == [True, True, True, False, False, False]
    # One contradiction may be a false match: with two required, it refuses nothing.
    assert groups_taken(6, agree, [(2, 3)], min_against=2).tolist() == both.tolist()
    # Alone, an image in no agreeing pair is a group of its own, refused like the others.
    assert groups_taken(6, agree, [(2, 5), (1, 5)], alone=True, min_against=2).tolist() == [True] * 5 + [False]
    # Weighted (the extension weighs a pair by its verified matches): weak pairs refuse nothing ...
    assert groups_taken(6, agree, [(2, 3), (0, 4)], weights=[50, 59], min_weight=200).tolist() == both.tolist()
    # ... strong ones refuse as before.
    refused = [True, True, True, False, False, False]
    assert groups_taken(6, agree, [(2, 3), (0, 4)], weights=[150, 59], min_weight=200).tolist() == refused


def test_a_chain_posed_after_the_loop_is_strained_where_it_closes_on_a_strong_edge_it_does_not_explain():
    """Images 0-3 the loop posed, 4-7 a chain posed after it (each agreeing with the next), 8-9 two more
    joiners of their own: the chain's closing edge to image 0 explains a third of its matches, so the
    chain is strained as a whole, not the other joiners; a weak closing edge, or the loop's own strong
    edges explaining as little (poses a degree or two off), say nothing."""
    from ace0_core.sfm.viewgraph import PoseCheckConfig, strained_joiners

    config = PoseCheckConfig()
    strong, weak = config.strain_matches, config.strain_matches - 1
    counts = {(0, 1): strong, (1, 2): strong, (2, 3): strong, (0, 2): strong, (3, 4): strong, (4, 5): strong}
    counts.update({(5, 6): strong, (6, 7): strong, (0, 7): strong, (8, 9): strong, (2, 8): strong})
    shares = {pair: 0.95 for pair in counts}
    shares[(0, 7)] = 0.33

    def graph(counts):
        return ViewGraph(10, dict(counts), {pair: np.zeros((n, 2), int) for pair, n in counts.items()})

    joiners = np.arange(10) >= 4
    bent = strained_joiners(graph(counts), shares, joiners, config)
    assert bent.tolist() == [False] * 4 + [True] * 4 + [False] * 2
    assert not strained_joiners(graph({**counts, (0, 7): weak}), shares, joiners, config).any()
    noisy = {**shares, (1, 2): 0.1}  # one of the loop's four strong edges explains little: 25% > strain_noise
    assert not strained_joiners(graph(counts), noisy, joiners, config).any()
    # With the closing edge explained, no joiner is strained.
    assert not strained_joiners(graph(counts), {**shares, (0, 7): 0.95}, joiners, config).any()
