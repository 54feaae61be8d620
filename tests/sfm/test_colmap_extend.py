"""The extension of a reconstruction by COLMAP's incremental registration, on a synthetic orbit."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from ace0_core.common.evaluation import evaluate_poses
from ace0_core.common.geometry import camera_centers
from ace0_core.sfm import colmap_extend
from ace0_core.sfm.colmap_extend import ExtensionMatches, extend_reconstruction


@pytest.fixture(scope="module")
def orbit(synthetic_scene):
    """12 views around the whole room (neighbours about 30 deg apart), names shuffled."""
    return synthetic_scene(12, 320, 240, name="wide_orbit", trajectory="orbit", seed=1, arc_deg=360, shuffle=True)


def _neighbours_on_the_path(scene, count):
    """`count` images next to each other along the orbit: the only part that is posed."""
    return np.isin(scene.trajectory_index, np.arange(count))


def test_the_images_around_a_posed_pair_join_at_their_true_poses(orbit):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 2)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, start, posed, scene.intrinsics)
    assert result.joined.sum() == (~posed).sum() and result.registered.all(), result.message
    assert not (result.joined & posed).any()
    # The posed pair fixes the frame: the joined poses are in it, up to the pair's similarity.
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.median_rotation_deg < 0.5 and metrics.share_5deg_5pct == 1.0, metrics.summary()
    baseline = np.linalg.norm(np.diff(camera_centers(scene.c2w[posed]), axis=0))
    error = np.linalg.norm(camera_centers(result.poses) - camera_centers(scene.c2w), axis=1)
    assert np.median(error) < 0.1 * baseline  # directly in the given frame, no alignment
    assert 0.97 < result.focal_scale < 1.03
    # COLMAP's points, in the same frame: inside the room.
    margin = 0.02 * np.ptp(scene.bounds, axis=0)
    inside = np.all((result.points > scene.bounds[0] - margin) & (result.points < scene.bounds[1] + margin), axis=1)
    assert len(result.points) > 300 and inside.mean() > 0.95 and result.colors.shape == result.points.shape


def test_kept_poses_stay_exactly_where_they_were(orbit):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 4)
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, scene.c2w, posed, scene.intrinsics, keep_posed=True)
    assert result.joined.sum() >= 6, result.message
    np.testing.assert_allclose(result.poses[posed], scene.c2w[posed], atol=1e-9)


def _counted(monkeypatch, name: str) -> list[int]:
    """Counts the calls of colmap_extend's function `name`."""
    calls, function = [], getattr(colmap_extend, name)
    monkeypatch.setattr(colmap_extend, name, lambda *a, **k: calls.append(1) or function(*a, **k))
    return calls


def _database_focal(matches: ExtensionMatches) -> float:
    db = pycolmap.Database.open(matches.database)
    try:
        return float(db.read_all_cameras()[0].params[0])
    finally:
        db.close()


