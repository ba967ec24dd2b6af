import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lvs  # noqa: F401  (registers lvs/ServoNav-v0)
from lvs.controllers import Oracle
from lvs.correspondence import min_overlap, overlap
from lvs.episodes import Episode
from lvs.rollout import run_episode


def test_check_env_passes_on_default_make():
    env = gym.make("lvs/ServoNav-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.action_space == gym.spaces.Discrete(7)
    env.close()


def test_reset_samples_valid_episode_and_info():
    env = gym.make("lvs/ServoNav-v0", resolution=64).unwrapped
    obs, info = env.reset(seed=0)
    assert set(obs) >= {"rgb", "goal_rgb", "depth", "correspondence"}
    assert obs["rgb"].shape == (64, 64, 3) and obs["correspondence"].shape == (64, 64, 3)
    assert overlap(obs["correspondence"]) >= min_overlap(64, 64)
    for k in ("pose", "goal", "d_polar", "success", "collision"):
        assert k in info
    ep = env.episode
    assert 0.5 <= np.hypot(ep.goal_pose[0] - ep.start_pose[0], ep.goal_pose[1] - ep.start_pose[1]) <= 4.0
    # same seed, same episode
    env.reset(seed=0)
    assert env.episode.start_pose == ep.start_pose
    env.close()


def test_explicit_episode_and_collision_stops_robot():
    env = gym.make("lvs/ServoNav-v0", resolution=64).unwrapped
    scene = env.world_for("textured_0000").scene
    wall = next(b for b in scene.boxes if b.kind == "wall" and b.half[0] < b.half[1])  # wall at x = const
    # stand 0.25 m from the wall, facing it, and drive straight
    x = wall.center[0] - 0.05 - 0.25
    if not scene.inside(x, wall.center[1]):
        x = wall.center[0] + 0.05 + 0.25
        heading = np.pi
    else:
        heading = 0.0
    start = (x, wall.center[1] + 0.3 * (1 if scene.inside(x, wall.center[1] + 0.3) else -1), heading)
    goal = (start[0], start[1], heading)
    obs, info = env.reset(options={"episode": Episode("textured_0000", start, (start[0] - 1.0 * np.cos(heading), start[1], heading))})
    term = False
    steps = 0
    while not term and steps < 10:
        pose_before = env.pose
        obs, r, term, trunc, info = env.step(3)
        steps += 1
    assert info["collision"] and term and not info["success"] and r == 0.0
    assert env.pose == pose_before  # the robot stopped where it was
    assert steps <= 2
    del goal
    env.close()
    # with a collision penalty the same collision is rewarded -P, and nothing else changes
    env = gym.make("lvs/ServoNav-v0", resolution=64, collision_penalty=0.5).unwrapped
    env.reset(options={"episode": Episode("textured_0000", start, (start[0] - 1.0 * np.cos(heading), start[1], heading))})
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(3)
    assert info["collision"] and term and r == -0.5
    env.close()


def test_oracle_rollout_reaches_goal_and_truncation():
    env = gym.make("lvs/ServoNav-v0", resolution=64).unwrapped
    rng = np.random.default_rng(0)
    oracle = Oracle()
    wins = 0
    for _ in range(5):
        ep = env.sample_episode(rng)
        rec = run_episode(env, oracle, ep)
        wins += rec.success
        if rec.success:
            assert rec.final_position_error_m <= 0.2
            assert sum(rec.rewards) > 0
    assert wins >= 4
    # driving straight, away from a goal behind the robot, in open space: the step limit ends the
    # episode as a truncation - no collision, no success, not terminated
    env2 = gym.make("lvs/ServoNav-v0", resolution=64, max_steps=5).unwrapped
    x, y, th = ep.start_pose  # sampled starts have 1 m open ahead
    behind = (x - 2.0 * np.cos(th), y - 2.0 * np.sin(th), th)
    env2.reset(options={"episode": Episode(ep.scene, ep.start_pose, behind)})
    out = [env2.step(3) for _ in range(5)]
    assert [o[2:4] for o in out] == [(False, False)] * 4 + [(False, True)]
    info = out[-1][4]
    assert info["steps"] == 5 and not info["collision"] and not info["success"]
    env.close()
    env2.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="resolution"):
        gym.make("lvs/ServoNav-v0", resolution=100)
    with pytest.raises(ValueError, match="reward"):
        gym.make("lvs/ServoNav-v0", reward="nope")
