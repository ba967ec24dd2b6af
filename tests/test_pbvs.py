"""Depth-free PBVS: the planar essential matrix recovers the goal's yaw and bearing from exact and
from outlier-ridden matches, and drives the real env to the goal on the GT map; bad method strings
are user errors."""

import math

import numpy as np
import pytest

from eval.pbvs import PBVS, planar_essential, planar_pnp
from lvs.camera import project, renderer_intrinsics, world_to_camera
from lvs.geometry import polar_errors, wrap


def _scene_points(pose, n=200, seed=0):
    rng = np.random.default_rng(seed)
    d, lat, h = rng.uniform(1.5, 5, n), rng.uniform(-3, 3, n), rng.uniform(0.0, 1.5, n)
    x, y, th = pose
    return np.stack([x + d * math.cos(th) - lat * math.sin(th), y + d * math.sin(th) + lat * math.cos(th), h], 1)


def _matches(pose, goal, K, n=200, seed=0):
    pts = _scene_points(pose, n, seed)
    a, b = world_to_camera(pts, pose), world_to_camera(pts, goal)
    keep = (a[:, 2] > 0.2) & (b[:, 2] > 0.2)
    return project(a[keep], K), project(b[keep], K)


@pytest.mark.parametrize("goal", [(1.0, 0.3, 0.4), (0.8, -0.6, -0.7), (2.5, 0.2, 0.0), (0.6, 0.0, 0.3), (1.2, 0.9, 0.9)])
def test_planar_essential_recovers_yaw_and_bearing(goal):
    K = renderer_intrinsics(128)
    pose = (0.0, 0.0, 0.0)
    cur, tgt = _matches(pose, goal, K)
    _, alpha, _ = polar_errors(pose, goal)
    psi, bearing, inliers = planar_essential(cur, tgt, K)
    assert psi == pytest.approx(wrap(goal[2] - pose[2]), abs=1e-3)
    assert bearing == pytest.approx(alpha, abs=1e-3)
    assert inliers == len(cur)
    # a third of the matches replaced by random ones: RANSAC keeps the model
    rng = np.random.default_rng(1)
    bad = rng.random(len(cur)) < 1 / 3
    noisy = tgt.copy()
    noisy[bad] = rng.uniform(0, 128, (bad.sum(), 2))
    noisy[~bad] += rng.normal(0, 0.3, ((~bad).sum(), 2))
    psi, bearing, inliers = planar_essential(cur, noisy, K)
    assert abs(wrap(psi - (goal[2] - pose[2]))) < math.radians(2) and abs(wrap(bearing - alpha)) < math.radians(4)
    assert inliers < len(cur) - bad.sum() // 2  # most random matches are rejected (some fall near their epipolar line)


@pytest.mark.parametrize("goal", [(1.0, 0.3, 0.4), (0.8, -0.6, -0.7), (2.5, 0.2, 0.0), (0.6, 0.0, 0.3)])
def test_planar_pnp_recovers_yaw_and_bearing_from_depth(goal):
    K = renderer_intrinsics(128)
    pose = (0.0, 0.0, 0.0)
    pts = _scene_points(pose)
    a, b = world_to_camera(pts, pose), world_to_camera(pts, goal)
    keep = (a[:, 2] > 0.2) & (b[:, 2] > 0.2)
    cur, tgt, Z = project(a[keep], K), project(b[keep], K), a[keep, 2]
    _, alpha, _ = polar_errors(pose, goal)
    psi, bearing, inliers = planar_pnp(cur, tgt, Z, K)
    assert psi == pytest.approx(wrap(goal[2]), abs=1e-3) and bearing == pytest.approx(alpha, abs=1e-3)
    assert inliers == len(cur)
    rng = np.random.default_rng(1)  # a third of the matches random: RANSAC keeps the model and rejects them
    bad = rng.random(len(cur)) < 1 / 3
    noisy = tgt.copy()
    noisy[bad] = rng.uniform(0, 128, (bad.sum(), 2))
    psi, bearing, inliers = planar_pnp(cur, noisy, Z, K)
    assert abs(wrap(psi - goal[2])) < math.radians(1) and abs(wrap(bearing - alpha)) < math.radians(2)
    assert inliers <= len(cur) - bad.sum() + 3
    assert planar_pnp(cur[:5], tgt[:5], Z[:5], K) is None