def test_growths_on_one_set_of_matches_extract_once_and_a_new_camera_only_verifies_again(orbit, monkeypatch):
    """The shipped extension, the probe that refines the camera and the run from COLMAP's camera share
    COLMAP's SIFT (and raw matches): extracted once, each growth what its own `extend_reconstruction`
    gives."""
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 3)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    camera = scene.intrinsics.with_focal_scale(1.1)  # a camera that COLMAP's adjustment moves back
    alone = extend_reconstruction(paths, start, posed, camera, refine_focal=True)
    extractions = _counted(monkeypatch, "_extract")
    with ExtensionMatches(paths, posed, camera) as matches:
        held, refined = matches.grow(start, refine_focal=False), matches.grow(start, refine_focal=True)
        used = Path(matches.database).parent
        corrected = camera.with_focal_scale(refined.focal_scale)
        with matches.reverified(corrected, refined.radial, posed) as again:
            regrown = again.grow(start, refine_focal=True)
            assert _database_focal(again) == pytest.approx(corrected.fx) and _database_focal(matches) == camera.fx
    assert len(extractions) == 1 and not used.exists()  # one extraction; its folder gone after
    assert held.focal_scale == 1.0 and held.registered.all()
    assert refined.focal_scale == pytest.approx(1 / 1.1, rel=0.02) and refined.registered.all()
    metrics = evaluate_poses(dict(zip(scene.names, refined.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.median_rotation_deg < 0.5 and metrics.share_5deg_5pct == 1.0, metrics.summary()
    # From the corrected camera COLMAP's adjustment keeps it, and the poses are as good.
    assert regrown.focal_scale == pytest.approx(1.0, abs=0.01) and regrown.registered.all(), regrown.message
    metrics = evaluate_poses(dict(zip(scene.names, regrown.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.median_rotation_deg < 0.5 and metrics.share_5deg_5pct == 1.0, metrics.summary()
    # Its own run extracts again (COLMAP's threads make the matches differ slightly): the same outcome.
    np.testing.assert_array_equal(alone.registered, refined.registered)
    assert alone.focal_scale == pytest.approx(refined.focal_scale, rel=0.01)


def test_matches_for_images_not_extracted_are_extracted_anew(orbit, monkeypatch):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 3)
    unposed, (a, b, c) = np.flatnonzero(~posed), np.flatnonzero(posed)
    pairs = [(a, b)] + [(min(u, v), max(u, v)) for u in unposed for v in (a, b)]  # the third posed: not seen
    paths = [folder / "images" / name for name in scene.names]
    extractions = _counted(monkeypatch, "_extract")
    with ExtensionMatches(paths, posed, scene.intrinsics, pairs) as matches:
        assert not matches.used[c] and matches.used.sum() == len(paths) - 1
        first = matches.grow(scene.c2w)
        with matches.reverified(scene.intrinsics, 0.0, posed) as every:  # every pair: image c too
            again = every.grow(scene.c2w)
    # Its few pairs leave part of the orbit out; every pair, with image c extracted too, reaches it all.
    assert len(extractions) == 2 and not first.registered.all() and again.registered.all(), again.message


def test_too_few_posed_images_leave_everything_as_it_was(orbit):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 1)
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, scene.c2w, posed, scene.intrinsics)
    assert not result.joined.any() and "needs 2" in result.message
    np.testing.assert_array_equal(result.poses, scene.c2w)


@pytest.mark.parametrize("spoil", ["camera", "points"])
def test_a_model_whose_adjustment_ran_off_is_not_used(orbit, monkeypatch, spoil):
    # On a wide-baseline object scan (every third view of britishmuseum_mold_cape) the loop posed two
    # images, COLMAP joined none to them, and its global refinement of the two, focal and radial term
    # free, ended at x5.2 focal, k +38.5 and no 3D point: that camera reached the export.
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 2)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    grow = colmap_extend._continue

    def spoiled(*args, **kwargs):
        rec = grow(*args, **kwargs)
        if spoil == "camera":
            camera = next(iter(rec.cameras.values()))
            params = camera.params.copy()
            params[0] *= 5.2
            params[camera.extra_params_idxs()[0]] = 38.5
            camera.params = params  # a reference into the reconstruction
        else:
            for point_id in list(rec.point3D_ids()):
                rec.delete_point3D(point_id)
        return rec

    monkeypatch.setattr(colmap_extend, "_continue", spoiled)
    monkeypatch.setattr(colmap_extend, "FROM_SCRATCH_BELOW", 0.0)  # no mapping from scratch either (below)
    result = extend_reconstruction(paths, start, posed, scene.intrinsics, radial=0.01)
    assert "not used" in result.message and ("bogus" if spoil == "camera" else "no 3D point") in result.message
    assert not result.joined.any() and result.focal_scale == 1.0 and result.radial == 0.01
    np.testing.assert_array_equal(result.poses, start)


def test_where_nothing_joins_the_few_posed_images_colmaps_own_mapper_poses_the_collection(orbit, monkeypatch):
    # Every third view of britishmuseum_mold_cape (views about 40 deg apart): the loop posed 2 of 40 and
    # COLMAP's loop joined none to them, where pycolmap from its own initial pair posed 23.
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 2)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    monkeypatch.setattr(colmap_extend, "_continue", lambda *args, **kwargs: None)  # nothing grows from the pair
    result = extend_reconstruction(paths, start, posed, scene.intrinsics)
    assert "its own initial pair" in result.message and result.registered.all(), result.message
    assert result.from_scratch and not result.own_frame
    assert result.joined.sum() == (~posed).sum() and result.reposed[posed].all() and not result.reposed[~posed].any()
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.median_rotation_deg < 0.5 and metrics.share_5deg_5pct == 1.0, metrics.summary()
    # Mapped into the frame of the posed pair, which COLMAP's model holds.
    baseline = np.linalg.norm(np.diff(camera_centers(scene.c2w[posed]), axis=0))
    error = np.linalg.norm(camera_centers(result.poses) - camera_centers(scene.c2w), axis=1)
    assert np.median(error) < 0.1 * baseline
    assert len(result.points) > 300 and 0.97 < result.focal_scale < 1.03


def test_colmaps_mapper_from_scratch_matches_every_pair_the_extension_left_out(orbit, monkeypatch):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 2)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    order = np.argsort(scene.trajectory_index)
    chain = sorted((int(min(a, b)), int(max(a, b))) for a, b in zip(order[:-1], order[1:]))  # neighbours only
    monkeypatch.setattr(colmap_extend, "_continue", lambda *args, **kwargs: None)
    matched = []
    match = colmap_extend._match
    monkeypatch.setattr(
        colmap_extend, "_match", lambda db, names, pairs: matched.append(pairs) or match(db, names, pairs)
    )
    result = extend_reconstruction(paths, start, posed, scene.intrinsics, pairs=chain)
    assert len(matched) == 2 and matched[0] == chain and len(chain) + len(matched[1]) == 12 * 11 // 2
    assert not set(chain) & set(matched[1]) and result.from_scratch and result.registered.all(), result.message


