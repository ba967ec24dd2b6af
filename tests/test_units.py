"""Unit tests with hand-computed answers: the metrics, the oracle's choice, one DQN update, the head
calibration, and d_polar's one definition for single poses and arrays."""

import math

import numpy as np
import pytest
import torch

from lvs.episodes import Episode
from lvs.geometry import d_polar, step_pose


# ---------------------------------------------------------------------------- metrics
def _record(success, steps, poses, oracle_steps, rng="short", scene="textured_0000", collision=False):
    from lvs.rollout import EpisodeRecord

    ep = Episode(scene, poses[0], poses[-1], oracle_steps=oracle_steps, range=rng)
    return EpisodeRecord(ep, poses=poses, success=success, collision=collision, steps=steps)


def test_wilson_interval_matches_the_published_value():
    from lvs.metrics import wilson

    lo, hi = wilson(8, 10)  # Wilson 1927 / Newcombe 1998 table: 8/10 -> 0.490 .. 0.943
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson(0, 10)[0] == pytest.approx(0.0, abs=1e-12) and wilson(10, 10)[1] == pytest.approx(1.0)
    assert wilson(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)  # 0/10 -> 0 .. 0.278
    assert all(math.isnan(x) for x in wilson(0, 0))


def test_spl_and_success_rates_by_hand():
    from lvs.metrics import spl, summarize

    straight = [(0.1 * i, 0.0, 0.0) for i in range(11)]  # 1.0 m
    detour = straight + [(1.0, 0.25, 0.0)]  # 1.25 m driven
    a = _record(True, 10, straight, 10)  # as short as the oracle: SPL 1
    b = _record(True, 11, detour, 10)  # 1.0 / 1.25 = 0.8
    c = _record(False, 50, straight, 20, rng="long", scene="corridor_0000", collision=True)  # failure: 0
    assert spl(a) == pytest.approx(1.0) and spl(b) == pytest.approx(0.8) and spl(c) == 0.0
    s = summarize([a, b, c])
    assert s["success_rate"] == pytest.approx(2 / 3) and s["spl"] == pytest.approx(0.6)
    assert s["success_rate_short"] == 1.0 and s["success_rate_long"] == 0.0
    assert s["collisions"] == 1 and s["success_rate_by_family"]["corridor"]["rate"] == 0.0
    assert s["success_rate_by_family"]["textured"]["n"] == 2


# ---------------------------------------------------------------------------- geometry
def test_d_polar_has_one_definition_for_poses_and_arrays():
    rng = np.random.default_rng(0)
    goal = (1.0, 2.0, 0.4)
    poses = np.stack([rng.uniform(-3, 3, 200), rng.uniform(-3, 3, 200), rng.uniform(-np.pi, np.pi, 200)], 1)
    poses[:5, :2] = np.array(goal[:2]) + rng.uniform(-0.03, 0.03, (5, 2))  # the small-rho rule
    d = d_polar(poses, goal)
    assert d.shape == (200,) and isinstance(d_polar(tuple(poses[0]), goal), float)
    np.testing.assert_allclose(d, [d_polar(tuple(p), goal) for p in poses], rtol=0, atol=1e-12)
    # by hand: 1 m straight behind the goal, aligned: rho only; facing away: + 0.2 * chord(pi) twice
    assert d_polar((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)) == pytest.approx(1.0)
    assert d_polar((0.0, 0.0, math.pi), (1.0, 0.0, 0.0)) == pytest.approx(1.0 + 0.2 * 2 + 0.2 * 0)


# ---------------------------------------------------------------------------- oracle
def _open_pose(scene, rng, ahead=2.5):
    return scene.sample_open_pose(rng, 0.9, ahead)


def test_oracle_goes_straight_to_a_goal_ahead_and_turns_toward_one_aside():
    from lvs.controllers import Oracle
    from lvs.scenes import load_scene

    scene = load_scene("nontextured_0000")  # no furniture
    start = _open_pose(scene, np.random.default_rng(3))
    oracle = Oracle()
    ahead = start
    for _ in range(10):
        ahead = step_pose(ahead, 3)
    oracle.reset(Episode(scene.scene_id, start, ahead))
    assert oracle.act({}, {"pose": start, "goal": ahead}) == 3  # 1 m straight ahead, same heading
    v = oracle.explain().values
    assert v.shape == (7,) and int(np.argmax(v)) == 3
    for turn, side in ((math.pi / 6, "left"), (-math.pi / 6, "right")):
        th = start[2] + turn  # goal 1.2 m away along a 30 degree bearing, facing along it
        goal = (start[0] + 1.2 * math.cos(th), start[1] + 1.2 * math.sin(th), th)
        a = oracle.act({}, {"pose": start, "goal": goal})
        assert (a > 3) if side == "left" else (a < 3), (side, a)


# ---------------------------------------------------------------------------- DQN
class _Cfg:
    device, gamma, grad_clip, freeze_encoder = "cpu", 0.5, 1.0, False

    def __init__(self, double, oracle_margin=0.0):
        self.double, self.oracle_margin = double, oracle_margin


def _qnet_with_bias(bias, dueling=False):
    """A real Q-network whose head ignores its input (zero weights): Q(s, .) = bias for every s."""
    from train.configs import ModelConfig
    from train.models import build_model
    from train.qnet import QNetwork

    q = QNetwork(build_model(ModelConfig(resolution=64)), dueling=dueling)
    with torch.no_grad():
        q.net.head.weight.zero_()
        q.net.head.bias.copy_(torch.tensor(bias, dtype=torch.float32))
    return q


