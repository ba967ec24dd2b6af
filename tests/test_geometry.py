import math

import numpy as np
import pytest

from lvs import geometry as g


def test_wrap_range_and_wraparound():
    assert g.wrap(math.pi) == pytest.approx(math.pi)
    assert g.wrap(-math.pi) == pytest.approx(math.pi)  # (-pi, pi]
    assert g.wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert g.wrap(-7 * math.pi / 4) == pytest.approx(math.pi / 4)
    assert g.wrap(0.0) == 0.0


def test_d_polar_hand_cases():
    # goal 1 m straight ahead, same heading: alpha = beta = 0
    assert g.d_polar((0, 0, 0), (1, 0, 0)) == pytest.approx(1.0)
    # goal 1 m to the left (bearing +pi/2), goal heading 0: alpha = pi/2, beta = -pi/2
    c = 2 * math.sin(math.pi / 4)
    assert g.d_polar((0, 0, 0), (0, 1, 0)) == pytest.approx(1 + 0.2 * c + 0.2 * c)
    # angle wrap-around: robot heading ~ +pi, goal behind the -pi seam
    a = g.d_polar((0, 0, math.pi - 0.05), (-1, 0.0, -math.pi + 0.05))
    # bearing = pi; alpha = wrap(pi - (pi-0.05)) = 0.05; beta = wrap(-pi+0.05 - pi) = 0.05
    assert a == pytest.approx(1 + 0.2 * 2 * math.sin(0.025) * 2)
    # small rho rule: alpha = 0, beta = heading difference
    assert g.d_polar((0, 0, 0), (0.01, 0.0, math.pi / 2)) == pytest.approx(0.01 + 0.2 * 2 * math.sin(math.pi / 4))


def test_d_pose_hand_cases():
    assert g.d_pose((0, 0, 0), (3, 4, 0)) == pytest.approx(5.0)
    assert g.d_pose((0, 0, math.pi - 0.1), (0, 0, -math.pi + 0.1)) == pytest.approx(0.3 * 2 * math.sin(0.1))
    assert g.d_pose((0, 0, 0), (0, 0, math.pi)) == pytest.approx(0.6)


def test_rewards():
    assert g.reward_dist_minimize(2.0, 1.0, 2.0) == pytest.approx(0.5)
    assert g.reward_dist_minimize(1.0, 1.5, 2.0) == 0.0  # moving away: no reward
    assert g.reward_dist_minimize(3.0, 2.5, 2.0) == 0.0  # beyond d_init both clip to 1
    assert g.reward_dist_minimize(3.0, 1.0, 2.0) == pytest.approx(0.5)
    assert g.reward_progress(2.0, 1.0, 2.0) == pytest.approx(0.5)
    assert g.reward_progress(0.5, 1.0, 2.0) == pytest.approx(0.5)  # positive even when moving away
    assert g.reward_progress(0.0, 3.0, 2.0) == 0.0
    assert g.reward_dist_delta(1.0, 1.5, 2.0) == pytest.approx(-0.25)  # moving away costs what approaching paid
    assert g.reward_dist_delta(3.0, 2.5, 2.0) == 0.0


def test_dist_delta_cannot_be_farmed():
    """Any path's dist-delta rewards telescope to 1 - min(d_end / d_init, 1): approach-retreat
    cycles earn nothing, unlike DistMinimize, which pays for every re-approach."""
    rng = np.random.default_rng(0)
    d = np.concatenate([[2.0], rng.uniform(0.1, 3.0, 40), [0.5]])
    delta = sum(g.reward_dist_delta(a, b, 2.0) for a, b in zip(d, d[1:]))
    assert delta == pytest.approx(1 - 0.5 / 2.0)
    assert sum(g.reward_dist_minimize(a, b, 2.0) for a, b in zip(d, d[1:])) > 3 * delta


def test_action_kinematics():
    x, y, th = g.step_pose((1.0, 2.0, 0.0), 3)
    assert (x, y, th) == pytest.approx((1.1, 2.0, 0.0))
    x, y, th = g.step_pose((0.0, 0.0, 0.0), 6)  # hardest left: +pi/4 then 0.1 m
    assert th == pytest.approx(math.pi / 4)
    assert (x, y) == pytest.approx((0.1 * math.cos(math.pi / 4), 0.1 * math.sin(math.pi / 4)))
    x, y, th = g.step_pose((0.0, 0.0, math.pi - 0.1), 6)  # turn across the seam wraps
    assert th == pytest.approx(math.pi - 0.1 + math.pi / 4 - 2 * math.pi)
    assert g.HEADING_OFFSETS[0] == -math.pi / 4 and g.HEADING_OFFSETS[2] == -math.pi / 15
    with pytest.raises(ValueError):
        g.step_pose((0, 0, 0), 7)


def test_success_and_ranges():
    assert g.is_success((0, 0, 0), (0.2, 0, 3.0))
    assert not g.is_success((0, 0, 0), (0.21, 0, 0))
    assert g.range_class(10) == "short" and g.range_class(15) == "long" and g.range_class(12) == "mid"
    assert g.heading_error((0, 0, math.pi - 0.1), (0, 0, -math.pi + 0.1)) == pytest.approx(0.2)