def test_a_model_from_scratch_that_contradicts_the_posed_images_keeps_its_own_frame(orbit, monkeypatch):
    # On that subset ACE0's seed pair was 30 deg off in relative rotation (a weak pair, 107 inliers):
    # COLMAP's model of it cannot be mapped into the pair's frame.
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 2)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    turned = np.flatnonzero(posed)[1]
    start[turned, :3, :3] = start[turned, :3, :3] @ Rotation.from_euler("y", 30, degrees=True).as_matrix()
    paths = [folder / "images" / name for name in scene.names]
    monkeypatch.setattr(colmap_extend, "_continue", lambda *args, **kwargs: None)
    result = extend_reconstruction(paths, start, posed, scene.intrinsics)
    assert result.from_scratch and result.own_frame and "its own frame" in result.message, result.message
    assert result.registered.all() and result.reposed[posed].all()
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.median_rotation_deg < 0.5 and metrics.share_5deg_5pct == 1.0, metrics.summary()


def test_no_mapping_from_scratch_where_a_quarter_of_the_images_are_posed(orbit, monkeypatch):
    scene, folder = orbit
    posed = _neighbours_on_the_path(scene, 3)  # 3 of 12
    paths = [folder / "images" / name for name in scene.names]
    monkeypatch.setattr(colmap_extend, "_continue", lambda *args, **kwargs: None)
    calls = _counted(monkeypatch, "_map_from_scratch")
    result = extend_reconstruction(paths, scene.c2w, posed, scene.intrinsics)
    assert not calls and not result.joined.any() and "no point" in result.message
    np.testing.assert_array_equal(result.poses, scene.c2w)


def test_a_large_collection_matches_only_around_the_images_without_a_pose():
    from ace0_core.reconstruct import _extension_pairs

    class Similar:  # images on a line: the nearer, the more similar
        def similarity(self):
            x = np.arange(200.0)
            return -np.abs(x[:, None] - x[None])

    registered = np.ones(200, bool)
    registered[[50, 150]] = False
    pairs = _extension_pairs(Similar(), registered, count=4, posed_count=2)
    with_unposed = {p for p in pairs if 50 in p or 150 in p}
    assert with_unposed == {(48, 50), (49, 50), (50, 51), (50, 52), (148, 150), (149, 150), (150, 151), (150, 152)}
    touched = {i for p in with_unposed for i in p} - {50, 150}
    posed_pairs = set(pairs) - with_unposed
    assert {i for p in posed_pairs for i in p} <= touched  # nothing far from the unposed images is matched
    assert all(sum(i in p for p in posed_pairs) >= 1 for i in touched)
    assert len(pairs) < 30


def test_a_misplaced_group_of_posed_images_is_posed_anew(orbit):
    """Three neighbouring views posed 10 deg and half a baseline off, as a group (consistent with each
    other): their relative poses to the rest disagree with the two-view geometries, so they do not
    anchor COLMAP's loop, which poses them again at their true poses."""
    from scipy.spatial.transform import Rotation

    from ace0_core.common.geometry import Similarity

    scene, folder = orbit
    wrong = np.isin(scene.trajectory_index, [5, 6, 7])
    unposed = np.isin(scene.trajectory_index, [10])
    centres = camera_centers(scene.c2w[wrong])
    offset = Similarity(
        1.0, Rotation.from_euler("y", 10, degrees=True).as_matrix(), np.zeros(3)
    )  # about the group's own centre, then shifted
    moved = offset.apply_to_poses(scene.c2w[wrong])
    moved[:, :3, 3] += centres.mean(0) - offset.apply_to_points(centres.mean(0)) + np.array([0.3, 0.0, 0.0])
    start = scene.c2w.copy()
    start[wrong] = moved
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, start, ~unposed, scene.intrinsics)
    assert result.reposed[wrong].all() and not result.reposed[~wrong].any(), result.message
    assert result.joined[unposed].all()
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert max(metrics.per_frame[name][0] for name in np.array(scene.names)[wrong]) < 1.0, metrics.summary()


