"""Bundle-adjustment polish of the final poses on keypoint tracks (ace0_core.sfm.polish)."""

import dataclasses

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from ace0_core.common.encoder import make_encoder
from ace0_core.common.evaluation import evaluate_poses
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import make_pose, project, rotation_angle_deg
from ace0_core.io.images import load_image_collection
from ace0_core.sfm.matching import SiftMatcher
from ace0_core.sfm.polish import PolishConfig, bundle_adjust, polish_poses
from ace0_core.sfm.triangulation import radial_distort, radial_undistort
from benchmark.synthetic import make_scene, write_scene_folder


@pytest.fixture(scope="module")
def orbit(synthetic_scene, encode):
    """12 views of a 120-degree orbit with their true poses, encoded at the rendered size."""
    scene, folder = synthetic_scene(12, 320, 240, trajectory="orbit", seed=5, arc_deg=120)
    return scene, encode(folder, short_side=240, focal=scene.intrinsics.fx)


def _distorted(scene, degrees: float, shift: float) -> np.ndarray:
    """The true poses bent smoothly along the path, as ACE0's errors are: rotations up to
    `degrees`, centres moved by up to `shift` of the scene size."""
    c2w = scene.c2w.copy()
    t = scene.trajectory_index / max(1, scene.trajectory_index.max())
    size = np.ptp(c2w[:, :3, 3], axis=0).max()
    for i, s in enumerate(t):
        bend = Rotation.from_rotvec(np.radians(degrees) * np.array([np.sin(3 * s), np.cos(2 * s), s])).as_matrix()
        c2w[i] = make_pose(bend @ c2w[i, :3, :3], c2w[i, :3, 3] + shift * size * np.array([s**2, -s, np.sin(4 * s)]))
    return c2w


def _metrics(c2w, scene):
    return evaluate_poses(
        {n: c2w[i] for i, n in enumerate(scene.names)}, {n: scene.c2w[i] for i, n in enumerate(scene.names)}
    )


def _true_tracks(scene, camera, seed: int = 0):
    """Observations (track (M,), image (M,), pixel (M, 2)) of 100 surface points per view, seen by
    every view they project into, with 0.3 px of noise."""
    rng = np.random.default_rng(seed)
    track, image, uv = [], [], []
    points = np.concatenate(
        [scene.point_at(i, rng.integers(0, 320, 100), rng.integers(0, 240, 100)) for i in range(len(scene))]
    )
    for j in range(len(scene)):
        pixels, depth = project(points, scene.c2w[j], camera)
        seen = np.flatnonzero((depth > 0) & (pixels >= 0).all(1) & (pixels < [320, 240]).all(1))
        track += list(seen)
        image += [j] * len(seen)
        uv.append(pixels[seen] + rng.normal(0, 0.3, (len(seen), 2)))
    _, track = np.unique(np.array(track), return_inverse=True)
    return track, np.array(image), np.concatenate(uv)


def test_an_image_on_few_tracks_is_polished_but_not_confirmed(orbit):
    """The tracks confirm a pose (`confirmed`, which the loop marks reliable) only where the adjustment
    kept as many of its observations as a joiner needs; between `min_observations` and that it is
    adjusted, not confirmed."""
    scene, _ = orbit
    track, image, uv = _true_tracks(scene, scene.intrinsics)
    config = PolishConfig(solver="colmap")
    sparse = 4
    mine = np.flatnonzero(image == sparse)
    assert len(mine) > 2 * config.min_resection_inliers
    keep = np.ones(len(track), bool)
    keep[mine[40:]] = False  # 40 observations left: above min_observations (30), below 50
    intrinsics = np.tile(scene.intrinsics.vector, (len(scene), 1))
    start = _distorted(scene, degrees=1.0, shift=0.01)
    result = bundle_adjust(start, intrinsics, track[keep], image[keep], uv[keep], 1.0, config=config)
    print(result.message)
    assert result.polished.all()
    assert not result.confirmed[sparse] and result.confirmed[np.arange(len(scene)) != sparse].all()


