"""The odometry-aided goal filter of PBVS ``@odo``: from fits of which half are wrong it recovers the
goal's bearing, heading and position (the last fit alone does not), and ``pbvs@odo`` drives the
real env to the goal on the GT map, moving its odometry exactly as the env moves the robot."""

import math

import numpy as np
import pytest

from eval.goalfilter import GoalFilter
from lvs.geometry import move_pose, wrap


def _relative(pose, goal):
    """The true ``(alpha, psi)`` of ``goal`` seen from ``pose``."""
    x, y, th = pose
    return wrap(math.atan2(goal[1] - y, goal[0] - x) - th), wrap(goal[2] - th)


def test_filter_recovers_the_goal_from_fits_half_of_them_outliers():
    rng = np.random.default_rng(0)
    goal = (2.0, 1.2, 0.6)
    f = GoalFilter()
    pose = (0.0, 0.0, 0.0)
    errors_last = []
    for step in range(14):
        alpha, psi = _relative(pose, goal)
        if rng.random() < 0.5:  # an outlier fit: any angles
            meas = rng.uniform(-math.pi, math.pi, 2)
        else:
            meas = (alpha + rng.normal(0, math.radians(3)), psi + rng.normal(0, math.radians(3)))
        f.update(*meas)
        est = f.estimate()
        errors_last.append(abs(wrap(meas[0] - alpha)))
        assert est is not None
        turn = 0.0 if step < 10 else float(np.clip(est[0], -0.4, 0.4))  # past the goal's side first: it triangulates
        pose = move_pose(pose, 0.1, turn)
        f.move(0.1, turn)
    a_hat, p_hat = f.estimate()
    alpha, psi = _relative(pose, goal)
    assert abs(wrap(a_hat - alpha)) < math.radians(4) and abs(wrap(p_hat - psi)) < math.radians(4)
    gx, gy = f.position()
    assert math.hypot(gx - goal[0], gy - goal[1]) < 0.6  # triangulated: no single fit has the distance
    assert max(errors_last) > math.radians(30)  # the last fit alone was badly wrong at times


def test_filter_before_any_fit_and_bad_settings():
    f = GoalFilter()
    assert f.estimate() is None
    f.update(0.3, -0.2)
    a, p = f.estimate()
    assert a == pytest.approx(0.3, abs=0.02) and p == pytest.approx(-0.2, abs=0.02)
    f.reset()
    assert f.estimate() is None and f.pose == (0.0, 0.0, 0.0)
    for bad in ({"sigma_deg": 0}, {"outlier": 1.0}, {"bins": 4}):
        with pytest.raises(ValueError):
            GoalFilter(**bad)


def test_pbvs_odo_reaches_the_goal_and_tracks_the_env_pose():
    from eval.methods import make_pbvs
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose
    from lvs.rollout import run_episode

    env = ServoNavEnv(scenes="train", resolution=128)
    scene = env.world_for("textured_0000").scene
    start = scene.sample_open_pose(np.random.default_rng(4), 0.6, 2.0)
    goal = start
    for a in [3, 4, 4, 3, 3, 2, 3, 3, 3, 3, 4]:  # a curve to the left, about 1.1 m
        goal = step_pose(goal, a)
    ctrl = make_pbvs("pbvs@odo")
    assert ctrl.filter is not None and make_pbvs("pbvs@odo3").filter.kappa == pytest.approx(1 / math.radians(3) ** 2)
    rec = run_episode(env, ctrl, Episode("textured_0000", start, goal))
    # the odometry frame is the start pose: the filter's pose is the env's, expressed in it
    x, y, th = env.pose
    dx, dy = x - start[0], y - start[1]
    c, s = math.cos(start[2]), math.sin(start[2])
    fx, fy, fth = ctrl.filter.pose
    env.close()
    assert rec.success, rec
    assert fx == pytest.approx(c * dx + s * dy, abs=1e-6) and fy == pytest.approx(-s * dx + c * dy, abs=1e-6)
    assert abs(wrap(fth - (th - start[2]))) < 1e-6


