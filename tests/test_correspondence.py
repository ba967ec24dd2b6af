import numpy as np
import pytest

from lvs.correspondence import (
    add_offset_noise,
    colorize,
    correspondence_map,
    drop_coverage,
    min_overlap,
    overlap,
    smooth,
    warp_goal_to_current,
)
from lvs.geometry import step_pose
from lvs.sim import World


def _pair(scene, rng):
    """A start pose with room ahead and a goal a few actions away."""
    start = scene.sample_open_pose(rng, 0.5, 1.5)
    goal = start
    for a in rng.integers(2, 5, size=int(rng.integers(3, 8))):
        goal = step_pose(goal, int(a))
    return start, goal


def _photometric_error(cur, goal_rgb, cmap):
    valid = cmap[..., 2] > 0.5
    warped = warp_goal_to_current(goal_rgb, cmap).astype(np.float32)
    return np.abs(warped - cur.astype(np.float32))[valid].mean()


@pytest.mark.parametrize("size", [128, 256])
def test_warp_reproduces_current_view_better_than_1px_shift(textured_scene, size):
    world = World(textured_scene, size)
    K = world.intrinsics
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(4):
        start, goal = _pair(textured_scene, rng)
        rgb, depth = world.render(start)
        grgb, gdepth = world.render(goal)
        cmap = correspondence_map(depth, start, gdepth, goal, K)
        assert overlap(cmap) > 0.3 * size * size
        err = _photometric_error(rgb, grgb, cmap)
        for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            shifted = cmap.copy()
            shifted[..., 0] += du * shifted[..., 2]
            shifted[..., 1] += dv * shifted[..., 2]
            ratios.append(err / _photometric_error(rgb, grgb, shifted))
    world.close()
    # the true map must beat every 1-px shift clearly
    assert max(ratios) < 0.85, ratios
    print("ratios", np.round(ratios, 3))


def test_identical_pose_is_zero_offset_and_fully_valid(textured_scene):
    world = World(textured_scene, 128)
    pose = textured_scene.sample_free_pose(np.random.default_rng(3), 0.5)
    _, depth = world.render(pose)
    cmap = correspondence_map(depth, pose, depth, pose, world.intrinsics)
    world.close()
    assert np.all(cmap[..., :2] == 0.0)
    assert np.all(cmap[..., 2] == 1.0)
    assert overlap(cmap) == 128 * 128


def test_valid_count_equals_overlap_and_invalid_are_zero(textured_scene):
    world = World(textured_scene, 128)
    rng = np.random.default_rng(5)
    start, goal = _pair(textured_scene, rng)
    _, d0 = world.render(start)
    _, d1 = world.render(goal)
    cmap = correspondence_map(d0, start, d1, goal, world.intrinsics)
    world.close()
    valid = cmap[..., 2]
    assert set(np.unique(valid)) <= {0.0, 1.0}
    assert overlap(cmap) == int(valid.sum())
    assert np.all(cmap[valid == 0][:, :2] == 0)
    # targets of valid pixels land inside the goal image
    v, u = np.nonzero(valid)
    ug, vg = u + cmap[v, u, 0], v + cmap[v, u, 1]
    assert ug.min() >= -0.5 and ug.max() < 127.5 and vg.min() >= -0.5 and vg.max() < 127.5


def test_looking_away_gives_no_overlap(textured_scene):
    world = World(textured_scene, 64)
    pose = textured_scene.sample_free_pose(np.random.default_rng(7), 0.5)
    back = (pose[0], pose[1], pose[2] + np.pi)
    _, d0 = world.render(pose)
    _, d1 = world.render(back)
    world.close()
    cmap = correspondence_map(d0, pose, d1, back, world.intrinsics)
    assert overlap(cmap) == 0
    assert min_overlap(256, 256) == 256 and min_overlap(128, 128) == 64


def test_corruptions():
    rng = np.random.default_rng(0)
    cmap = np.zeros((64, 64, 3), np.float32)
    cmap[8:56, 8:56, 0] = 5.0
    cmap[8:56, 8:56, 1] = -3.0
    cmap[8:56, 8:56, 2] = 1.0
    noisy = add_offset_noise(cmap, 4.0, rng)
    d = (noisy - cmap)[cmap[..., 2] > 0][:, 0]
    assert 3.6 < d.std() < 4.4 and abs(d.mean()) < 0.3
    assert np.all(noisy[cmap[..., 2] == 0] == 0)
    kept = drop_coverage(cmap, 0.6, rng)
    frac = overlap(kept) / overlap(cmap)
    assert 0.55 < frac < 0.65
    assert np.all(kept[kept[..., 2] == 0] == 0)
    sm = smooth(kept, 5)
    inner = sm[12:52, 12:52]
    assert np.allclose(inner[..., 0], 5.0, atol=1e-4) and np.allclose(inner[..., 1], -3.0, atol=1e-4)
    assert np.all(inner[..., 2] == 1)  # dropout holes filled from neighbours
    sm_noisy = smooth(noisy, 5)
    assert (sm_noisy - cmap)[16:48, 16:48, 0].std() < 0.5 * d.std()
    assert colorize(cmap).shape == (64, 64, 3)


def test_forward_backward_keeps_the_matches_that_return():
    from lvs.correspondence import forward_backward

    h = w = 32
    fwd = np.zeros((h, w, 3), np.float32)
    fwd[..., 0], fwd[..., 2] = 5.0, 1.0
    bwd = np.zeros((h, w, 3), np.float32)
    bwd[..., 0], bwd[..., 2] = -5.0, 1.0
    bwd[:8, :, 0] = 3.0  # the top rows' matches do not come back
    bwd[8:12, :, 2] = 0.0  # and these targets are not valid in the goal -> current map
    out = forward_backward(fwd, bwd, 1.0)
    assert out.shape == (h, w, 3) and set(np.unique(out[..., 2])) <= {0.0, 1.0}
    kept = out[..., 2] > 0
    assert not kept[:12].any()  # returned 8 px off, or an invalid target
    assert kept[12:, : w - 5].all() and not kept[:, w - 5 :].any()  # targets inside the image only
    assert (out[..., 0][kept] == 5).all() and (out[..., :2][~kept] == 0).all()