def _batch(rng, n=4):
    maps = lambda: {"correspondence": rng.normal(0, 4, (n, 64, 64, 3)).astype(np.float16)}
    act = np.array([0, 2, 2, 5])
    rew = np.array([0.1, 0.0, 1.0, 0.3], np.float32)
    term = np.array([False, False, True, False])
    return maps(), act, rew, term, maps()


@pytest.mark.parametrize("double", [False, True])
def test_one_dqn_update_on_a_hand_made_batch(double):
    from train import dqn

    q = _qnet_with_bias([0.0, 0.2, 0.4, 0.0, 0.0, 3.0, 0.0])
    q_target = _qnet_with_bias([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cur, act, rew, term, nxt = batch = _batch(np.random.default_rng(0))
    opt = torch.optim.RMSprop(q.trainable(), lr=1e-3)
    loss, q_mean = dqn.td_update(q, q_target, opt, batch, _Cfg(double))
    # by hand: a' = argmax of the target (6, value 6) or, double, of the online net (5, target value 5)
    q_next = 5.0 if double else 6.0
    y = rew + 0.5 * (~term) * q_next  # [2.6 or 3.1, 2.5 or 3.0, 1.0, 2.8 or 3.3]
    q_sa = np.array([0.0, 0.4, 0.4, 3.0])
    err = q_sa - y
    huber = np.where(np.abs(err) < 1, 0.5 * err**2, np.abs(err) - 0.5)
    assert loss == pytest.approx(huber.mean(), rel=1e-5) and q_mean == pytest.approx(q_sa.mean(), rel=1e-5)
    # RMSprop's first step moves each bias by lr * g / sqrt(0.01 g^2) = 10 lr against its gradient
    g = np.zeros(7)
    np.add.at(g, act, np.clip(err, -1, 1) / len(act))
    moved = q.net.head.bias.detach().numpy() - np.array([0.0, 0.2, 0.4, 0.0, 0.0, 3.0, 0.0])
    np.testing.assert_allclose(moved, -1e-2 * np.sign(g), atol=1e-5)


def test_dqn_update_adds_the_oracle_margin_loss():
    from train import dqn

    q = _qnet_with_bias([0.0, 0.2, 0.4, 0.0, 0.0, 3.0, 0.0])
    q_target = _qnet_with_bias([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cur, act, rew, term, nxt = _batch(np.random.default_rng(0))
    plain, _ = dqn.td_update(q, q_target, torch.optim.SGD(q.trainable(), lr=0.0), (cur, act, rew, term, nxt), _Cfg(True))
    # the expert's actions: 5 leads by 2.6 >= 0.1 (no loss); 2 trails 5 by 2.6 (loss 2.6 + 0.1)
    cur["oracle_action"] = np.array([5, 5, 2, 2], np.int16)
    both, _ = dqn.td_update(q, q_target, torch.optim.SGD(q.trainable(), lr=0.0), (cur, act, rew, term, nxt), _Cfg(True, 0.1))
    assert both - plain == pytest.approx((0 + 0 + 2.7 + 2.7) / 4, rel=1e-5)


def test_head_calibration_fits_the_returns_and_keeps_the_ranking():
    from train import dqn
    from train.configs import ModelConfig
    from train.inputs import online_shapes, to_tensors
    from train.replay import ReplayBuffer

    torch.manual_seed(0)
    q = _qnet_with_bias([0.0] * 7, dueling=True)
    with torch.no_grad():
        q.net.head.weight.normal_(0, 0.5)
        q.net.head.bias.normal_(0, 1.0)
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(64, online_shapes(ModelConfig(resolution=64)))
    frame = lambda: {"correspondence": rng.normal(0, 4, (64, 64, 3)).astype(np.float16)}
    for _ in range(4):  # four episodes of 8 steps, the last one terminal with reward 1
        buf.start(frame())
        for t in range(8):
            buf.add(int(rng.integers(7)), 1.0 if t == 7 else 0.1, t == 7, frame())
    probe = {"correspondence": np.stack([frame()["correspondence"] for _ in range(16)])}
    q.eval()
    with torch.no_grad():
        before = q.head_outputs(*to_tensors(probe, q.cfg)).numpy()
    c = dqn.calibrate_head(q, buf, 0.9, np.random.default_rng(2))
    q.eval()
    with torch.no_grad():
        after = q.head_outputs(*to_tensors(probe, q.cfg)).numpy()
        qv = q(*to_tensors(probe, q.cfg)).numpy()
    np.testing.assert_array_equal(after.argmax(1), before.argmax(1))  # the pretrained ranking is kept
    np.testing.assert_allclose(after, before - before.mean(1, keepdims=True), atol=1e-5)  # centred
    np.testing.assert_array_equal(qv.argmax(1), before.argmax(1))
    # the least-squares slope of the returns on the centred logits of the actions taken
    g = buf.episode_returns(0.9)
    idx = np.flatnonzero(buf.valid)
    with torch.no_grad():
        x = q.head_outputs(*to_tensors({k: a[idx] for k, a in buf.obs.items()}, q.cfg)).numpy()[np.arange(len(idx)), buf.action[idx]]
    slope = np.polyfit(x, g[idx], 1)[0]
    assert c["calibration_samples"] == 32 and c["q_offset"] == 0.0
    assert c["q_scale"] == pytest.approx(float(np.clip(slope, 1e-3, 1.0)), rel=1e-3, abs=1e-6)
    assert float(q.q_scale) == pytest.approx(c["q_scale"]) and float(q.value.bias.detach()) == pytest.approx(g[idx].mean(), rel=1e-5)