def test_planar_essential_is_deterministic_and_refuses_too_few_matches():
    K = renderer_intrinsics(128)
    cur, tgt = _matches((0.0, 0.0, 0.0), (1.0, 0.2, 0.3), K)
    tgt = tgt + np.random.default_rng(0).normal(0, 1.0, tgt.shape)
    assert planar_essential(cur, tgt, K, seed=3) == planar_essential(cur, tgt, K, seed=3)
    assert planar_essential(cur[:5], tgt[:5], K) is None


@pytest.mark.parametrize("depth", [None, "gtdepth"])
def test_pbvs_on_the_gt_map_reaches_the_goal_in_the_env(depth):
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose
    from lvs.rollout import run_episode

    env = ServoNavEnv(scenes="train", resolution=128)
    rng = np.random.default_rng(4)
    scene = env.world_for("textured_0000").scene
    start = scene.sample_open_pose(rng, 0.6, 2.0)
    goal = start
    for a in [3, 4, 4, 3, 3, 2, 3, 3, 3, 3, 4]:  # a curve to the left, about 1.1 m
        goal = step_pose(goal, a)
    ctrl = PBVS("gtdense", pnp_depth=depth)  # the depth-free essential fit, or the PnP on GT depth (@gtdepth)
    rec = run_episode(env, ctrl, Episode("textured_0000", start, goal))
    env.close()
    assert ctrl.last_fit is not None and rec.success, rec


def test_pbvs_method_strings_and_bad_ones():
    from eval.methods import make_controller, make_pbvs
    from lvs.errors import UserError

    c = make_pbvs("pbvs@thr2@kbeta0@turn12@stride4@iters1024")
    assert (c.features, c.threshold_px, c.k_beta, c.dense_stride, c.iterations) == ("gtdense", 2.0, 0.0, 4, 1024)
    assert c.max_turn == pytest.approx(math.radians(12)) and c.name == "pbvs@thr2@kbeta0@turn12@stride4@iters1024"
    assert make_controller("pbvs-sift", 128).features == "sift"
    assert make_pbvs("pbvs@gtdepth").pnp_depth == "gtdepth" and make_pbvs("pbvs").pnp_depth is None
    for bad in ("pbvs-gt4", "pbvs@thr0", "pbvs@turn90", "pbvs@blur", "pbvs-corr:", "pbvs-nodepth", "pbvs@valid0.7",
                "pbvs-corr:models/corr-128@valid1.5", "pbvs@iters0", "pbvs@odo0"):
        with pytest.raises(UserError):
            make_pbvs(bad)
    with pytest.raises(UserError, match="not a run directory"):
        make_pbvs("pbvs-corr:no/such/run")


def test_pbvs_benchmark_times_real_gt_map_matches():
    from eval.pbvs import MIN_MATCHES, bench_pbvs

    b = bench_pbvs(reps=2)
    assert b["fit_ms_median"] > 0 and b["command_ms_median"] > 0 and b["matches_median"] >= MIN_MATCHES and b["pairs"] == 2


def test_pbvs_valid_option_thresholds_the_estimators_matches():
    """``@validP`` reaches the estimator: on a real rendered pair, a higher co-visibility threshold
    keeps a subset of the matches."""
    from eval.methods import make_pbvs
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose

    env = ServoNavEnv(scenes="train", resolution=128)
    scene = env.world_for("textured_0000").scene
    start = scene.sample_open_pose(np.random.default_rng(4), 0.6, 2.0)
    goal = step_pose(step_pose(start, 3), 3)
    obs, _ = env.reset(options={"episode": Episode("textured_0000", start, goal)})
    env.close()
    counts = []
    for opt in ("", "@valid0.9"):
        c = make_pbvs("pbvs-corr:models/corr-128" + opt)
        c.reset(env.episode)
        counts.append(len(c.matches(obs)[0]))
        assert c._estimator.threshold == (0.9 if opt else 0.5)
    assert 0 < counts[1] < counts[0], counts