SOLVERS = pytest.mark.parametrize("solver", ["own", "colmap"])


@SOLVERS
def test_polish_undoes_a_smooth_distortion_of_the_poses_and_the_focal(orbit, solver):
    scene, images = orbit
    start = _distorted(scene, degrees=3.0, shift=0.04)
    before = _metrics(start, scene)
    config = PolishConfig(solver=solver)
    result = polish_poses(images, SiftMatcher(), start, np.arange(len(scene)), focal_scale=1.04, config=config)
    after = _metrics(result.poses, scene)
    print(result.message, "|", before.summary(), "->", after.summary())
    assert result.polished.all()
    assert before.median_rotation_deg > 1.5 and before.median_centre_error > 0.06
    # SIFT tracks, as the engine's polish uses: XFeat's keypoints sit on whole pixels.
    assert after.median_rotation_deg < before.median_rotation_deg / 3
    assert after.median_centre_error < before.median_centre_error / 2
    assert result.error_after_px < result.error_before_px / 3
    assert result.focal_scale == pytest.approx(1.0, abs=0.02)


@SOLVERS
@pytest.mark.parametrize(
    "aspect, focal_start",
    [(1.0, 1.04), (1.003, 0.91)],
    ids=["square pixels", "fx != fy, focal 10% off"],
)
def test_bundle_adjustment_recovers_the_poses_from_true_tracks(orbit, solver, aspect, focal_start):
    """With fy = aspect * fx (images resized by slightly different factors per axis, as rounding
    does) both solvers refine one factor on fx and fy together and recover the poses and focal."""
    scene, _ = orbit
    camera = dataclasses.replace(scene.intrinsics, fy=scene.intrinsics.fx * aspect)
    track, image, uv = _true_tracks(scene, camera)
    intrinsics = np.tile(camera.vector, (len(scene), 1))
    start = _distorted(scene, degrees=3.0, shift=0.04)
    result = bundle_adjust(start, intrinsics, track, image, uv, focal_start, config=PolishConfig(solver=solver))
    after = _metrics(result.poses, scene)
    print(result.message, "|", after.summary())
    assert result.polished.all() and result.confirmed.all()
    assert result.error_after_px < 0.5
    assert after.median_rotation_deg < 0.4 and after.median_centre_error < 0.015
    assert result.focal_scale == pytest.approx(1.0, abs=0.01)


def test_bundle_adjustment_refines_a_radial_distortion_term_with_the_focal(orbit):
    """Tracks seen through a lens with radial distortion (SIMPLE_RADIAL, k = 0.08: about 4% at the
    image corners): COLMAP's adjuster recovers k, the focal and the poses; a pinhole camera cannot fit
    them as well."""
    scene, _ = orbit
    camera, k = scene.intrinsics, 0.08
    rng = np.random.default_rng(1)
    track, image, uv = [], [], []
    points = np.concatenate(
        [scene.point_at(i, rng.integers(0, 320, 100), rng.integers(0, 240, 100)) for i in range(len(scene))]
    )
    focal, principal = np.array([camera.fx, camera.fy]), np.array([camera.cx, camera.cy])
    for j in range(len(scene)):
        pixels, depth = project(points, scene.c2w[j], camera)
        seen = np.flatnonzero((depth > 0) & (pixels >= 0).all(1) & (pixels < [320, 240]).all(1))
        track += list(seen)
        image += [j] * len(seen)
        uv.append(radial_distort(pixels[seen], focal, principal, k) + rng.normal(0, 0.3, (len(seen), 2)))
    _, track = np.unique(np.array(track), return_inverse=True)
    image, uv = np.array(image), np.concatenate(uv)
    assert np.allclose(radial_undistort(radial_distort(uv, focal, principal, k), focal, principal, k), uv, atol=1e-6)
    intrinsics = np.tile(camera.vector, (len(scene), 1))
    start = _distorted(scene, degrees=3.0, shift=0.04)

    def adjust(refine_radial):
        return bundle_adjust(start, intrinsics, track, image, uv, 1.04, refine_radial=refine_radial)

    radial, pinhole = adjust(True), adjust(False)
    after, after_pinhole = _metrics(radial.poses, scene), _metrics(pinhole.poses, scene)
    print(radial.message, "|", after.summary(), "||", pinhole.message, "|", after_pinhole.summary())
    assert radial.polished.all()
    assert radial.radial == pytest.approx(k, abs=0.01) and pinhole.radial == 0.0
    assert radial.focal_scale == pytest.approx(1.0, abs=0.01)
    assert radial.error_after_px < 0.5 and after.median_rotation_deg < 0.4 and after.median_centre_error < 0.015
    # A pinhole camera bends its focal to the distortion, and the poses with it.
    assert abs(pinhole.focal_scale - 1.0) > 0.05
    assert after.median_rotation_deg < after_pinhole.median_rotation_deg
    assert after.median_centre_error < after_pinhole.median_centre_error / 2


