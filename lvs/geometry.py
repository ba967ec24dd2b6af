"""Planar robot geometry: poses, the 7 discrete actions, distances and rewards (CONTRACTS §1).

numpy only; no simulator import. A pose is ``(x, y, theta)`` in metres / radians, theta CCW from +x,
wrapped to (-pi, pi].
"""

from __future__ import annotations

import math

import numpy as np

#: Heading offsets of the 7 actions, index 0 = hardest right turn (CONTRACTS §1).
HEADING_OFFSETS: tuple[float, ...] = (
    -math.pi / 4,
    -math.pi / 6,
    -math.pi / 15,
    0.0,
    math.pi / 15,
    math.pi / 6,
    math.pi / 4,
)
#: Forward distance of every action, metres.
STEP_FORWARD = 0.1
NUM_ACTIONS = len(HEADING_OFFSETS)
#: ``[forward_m, heading_offset_rad]`` per action, as stored in ``meta/lvs.json``.
ACTIONS: list[list[float]] = [[STEP_FORWARD, a] for a in HEADING_OFFSETS]

SUCCESS_RADIUS = 0.2
DEFAULT_MAX_STEPS = 50
SHORT_MAX_STEPS = 10
LONG_MIN_STEPS = 15
_RHO_SMALL = 0.05
#: Weight of each chord angle in d_polar (CONTRACTS §1).
POLAR_WEIGHT = 0.2


def wrap(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


def chord(a):
    """Chord length of an angle on the unit circle, ``2|sin(a/2)|`` (smooth, wrap-free); elementwise on arrays."""
    return 2.0 * np.abs(np.sin(np.asarray(a) / 2.0))


def move_pose(pose, forward: float, heading_offset: float) -> tuple[float, float, float]:
    """Pose after rotating by ``heading_offset``, then moving ``forward`` metres along the new heading."""
    x, y, th = pose
    th2 = wrap(th + heading_offset)
    return (x + forward * math.cos(th2), y + forward * math.sin(th2), th2)


def step_pose(pose, action: int) -> tuple[float, float, float]:
    """Pose after one action: rotate by its heading offset, then move ``STEP_FORWARD`` along the new heading."""
    if not 0 <= int(action) < NUM_ACTIONS:
        raise ValueError(f"action must be in 0..{NUM_ACTIONS - 1}, got {action}")
    return move_pose(pose, STEP_FORWARD, HEADING_OFFSETS[int(action)])


def nearest_action(heading_offset: float) -> int:
    """The action whose heading offset is nearest ``heading_offset``."""
    return int(np.argmin(np.abs(np.asarray(HEADING_OFFSETS) - heading_offset)))


def _wrap_array(a):
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def polar_errors(pose, goal):
    """``(rho, alpha, beta)`` of the goal in the robot's frame, with the small-rho rule of CONTRACTS §1:
    floats for one pose, arrays for an ``(N, 3)`` array of poses (the oracle's look-ahead)."""
    p = np.asarray(pose, dtype=float)
    one = p.ndim == 1
    p = p.reshape(-1, 3)
    dx, dy = goal[0] - p[:, 0], goal[1] - p[:, 1]
    rho = np.hypot(dx, dy)
    bearing = np.arctan2(dy, dx)
    small = rho < _RHO_SMALL
    alpha = np.where(small, 0.0, _wrap_array(bearing - p[:, 2]))
    beta = np.where(small, _wrap_array(goal[2] - p[:, 2]), _wrap_array(goal[2] - bearing))
    if one:
        return float(rho[0]), float(alpha[0]), float(beta[0])
    return rho, alpha, beta


def d_polar(pose, goal):
    """``rho + 0.2 chord(alpha) + 0.2 chord(beta)`` (the paper's d_polar with chord angles): a float
    for one pose, an array for an ``(N, 3)`` array of poses."""
    rho, alpha, beta = polar_errors(pose, goal)
    d = rho + POLAR_WEIGHT * chord(alpha) + POLAR_WEIGHT * chord(beta)
    return float(d) if np.ndim(d) == 0 else d


#: The goal-frame unicycle law of the authors' code (their oracle and their IBVS execution).
K_RHO, K_ALPHA, K_BETA = 0.5, 1.0, -0.3
MAX_TURN = math.pi / 4


def unicycle_command(pose, goal, k_alpha: float = K_ALPHA, k_beta: float = K_BETA,
                     max_turn: float = MAX_TURN) -> tuple[float, float]:
    """``(v, omega)`` of the goal-frame law toward ``goal``: ``v = min(K_rho rho, STEP_FORWARD)`` and
    ``omega = K_alpha alpha + K_beta beta`` clipped to +-``max_turn`` (pi/4), per step."""
    rho, alpha, beta = polar_errors(pose, goal)
    return min(K_RHO * rho, STEP_FORWARD), float(np.clip(k_alpha * alpha + k_beta * beta, -max_turn, max_turn))


def d_pose(pose, goal) -> float:
    """LaValle's pose distance ``rho + 0.3 chord(theta_g - theta)``."""
    rho = math.hypot(goal[0] - pose[0], goal[1] - pose[1])
    return rho + 0.3 * chord(goal[2] - pose[2])


DISTANCES = {"polar": d_polar, "pose": d_pose}


def reward_dist_minimize(d_prev: float, d_now: float, d_init: float) -> float:
    """The paper's DistMinimize: ``max(0, min(d_prev/d_init, 1) - min(d_now/d_init, 1))``."""
    if d_init <= 0:
        return 0.0
    return max(0.0, min(d_prev / d_init, 1.0) - min(d_now / d_init, 1.0))


def reward_progress(d_prev: float, d_now: float, d_init: float) -> float:
    """Sadeghi's Progress: ``max(0, 1 - min(d_now, d_init)/d_init)`` (``d_prev`` unused)."""
    del d_prev
    if d_init <= 0:
        return 0.0
    return max(0.0, 1.0 - min(d_now, d_init) / d_init)


def reward_dist_delta(d_prev: float, d_now: float, d_init: float) -> float:
    """DistMinimize without its ``max(0, .)``: ``min(d_prev/d_init, 1) - min(d_now/d_init, 1)``.
    Moving away costs what moving closer paid, so the rewards of any path telescope to
    ``1 - min(d_end/d_init, 1)``: an approach-retreat cycle earns nothing (undiscounted)."""
    if d_init <= 0:
        return 0.0
    return min(d_prev / d_init, 1.0) - min(d_now / d_init, 1.0)


REWARDS = {"dist-minimize": reward_dist_minimize, "dist-delta": reward_dist_delta, "progress": reward_progress}


def position_error(pose, goal) -> float:
    return math.hypot(goal[0] - pose[0], goal[1] - pose[1])


def heading_error(pose, goal) -> float:
    """Absolute wrapped heading difference, radians in [0, pi]."""
    return abs(wrap(goal[2] - pose[2]))


def is_success(pose, goal) -> bool:
    return position_error(pose, goal) <= SUCCESS_RADIUS


def range_class(oracle_steps: int) -> str:
    """``short`` (<= 10 oracle steps), ``long`` (>= 15) or ``mid`` (counted only overall)."""
    if oracle_steps <= SHORT_MAX_STEPS:
        return "short"
    if oracle_steps >= LONG_MIN_STEPS:
        return "long"
    return "mid"
