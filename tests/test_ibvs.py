"""IBVS: the sign conventions of the camera velocity, the virtual-pose step by hand, the authors'
feature grid, and the continuous execution through the one rollout loop."""

import math

import numpy as np
import pytest

from eval.ibvs import IBVS, camera_velocity, grid_pixels, virtual_target
from lvs.camera import project, renderer_intrinsics, world_to_camera
from lvs.controllers import Motion
from lvs.geometry import move_pose, nearest_action, unicycle_command


def _points(pose, n=12, seed=0):
    rng = np.random.default_rng(seed)
    d, lat, h = rng.uniform(2, 4, n), rng.uniform(-1, 1, n), rng.uniform(0.1, 1.0, n)
    x, y, th = pose
    return np.stack([x + d * math.cos(th) - lat * math.sin(th), y + d * math.sin(th) + lat * math.cos(th), h], 1)


@pytest.mark.parametrize("goal_move,expect", [
    ((0.0, 0.0, 0.01), (0.0, 0.0, 0.01)),  # the goal view is turned 0.01 rad left: turn left
    ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0)),  # 1 cm ahead: drive forward
    ((0.0, -0.01, 0.0), (0.01, 0.0, 0.0)),  # 1 cm to the right (world -y at heading 0): v_x > 0
])
def test_camera_velocity_points_toward_the_goal_view(goal_move, expect):
    """With exact features and depth, -L^+ e is the small motion that takes the current view to the
    goal view: (v_x right, v_z forward, -omega_y = CCW turn), here with gain 1."""
    K = renderer_intrinsics(256)
    pose = (0.0, 0.0, 0.0)
    goal = (goal_move[0], goal_move[1], goal_move[2])
    pts = _points(pose)
    cam = world_to_camera(pts, pose)
    cur, tgt = project(cam, K), project(world_to_camera(pts, goal), K)
    vx, vz, w_y = camera_velocity(cur, tgt, cam[:, 2], K, gain=1.0)
    np.testing.assert_allclose([vx, vz, -w_y], expect, atol=5e-4)  # first order: the error is O(motion^2)


def test_virtual_pose_step_by_hand():
    # camera velocity (v_x 0.1 right, v_z 0.2 forward, omega_y -0.3): target 0.2 ahead, 0.1 right, turned +0.3
    target = virtual_target(0.1, 0.2, -0.3)
    assert target == pytest.approx((0.2, -0.1, 0.3))
    # from the robot at the origin: rho = sqrt(0.05) = 0.2236, alpha = atan2(-0.1, 0.2) = -0.4636,
    # beta = 0.3 - alpha = 0.7636; omega = alpha - 0.3 beta = -0.6927; v = min(0.5 rho, 0.1) = 0.1
    v, w = unicycle_command((0.0, 0.0, 0.0), target)
    assert v == pytest.approx(0.1) and w == pytest.approx(-0.46365 - 0.3 * 0.76365, abs=1e-4)
    assert nearest_action(w) == 0  # -0.693 is nearest -pi/4 (hard right)
    # the same target from a robot at (1, 2) facing +y: in the world, 0.2 along +y and 0.1 toward +x
    x, y, th = 1.0, 2.0, math.pi / 2
    tw = (x + target[0] * math.cos(th) - target[1] * math.sin(th), y + target[0] * math.sin(th) + target[1] * math.cos(th), th + target[2])
    assert tw == pytest.approx((1.1, 2.2, math.pi / 2 + 0.3))
    assert unicycle_command((x, y, th), tw) == pytest.approx((v, w))
    # the continuous step: rotate, then move v
    assert move_pose((0.0, 0.0, 0.0), 0.1, w) == pytest.approx((0.1 * math.cos(w), 0.1 * math.sin(w), w))


def test_feature_grid_is_the_authors_scaled():
    g = grid_pixels(256)
    assert len(g) == 49 and sorted(set(g[:, 0])) == list(range(31, 224, 32))
    assert sorted(set(grid_pixels(128)[:, 1])) == [15, 31, 47, 63, 79, 95, 111]


def test_gt4_takes_the_four_largest_offsets_of_the_grid():
    n = 64
    cmap = np.zeros((n, n, 3), np.float32)
    u, v = grid_pixels(n).T
    cmap[v, u, 2] = 1
    cmap[v, u, 0] = np.arange(len(u))  # offsets grow along the grid
    ibvs = IBVS("gt4", "gtdepth", grid=7, margin_px=31)  # the authors' grid
    cur, goal = ibvs.matches({"correspondence": cmap})
    assert len(cur) == 4 and sorted((goal - cur)[:, 0]) == [45, 46, 47, 48]


def test_ibvs_continuous_execution_drives_the_env(textured_scene):
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose
    from lvs.rollout import run_episode

    env = ServoNavEnv(scenes="train", resolution=128)
    rng = np.random.default_rng(4)
    scene = env.world_for("nontextured_0000").scene
    start = scene.sample_open_pose(rng, 0.6, 2.0)
    goal = start
    for a in [3] * 8 + [4]:
        goal = step_pose(goal, a)
    seen = []
    ctrl = IBVS("gt4", "gtdepth", continuous=True)
    rec = run_episode(env, ctrl, Episode("nontextured_0000", start, goal), on_step=lambda *a: seen.append(a[2]))
    env.close()
    assert seen and all(isinstance(a, Motion) and 0 < a.forward <= 0.1 for a in seen)
    assert rec.success, rec


def test_ibvs_options_parse_and_bad_ones_are_user_errors():
    from eval.methods import make_ibvs
    from lvs.errors import UserError

    c = make_ibvs("ibvs-gt4-gtdepth@continuous@gain0.5@stop9@margin15@grid13")
    assert (c.continuous, c.gain, c.stop_mse, c.margin_px, c.grid) == (True, 0.5, 9.0, 15.0, 13)
    assert c.name == "ibvs-gt4-gtdepth@continuous@gain0.5@stop9@margin15@grid13"
    assert make_ibvs("ibvs").name == "ibvs" and make_ibvs("ibvs").features == "gt4"
    assert make_ibvs("ibvs-gt4-noisydepth").median_depth and not make_ibvs("ibvs-gt4-noisydepth@pointdepth").median_depth
    assert not make_ibvs("ibvs").median_depth and make_ibvs("ibvs@mediandepth").median_depth
    for bad in ("ibvs@blur2", "ibvs@gainx", "ibvs-gt5-gtdepth", "ibvs@grid1", "ibvs@gain-1", "ibvs@turn90", "ibvs@margin200"):
        with pytest.raises(UserError):
            make_ibvs(bad)
