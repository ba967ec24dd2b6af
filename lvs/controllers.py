"""The Controller protocol and the oracle (expert).

Every controller - the oracle, IBVS, the pretrained networks and the DQN - has ``reset(episode)``,
``act(observation, info)`` (an action index, ``STOP``, or a continuous ``Motion``) and ``explain() -> Explanation``: what it based its last
action on (its 7 per-action values and, for controllers that read one, the correspondence map it
saw), which datagen stores and the Figure-1 videos draw. The oracle sees the true poses in ``info``;
learned controllers look only at ``observation``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lvs.episodes import Episode
from lvs.geometry import HEADING_OFFSETS, NUM_ACTIONS, STEP_FORWARD, SUCCESS_RADIUS, d_polar, unicycle_command
from lvs.scenes import OCC_RESOLUTION, ROBOT_RADIUS, Scene, load_scene


#: What a controller returns to stop the robot (IBVS's stopping rule); the episode ends there.
STOP = -1


@dataclass(frozen=True)
class Motion:
    """A continuous step a controller may return instead of an action index (IBVS's continuous
    execution, for comparison): rotate by ``heading_offset``, then move ``forward`` metres."""

    forward: float
    heading_offset: float


@dataclass
class Explanation:
    """What a controller based its last action on."""

    #: the 7 per-action values of the last ``act`` (higher is preferred; argmax is the action taken)
    values: np.ndarray
    #: the correspondence map (H x W x 3, CONTRACTS §2) the controller saw, if it reads one
    correspondence: np.ndarray | None = None


class Controller(Protocol):
    name: str

    def reset(self, episode: Episode) -> None: ...

    def act(self, observation: dict, info: dict) -> int | Motion:
        """An action index in 0..6, ``STOP``, or a continuous :class:`Motion`."""
        ...

    def explain(self) -> Explanation:
        """What the last ``act`` was based on."""
        ...


class Oracle:
    """Expert with the true poses: a goal-frame controller checked by a look-ahead search.

    - The *look-ahead*: every sequence of ``horizon`` actions is scored by d_polar at its end;
      reaching the goal scores best (earlier is better), stepping into (inflated) obstacles worst.
      An action's look-ahead value is minus the best score of the sequences it starts.
    - The *goal-frame controller* (the authors' unicycle law, K_alpha 1, K_beta -0.3) proposes a
      heading change ``alpha + K_beta * beta`` for the step.
    - ``values = look-ahead value - smooth_weight * |offset - proposal|``: the controller decides
      wherever the look-ahead sees (near) ties, which is most steps, so the expert is a smooth,
      learnable function of the relative goal pose; the look-ahead overrides it where the proposal
      is clearly worse (a wall ahead, overshooting the goal).

    ``explain().values`` after ``act`` holds the 7 per-action values of the last step.
    """

    name = "oracle"

    def __init__(self, horizon: int = 3, margin: float = 0.03, smooth_weight: float = 0.1,
                 k_alpha: float = 1.0, k_beta: float = -0.3):
        self.horizon = horizon
        self.margin = margin
        self.smooth_weight = smooth_weight
        self.k_alpha, self.k_beta = k_alpha, k_beta
        offs = np.asarray(HEADING_OFFSETS)
        # all action sequences of length `horizon`, first action slowest-varying
        seqs = np.stack(np.meshgrid(*([np.arange(NUM_ACTIONS)] * horizon), indexing="ij"), -1).reshape(-1, horizon)
        self._seqs = seqs
        self._offs = offs[seqs]  # (S, horizon)
        self._cum = np.cumsum(self._offs, axis=1)
        self._scene: Scene | None = None
        self._values = np.zeros(NUM_ACTIONS, dtype=np.float32)

    def reset(self, episode: Episode) -> None:
        if self._scene is None or self._scene.scene_id != episode.scene:
            self._scene = load_scene(episode.scene)
            self._clear = self._scene.clearance_map
        self._goal = episode.goal_pose

    def _blocked(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c = self._clear
        i = np.clip((x / OCC_RESOLUTION).astype(int), 0, c.shape[1] - 1)
        j = np.clip((y / OCC_RESOLUTION).astype(int), 0, c.shape[0] - 1)
        outside = (x < 0) | (y < 0) | (x >= c.shape[1] * OCC_RESOLUTION) | (y >= c.shape[0] * OCC_RESOLUTION)
        return outside | (c[j, i] < ROBOT_RADIUS + self.margin)

    def action_values(self, pose, goal) -> np.ndarray:
        x0, y0, th0 = pose
        th = th0 + self._cum  # (S, H)
        x = x0 + STEP_FORWARD * np.cumsum(np.cos(th), axis=1)
        y = y0 + STEP_FORWARD * np.cumsum(np.sin(th), axis=1)
        S, H = th.shape
        flat = np.stack([x.ravel(), y.ravel(), th.ravel()], 1)
        d = d_polar(flat, goal).reshape(S, H)
        rho = np.hypot(goal[0] - x, goal[1] - y)
        blocked = self._blocked(x.ravel(), y.ravel()).reshape(S, H)
        # first index where success / collision occurs (H if never)
        succ_at = np.where((rho <= SUCCESS_RADIUS).any(1), np.argmax(rho <= SUCCESS_RADIUS, 1), H)
        coll_at = np.where(blocked.any(1), np.argmax(blocked, 1), H)
        cost = d[:, -1].copy()
        reached = succ_at < coll_at
        # success: better than any non-success; earlier (and better-aligned) is better
        ds = d[np.arange(S), np.minimum(succ_at, H - 1)]
        cost = np.where(reached, -10.0 + succ_at + ds, cost)
        cost = np.where((coll_at < H) & ~reached, 100.0 - coll_at, cost)
        per_first = cost.reshape(NUM_ACTIONS, -1).min(1)
        return -per_first

    def proposal(self, pose, goal) -> float:
        """The goal-frame controller's heading change for this step, clipped to the action range."""
        return unicycle_command(pose, goal, self.k_alpha, self.k_beta)[1]

    def act(self, observation: dict, info: dict) -> int:
        pose = info["pose"]
        goal = info.get("goal", self._goal)
        v = self.action_values(pose, goal)
        v = v - self.smooth_weight * np.abs(np.asarray(HEADING_OFFSETS) - self.proposal(pose, goal))
        self._values = v.astype(np.float32)
        return int(np.argmax(self._values))

    def explain(self) -> Explanation:
        return Explanation(self._values.copy())
