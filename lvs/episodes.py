"""Episodes (scene, start pose, goal pose) and the paper's start/goal pair sampler. numpy only."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from lvs.geometry import wrap
from lvs.scenes import ROBOT_RADIUS, Scene

GOAL_DIST_RANGE = (0.5, 4.0)
MAX_BEARING = math.pi / 4
MAX_REL_HEADING = math.pi / 4
OPEN_AHEAD_M = 1.0
POSE_CLEARANCE = ROBOT_RADIUS + 0.07


@dataclass
class Episode:
    scene: str
    start_pose: tuple[float, float, float]
    goal_pose: tuple[float, float, float]
    overlap_px: int | None = None
    d_init: float | None = None
    oracle_steps: int | None = None
    range: str | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["start_pose"] = [float(v) for v in self.start_pose]
        d["goal_pose"] = [float(v) for v in self.goal_pose]
        if not d["extra"]:
            d.pop("extra")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Episode":
        keys = {"scene", "start_pose", "goal_pose", "overlap_px", "d_init", "oracle_steps", "range", "extra"}
        kw = {k: v for k, v in d.items() if k in keys}
        kw["start_pose"] = tuple(float(v) for v in kw["start_pose"])
        kw["goal_pose"] = tuple(float(v) for v in kw["goal_pose"])
        return cls(**kw)


def sample_start(scene: Scene, rng: np.random.Generator):
    """A start pose in free space with open space ahead, or ``None`` with the reason."""
    pose = scene.sample_free_pose(rng, POSE_CLEARANCE)
    if scene.free_distance_ahead(pose, OPEN_AHEAD_M) < OPEN_AHEAD_M:
        return None, "start_blocked_ahead"
    return pose, None


def sample_goal(scene: Scene, start, rng: np.random.Generator):
    """A goal 0.5-4 m away, bearing and relative heading in [-pi/4, pi/4], in free space."""
    dist = rng.uniform(*GOAL_DIST_RANGE)
    bearing = rng.uniform(-MAX_BEARING, MAX_BEARING)
    rel = rng.uniform(-MAX_REL_HEADING, MAX_REL_HEADING)
    x0, y0, th0 = start
    gx = x0 + dist * math.cos(th0 + bearing)
    gy = y0 + dist * math.sin(th0 + bearing)
    goal = (gx, gy, wrap(th0 + rel))
    if scene.clearance_at(gx, gy) < POSE_CLEARANCE:
        return None, "goal_blocked"
    # servoing, not path planning: the straight way to the goal must be open for the robot's body
    if scene.segment_collides(start, goal, ROBOT_RADIUS + 0.02, step=0.05):
        return None, "path_blocked"
    return goal, None


class RejectionStats(Counter):
    """Counts of rejected candidate pairs by reason (plus ``accepted``)."""

    @property
    def rejected(self) -> int:
        return sum(v for k, v in self.items() if k != "accepted")