@SOLVERS
def test_anchored_images_keep_their_poses_and_hold_the_frame(orbit, solver):
    scene, images = orbit
    start = _distorted(scene, degrees=2.0, shift=0.02)
    fixed = np.zeros(len(scene), bool)
    order = np.argsort(scene.trajectory_index)
    fixed[order[:4]] = True
    start[fixed] = scene.c2w[fixed]
    result = polish_poses(
        images,
        SiftMatcher(),
        start,
        np.arange(len(scene)),
        focal_scale=1.0,
        refine_focal=False,
        fixed=fixed,
        config=PolishConfig(solver=solver),
    )
    assert np.array_equal(result.poses[fixed], start[fixed])
    assert not result.polished[fixed].any() and result.polished[~fixed].all()
    assert result.focal_scale == 1.0
    # The anchors fix the frame: no alignment needed to compare the free poses with the truth.
    errors = [
        np.degrees(Rotation.from_matrix(result.poses[i, :3, :3].T @ scene.c2w[i, :3, :3]).magnitude())
        for i in np.flatnonzero(~fixed)
    ]
    assert np.median(errors) < 0.5


def test_polish_keeps_the_poses_when_there_is_nothing_to_match(tmp_path):
    scene = make_scene(4, 160, 120, trajectory="orbit", seed=1, arc_deg=20)
    for image in scene.images:
        image[:] = 128  # no texture, no keypoints
    folder = write_scene_folder(scene, tmp_path / "flat")
    images = EncodedImages(
        load_image_collection(folder / "images", short_side=120), make_encoder("xfeat", "cpu"), "cpu"
    )
    result = polish_poses(images, SiftMatcher(), scene.c2w, np.arange(4), focal_scale=1.0)
    assert "polish skipped" in result.message
    assert np.array_equal(result.poses, scene.c2w) and not result.polished.any()


@SOLVERS
def test_images_without_a_pose_join_by_pnp_on_the_tracks(orbit, solver):
    """Three consecutive views of the orbit's end, given no pose (identity), join one after the
    other through their neighbours and come out near their true poses; the rest stay polished."""
    scene, images = orbit
    order = np.argsort(scene.trajectory_index)
    missing = order[-3:]  # the far end: the last view sees no posed view but through the others
    start = _distorted(scene, degrees=2.0, shift=0.02)
    start[missing] = np.eye(4)
    posed = np.setdiff1d(np.arange(len(scene)), missing)
    config = PolishConfig(solver=solver)
    result = polish_poses(images, SiftMatcher(), start, posed, focal_scale=1.0, unposed=missing, config=config)
    print(result.message)
    assert result.resected[missing].all() and not result.resected[posed].any()
    assert result.polished[posed].all() and not result.polished[missing].any()
    after = _metrics(result.poses, scene)
    assert after.median_rotation_deg < 0.5 and after.median_centre_error < 0.02
    errors = after.per_frame
    assert max(errors[scene.names[i]][0] for i in missing) < 1.0
    # Without the option they keep the pose they came with.
    kept = polish_poses(images, SiftMatcher(), start, posed, focal_scale=1.0)
    assert not kept.resected.any() and np.array_equal(kept.poses[missing], start[missing])