def test_memory_steers_by_the_placed_goal_below_the_commit_distance():
    from eval.goalfilter import GoalMemory

    goal = (1.0, 0.5, 0.3)  # in the odometry frame (the start pose is the origin)
    mem = GoalMemory(0.6, k=2)
    assert mem.estimate() is None
    truth = []
    for a in (3, 4, 3, 3):  # readings from afar: exact, so each placement is the goal itself
        x, y, th = mem.pose
        alpha, rho = math.atan2(goal[1] - y, goal[0] - x) - th, math.hypot(goal[0] - x, goal[1] - y)
        mem.update(wrap(alpha), wrap(goal[2] - th), rho)
        assert not mem.committed and mem.estimate() == (wrap(alpha), wrap(goal[2] - th))
        truth.append(mem.estimate())
        mem.move(0.1, [0.0, 0.0, 0.2, 0.0][len(truth) - 1])
    mem.update(-2.0, 1.0, 0.3)  # near: a wrong reading, below the commit distance, is not followed
    x, y, th = mem.pose
    alpha, psi = mem.estimate()
    assert mem.committed and len(mem.points) == 4
    assert alpha == pytest.approx(wrap(math.atan2(goal[1] - y, goal[0] - x) - th), abs=1e-9) and psi == pytest.approx(wrap(goal[2] - th))
    mem.update(0.5, 0.0, 1.5)  # far again: the reading leads
    assert not mem.committed and mem.estimate() == (0.5, 0.0)
    mem.reset()
    mem.update(-2.0, 1.0, 0.3)  # near with no placement yet: the reading is all there is, and it is placed
    assert mem.estimate() == (-2.0, 1.0) and len(mem.points) == 1
    with pytest.raises(ValueError):
        GoalMemory(0.0)


def test_memory_steers_by_the_placed_goal_where_the_map_sees_little_of_the_goal():
    from eval.goalfilter import GoalMemory

    goal = (1.0, -0.4, 0.0)
    mem = GoalMemory(keep=0.1, k=1)
    x, y, th = mem.pose
    mem.update(math.atan2(goal[1], goal[0]), 0.0, math.hypot(goal[0], goal[1]), 0.6)  # a sure reading: placed
    assert not mem.committed and len(mem.points) == 1
    mem.move(0.1, 0.5)
    mem.update(1.2, 0.0, 0.2, 0.05)  # the goal view has left the image: the reading is not followed, nor placed
    x, y, th = mem.pose
    assert mem.committed and len(mem.points) == 1
    assert mem.estimate()[0] == pytest.approx(wrap(math.atan2(goal[1] - y, goal[0] - x) - th), abs=1e-9)
    mem.update(0.3, 0.0, 0.9, 0.05 + 0.1)  # seen again: followed
    assert not mem.committed and mem.estimate() == (0.3, 0.0)
    with pytest.raises(ValueError):
        GoalMemory()  # neither commit nor keep: nothing to doubt
    with pytest.raises(ValueError):
        GoalMemory(keep=1.5)


def test_memory_spends_a_placement_the_robot_has_reached():
    """``@reachR``: where the goal never shows, the robot drives to the first reading's placement;
    there the memory is cleared and the current reading is followed and placed (without ``reach``
    it keeps steering to the spent point, which makes the robot circle it)."""
    from eval.goalfilter import GoalMemory

    for reach in (None, 0.05):
        mem = GoalMemory(keep=0.2, k=3, reach=reach)
        mem.update(0.0, 0.0, 0.3, 0.05)  # the first reading: placed 0.3 m ahead whatever its share
        for _ in range(2):  # doubted readings: the robot dead-reckons toward the placement
            mem.move(0.1, 0.0)
            mem.update(1.0, 0.0, 2.0, 0.05)
            assert mem.committed and mem.estimate()[0] == pytest.approx(0.0, abs=1e-9)
        mem.move(0.1, 0.0)  # 0.3 m driven: the robot stands on the placement
        mem.update(1.0, 0.2, 2.0, 0.05)
        if reach is None:
            assert mem.committed and len(mem.points) == 1
        else:  # spent: the reading leads and is the only placement
            assert not mem.committed and mem.estimate() == (1.0, 0.2) and len(mem.points) == 1
            assert mem.points[0][:2] == pytest.approx((0.3 + 2.0 * math.cos(1.0), 2.0 * math.sin(1.0)))
            mem.move(0.1, 0.0)
            mem.update(-1.0, 0.0, 2.0, 0.05)  # doubted again: steered to the new placement, not the reading
            assert mem.committed and mem.estimate()[0] > 0.5
    with pytest.raises(ValueError):
        GoalMemory(keep=0.2, reach=0.0)