def test_pbvs_mirror_option_averages_the_estimate_with_the_mirrored_pairs():
    """``@mirror``: the estimator's map of a real rendered pair, averaged with that of the pair
    flipped left-right, is valid only where both are; a map consistent with its mirror is unchanged."""
    from eval.methods import make_pbvs
    from lvs.correspondence import mirror_average
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.errors import UserError
    from lvs.geometry import step_pose

    env = ServoNavEnv(scenes="train", resolution=128)
    scene = env.world_for("textured_0000").scene
    start = scene.sample_open_pose(np.random.default_rng(4), 0.6, 2.0)
    obs, _ = env.reset(options={"episode": Episode("textured_0000", start, step_pose(step_pose(start, 3), 3))})
    env.close()
    gt = obs["correspondence"]
    flipped = gt[:, ::-1].copy()
    flipped[..., 0] *= -1
    assert np.array_equal(mirror_average(gt, flipped), gt)  # the GT map is its mirror's mirror
    c = make_pbvs("pbvs-corr:models/corr-128@mirror")
    assert c.corr_mirror and not make_pbvs("pbvs-corr:models/corr-128").corr_mirror
    c.reset(env.episode)
    n_mirror = len(c.matches(obs)[0])
    est = c._estimator
    plain, mirrored = est.estimate(obs["rgb"], obs["goal_rgb"]), est.estimate(obs["rgb"], obs["goal_rgb"], mirror=True)
    assert set(est._goal_cache) == {"key", False, True}  # the goal and its mirror encoded once each
    assert np.all(plain[..., 2][mirrored[..., 2] > 0.5] > 0.5) and 0 < mirrored[..., 2].sum() < plain[..., 2].sum()
    assert not np.allclose(plain[..., :2], mirrored[..., :2])
    assert n_mirror == len(np.nonzero(mirrored[::2, ::2, 2] > 0.5)[0])
    with pytest.raises(UserError, match="needs pbvs-corr"):
        make_pbvs("pbvs@mirror")


def test_pbvs_on_the_estimate_explains_and_films_the_estimated_map(tmp_path):
    """A ``pbvs-corr:RUN`` video shows the map the estimator gave beside the GT map, not the GT map
    as if the controller had seen it."""
    from eval.methods import make_pbvs
    from eval.video import EpisodeRecorder
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose

    env = ServoNavEnv(scenes="train", resolution=128)
    scene = env.world_for("textured_0000").scene
    start = scene.sample_open_pose(np.random.default_rng(4), 0.6, 2.0)
    obs, info = env.reset(options={"episode": Episode("textured_0000", start, step_pose(step_pose(start, 3), 3))})
    env.close()
    c = make_pbvs("pbvs-corr:models/corr-128")
    c.reset(env.episode)
    a = c.act(obs, info)
    est = c.explain().correspondence
    assert est is not None and np.array_equal(est, c._estimator.estimate(obs["rgb"], obs["goal_rgb"]))
    assert not np.array_equal(est, obs["correspondence"])
    rec, plain = EpisodeRecorder(tmp_path / "a.mp4"), EpisodeRecorder(tmp_path / "b.mp4")
    rec.on_step(obs, info, a, 0.0, False, False, info, c)
    g = make_pbvs("pbvs")
    g.reset(env.episode)
    plain.on_step(obs, info, g.act(obs, info), 0.0, False, False, info, g)
    assert g.explain().correspondence is None
    assert rec.frames[0].shape[1] == plain.frames[0].shape[1] + 192  # one more map panel: the GT map beside