def test_joiners_are_adjusted_alone_and_everything_once_after_the_last_pass(orbit, monkeypatch):
    """Each resection pass adjusts only the tracks its joiners see, the rest held; one adjustment of
    every observation follows the last pass; the poses match those of adjusting everything after
    every pass."""
    scene, images = orbit
    missing = np.argsort(scene.trajectory_index)[-3:]
    start = _distorted(scene, degrees=2.0, shift=0.02)
    start[missing] = np.eye(4)
    posed = np.setdiff1d(np.arange(len(scene)), missing)
    calls = []

    def counted(c2w, intrinsics, track, image, uv, **kwargs):
        fixed = kwargs.get("fixed")
        calls.append((len(track), set(np.unique(image)), 0 if fixed is None else int(np.sum(fixed))))
        return bundle_adjust(c2w, intrinsics, track, image, uv, **kwargs)

    monkeypatch.setattr("ace0_core.sfm.polish.bundle_adjust", counted)
    runs = {}
    for local in (True, False):
        calls.clear()
        config = PolishConfig(local_resection_adjustment=local)
        runs[local] = polish_poses(images, SiftMatcher(), start, posed, focal_scale=1.0, unposed=missing, config=config)
        runs[local, "calls"] = list(calls)
    local_calls, full_calls = runs[True, "calls"], runs[False, "calls"]
    assert runs[True].resected[missing].all(), runs[True].message
    assert len(local_calls) >= 3  # the first adjustment, at least one pass of joiners, the last adjustment
    first, *passes, last = local_calls
    assert first[2] == 0 and last[2] == 0  # nothing held: every posed image adjusted
    assert last[1] == set(range(len(scene)))  # ... on every image's observations, the joiners' too
    for observations, seen, held in passes:
        assert held >= len(posed) and observations < last[0]  # the adjusted images held, a part of the tracks
    assert all(held == 0 for _, _, held in full_calls)
    assert rotation_angle_deg(runs[True].poses[:, :3, :3], runs[False].poses[:, :3, :3]).max() < 0.2
    assert _metrics(runs[True].poses, scene).median_rotation_deg < 0.5


def test_a_focal_15_percent_off_is_refined_where_the_tracks_fix_it(orbit):
    """The orbit's views turn and move around 3D structure: the focal is well determined, so the check
    that runs when the focal moves more than 10% lets the refined one stand."""
    scene, images = orbit
    start = _distorted(scene, degrees=1.0, shift=0.01)
    result = polish_poses(images, SiftMatcher(), start, np.arange(len(scene)), focal_scale=1.15)
    print(result.message)
    assert result.focal_scale == pytest.approx(1.0, abs=0.01) and "focal kept" not in result.message
    assert _metrics(result.poses, scene).median_rotation_deg < 0.3


def test_a_focal_the_tracks_do_not_fix_stays_as_given(orbit, monkeypatch):
    """Where refining moves the focal x1.37 for a median error no lower than at the given focal (0.20 px
    against 0.19: lund's facade), the adjustment at the given focal stands; a move that buys a clearly
    lower error (0.20 against 0.30 px) stands."""
    from ace0_core.sfm import polish

    scene, images = orbit
    real = polish.bundle_adjust
    calls = []

    def adjust(*args, given_error, **kwargs):
        out = real(*args, **kwargs)
        calls.append(kwargs["refine_focal"])
        if kwargs["refine_focal"]:  # pretend the focal slid far
            return dataclasses.replace(out, focal_scale=kwargs["focal_scale"] * 1.37, error_after_px=0.20)
        return dataclasses.replace(out, error_after_px=given_error)

    for given_error, kept in [(0.19, True), (0.30, False)]:
        calls.clear()
        monkeypatch.setattr(polish, "bundle_adjust", lambda *a, **k: adjust(*a, given_error=given_error, **k))
        result = polish_poses(images, SiftMatcher(), scene.c2w, np.arange(len(scene)), focal_scale=1.0)
        assert calls == [True, False], calls  # refined, then checked at the given focal
        assert ("focal kept" in result.message) == kept, result.message
        assert result.focal_scale == pytest.approx(1.0 if kept else 1.37)