def test_memory_searches_a_reached_placement_before_spending_it():
    """``@reachR@searchN``: at a reached placement the robot first turns at its sharpest, toward the
    side the reading points to, for up to N doubted steps; only then is the placement spent and the
    reading followed. A trusted reading during the search ends it at once."""
    from eval.goalfilter import GoalMemory
    from lvs.geometry import unicycle_command

    def at_placement(search):
        mem = GoalMemory(keep=0.2, k=3, reach=0.05, search=search)
        mem.update(0.0, 0.0, 0.2, 0.05)  # placed 0.2 m ahead
        for _ in range(2):
            mem.move(0.1, 0.0)
            mem.update(-1.0, 0.0, 2.0, 0.05)
        return mem  # the robot stands on the placement; the reading points right

    mem = at_placement(3)
    assert mem.committed and mem.turned == 1
    for _ in range(3):
        a, p = mem.estimate()
        assert unicycle_command((0.0, 0.0, 0.0), (math.cos(a), math.sin(a), p))[1] == pytest.approx(-math.pi / 4)  # sharpest right
        mem.move(0.1, -math.pi / 4)
        mem.update(-1.0, 0.3, 2.0, 0.05)
    # the third update was the last search step; the fourth spends the placement and follows the reading
    assert not mem.committed and mem.turned == 0 and mem.estimate() == (-1.0, 0.3) and len(mem.points) == 1
    mem = at_placement(8)
    mem.move(0.1, -math.pi / 4)
    mem.update(0.4, 0.1, 1.5, 0.6)  # the goal shows: followed and placed, the search is over
    assert not mem.committed and mem.turned == 0 and mem.estimate() == (0.4, 0.1) and len(mem.points) == 2
    with pytest.raises(ValueError):
        GoalMemory(keep=0.2, search=8)  # a search needs a reach
    with pytest.raises(ValueError):
        GoalMemory(keep=0.2, reach=0.2, search=0)


def test_pose_keep_doubts_exactly_the_steps_whose_map_sees_little_of_the_goal():
    """``models/pose-128@keep0.3`` on a real episode (the shipped regressor and estimator, real
    renders): the memory takes over on the steps, after the first, whose estimated map has a
    co-visible share below 0.3, and only on those; there it steers toward the placed goal."""
    from eval.methods import make_controller
    from lvs.env import ServoNavEnv
    from lvs.geometry import step_pose
    from lvs.rollout import run_episode
    from lvs.episodes import Episode

    env = ServoNavEnv(scenes="train", resolution=128)
    start = env.world_for("nontextured_0000").scene.sample_open_pose(np.random.default_rng(1), 0.6, 2.0)
    goal = start
    for a in [6, 6, 3, 3, 3, 3, 3, 3, 3, 0, 0]:  # the goal view is first seen at a slant: the share dips below 0.3
        goal = step_pose(goal, a)
    ctrl = make_controller("models/pose-128@keep0.3", 128)
    seen = []

    def hook(obs, info, action, reward, term, trunc, ninfo, c):
        seen.append((float(c.last_input[2].mean()), c.filter.committed, c.filter.estimate(), c.last_pose))

    run_episode(env, ctrl, Episode("nontextured_0000", start, goal), on_step=hook)
    env.close()
    assert any(c for _, c, _, _ in seen) and not all(c for _, c, _, _ in seen), [(round(s, 2), c) for s, c, _, _ in seen]
    for i, (share, committed, est, reading) in enumerate(seen):
        assert committed == (i > 0 and share < 0.3), (i, share, committed)
        assert (est == reading) == (not committed)


def test_fuse_steers_to_the_weighted_mean_of_the_placements():
    """``@fuse``: trusted readings are placed and the robot steers to their mean weighted by the
    co-visible share over the read distance squared (floored at 0.2 m), not to the last reading; a
    near, sure reading outweighs a far one, and a doubted reading is not placed."""
    from eval.goalfilter import FUSE_RHO_FLOOR, GoalMemory

    mem = GoalMemory(keep=0.2, fuse=True)
    mem.update(0.0, 0.0, 1.0, 0.5)  # the goal 1 m ahead, weight 0.5
    assert mem.estimate() == pytest.approx((0.0, 0.0), abs=1e-9)
    mem.update(math.pi / 2, 0.0, 0.5, 0.5)  # then 0.5 m to the left, weight 2: the fused point is (0.2, 0.4)
    a, p = mem.estimate()
    assert a == pytest.approx(math.atan2(0.4, 0.2)) and len(mem.points) == 2
    assert p == pytest.approx(0.0, abs=1e-9)  # both placements say the goal faces the robot's heading
    plain = GoalMemory(keep=0.2)
    plain.update(0.0, 0.0, 1.0, 0.5)
    plain.update(math.pi / 2, 0.0, 0.5, 0.5)
    assert plain.estimate() == (math.pi / 2, 0.0)  # without @fuse a trusted reading leads
    mem.update(-1.0, 0.0, 3.0, 0.05)  # doubted (share below keep): steered by the memory, not placed
    assert mem.committed and len(mem.points) == 2 and mem.estimate()[0] == pytest.approx(a)
    mem.reset()
    mem.update(0.3, 0.1, 0.05, 0.4)
    assert mem.points[0][3] == pytest.approx(0.4 / FUSE_RHO_FLOOR ** 2)