def test_only_the_images_of_the_pairs_are_matched(orbit):
    """Pairs given (as for a large collection): images in none of them are not looked at and keep their pose."""
    scene, folder = orbit
    step = scene.trajectory_index
    index = {int(s): i for i, s in enumerate(step)}
    posed = ~np.isin(step, [3])
    pairs = sorted({tuple(sorted((index[a], index[b]))) for a, b in [(3, 2), (3, 4), (2, 4), (1, 2), (4, 5), (1, 5)]})
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, start, posed, scene.intrinsics, pairs=pairs)
    assert result.joined[index[3]] and result.joined.sum() == 1, result.message
    far = ~np.isin(step, [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(result.poses[far], scene.c2w[far])
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.per_frame[scene.names[index[3]]][0] < 1.0


def test_posed_groups_that_share_no_checked_pair_all_anchor(orbit):
    """Pairs only around two images without a pose on opposite sides of the orbit: the posed images
    around one share no pair with those around the other, so neither group can contradict the other;
    both anchor (ACE0's poses place them) and both images join."""
    scene, folder = orbit
    step = scene.trajectory_index
    index = {int(s): i for i, s in enumerate(step)}
    unposed = np.isin(step, [3, 9])
    around = [(1, 2), (2, 3), (3, 4), (4, 5), (2, 4)]
    pairs = sorted({tuple(sorted((index[a + k], index[b + k]))) for k in (0, 6) for a, b in around})
    start = np.where(unposed[:, None, None], np.eye(4), scene.c2w)
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, start, ~unposed, scene.intrinsics, pairs=pairs)
    assert result.joined[unposed].all() and not result.reposed.any(), result.message
    assert "not confirmed" not in result.message, result.message
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert max(metrics.per_frame[name][0] for name in np.array(scene.names)[unposed]) < 1.0, metrics.summary()


def test_a_group_posed_from_the_wrong_side_is_caught_once_the_images_between_join(orbit):
    """Three neighbouring views posed as a group turned 150 deg (consistent with each other), and no pair
    of posed images across it and the rest: only the image without a pose between them, which both
    see, can tell. Once COLMAP's loop has posed it, its pairs contradict the smaller group, which the
    loop then poses again from the rest through that image."""
    from scipy.spatial.transform import Rotation

    from ace0_core.common.geometry import Similarity

    scene, folder = orbit
    step = scene.trajectory_index
    index = {int(s): i for i, s in enumerate(step)}
    wrong = np.isin(step, [6, 7, 8])
    unposed = np.isin(step, [5])
    centre = camera_centers(scene.c2w[wrong]).mean(0)
    turn = Similarity(1.0, Rotation.from_euler("y", 150, degrees=True).as_matrix(), np.zeros(3))
    moved = turn.apply_to_poses(scene.c2w[wrong])
    moved[:, :3, 3] += centre - turn.apply_to_points(centre)
    start = scene.c2w.copy()
    start[wrong] = moved
    chain = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2), (1, 3), (2, 4), (4, 5), (5, 6), (6, 7), (7, 8), (6, 8)]
    pairs = sorted({tuple(sorted((index[a], index[b]))) for a, b in chain})
    paths = [folder / "images" / name for name in scene.names]
    result = extend_reconstruction(paths, start, ~unposed, scene.intrinsics, pairs=pairs)
    metrics = evaluate_poses(dict(zip(scene.names, result.poses)), dict(zip(scene.names, scene.c2w)))
    assert result.reposed[wrong].all() and not result.reposed[~wrong].any(), result.message
    assert result.joined[unposed].all()
    worst = max(metrics.per_frame[name][0] for name in np.array(scene.names)[wrong | unposed])
    assert worst < 1.0, metrics.summary()


def test_colmaps_stages_run_on_torchs_cpu_threads_and_repeat_on_one(orbit, monkeypatch):
    """COLMAP's SIFT, matching and loop take torch's thread count (`cpu_threads`), not COLMAP's
    default of every core, which oversubscribes a process pinned to fewer; on one thread the
    extension gives the same poses twice."""
    scene, folder = orbit
    monkeypatch.setattr("torch.get_num_threads", lambda: 1)
    seen = {}

    def spy(name, keyword):
        real = getattr(pycolmap, name)

        def call(*args, **kwargs):
            seen[name] = kwargs[keyword].num_threads
            return real(*args, **kwargs)

        monkeypatch.setattr(pycolmap, name, call)

    spy("extract_features", "extraction_options")
    spy("match_exhaustive", "matching_options")
    spy("match_image_pairs", "matching_options")
    posed = _neighbours_on_the_path(scene, 3)
    start = np.where(posed[:, None, None], scene.c2w, np.eye(4))
    paths = [folder / "images" / name for name in scene.names]
    first = extend_reconstruction(paths, start, posed, scene.intrinsics, refine_focal=True)
    again = extend_reconstruction(paths, start, posed, scene.intrinsics, refine_focal=True)
    assert first.registered.all(), first.message
    np.testing.assert_array_equal(first.poses, again.poses)
    assert seen["extract_features"] == 1 and 1 == seen.get("match_exhaustive", seen.get("match_image_pairs"))
    assert colmap_extend._options(colmap_extend.ExtendConfig(), True, True, True).num_threads == 1