@SOLVERS
def test_a_posed_image_the_tracks_contradict_is_posed_anew_on_them(orbit, solver):
    """One view placed 20 deg and a third of the scene off: the filters drop its observations, so the
    adjustment cannot hold it; PnP on the tracks the others triangulate poses it anew."""
    scene, images = orbit
    start = _distorted(scene, degrees=1.0, shift=0.01)
    wrong = int(np.argsort(scene.trajectory_index)[6])
    size = np.ptp(scene.c2w[:, :3, 3], axis=0).max()
    turn = Rotation.from_euler("xy", [20, -15], degrees=True).as_matrix()
    start[wrong] = make_pose(turn @ start[wrong, :3, :3], start[wrong, :3, 3] + 0.3 * size * np.array([1.0, 0.5, 0.0]))
    assert _metrics(start, scene).per_frame[scene.names[wrong]][0] > 15
    config = PolishConfig(solver=solver)
    result = polish_poses(images, SiftMatcher(), start, np.arange(len(scene)), focal_scale=1.0, config=config)
    print(result.message)
    assert result.reposed[wrong] and result.reposed.sum() == 1 and result.polished.all()
    assert not result.resected.any() and "contradicted posed anew" in result.message
    after = _metrics(result.poses, scene)
    assert after.per_frame[scene.names[wrong]][0] < 1.0 and after.median_rotation_deg < 0.5


def test_an_image_of_another_scene_does_not_join(orbit, tmp_path):
    """An unrelated image (another synthetic scene) finds no track points and keeps no pose."""
    scene, images = orbit
    other = make_scene(2, 320, 240, trajectory="orbit", seed=99, arc_deg=10)
    folder = tmp_path / "mixed" / "images"
    folder.mkdir(parents=True)
    import shutil

    for path in images.source.paths:
        shutil.copy(path, folder / path.name)
    stranger = write_scene_folder(other, tmp_path / "other")
    shutil.copy(sorted((stranger / "images").iterdir())[0], folder / "zz_stranger.png")
    collection = load_image_collection(folder, short_side=240, focal=scene.intrinsics.fx)
    mixed = EncodedImages(collection, make_encoder("xfeat", "cpu"), "cpu")
    c2w = np.concatenate([scene.c2w, np.eye(4)[None]])
    result = polish_poses(mixed, SiftMatcher(), c2w, np.arange(len(scene)), focal_scale=1.0, unposed=[len(scene)])
    print(result.message)
    assert not result.resected.any() and result.polished[: len(scene)].all()
    assert np.array_equal(result.poses[-1], np.eye(4))


def test_colmaps_adjuster_runs_on_torchs_cpu_threads_and_repeats_on_one(orbit, monkeypatch):
    """The polish's Ceres solves take torch's thread count (`cpu_threads`), not Ceres' default of every
    core; on one thread the same adjustment gives the same poses twice."""
    scene, _ = orbit
    monkeypatch.setattr("torch.get_num_threads", lambda: 1)
    threads = []
    real = pycolmap.create_default_bundle_adjuster

    def adjuster(options, config, rec):
        threads.append(options.ceres.solver_options.num_threads)
        return real(options, config, rec)

    monkeypatch.setattr(pycolmap, "create_default_bundle_adjuster", adjuster)
    track, image, uv = _true_tracks(scene, scene.intrinsics)
    intrinsics = np.tile(scene.intrinsics.vector, (len(scene), 1))
    start = _distorted(scene, degrees=3.0, shift=0.04)
    config = PolishConfig(solver="colmap")
    first, again = (bundle_adjust(start, intrinsics, track, image, uv, 1.05, config=config) for _ in range(2))
    assert threads and set(threads) == {1}
    np.testing.assert_array_equal(first.poses, again.poses)
    assert first.focal_scale == again.focal_scale
