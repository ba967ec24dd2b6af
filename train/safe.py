"""The safety layer a learned clearance check gives any discrete-action servo (``lvs eval --method
METHOD@safe:RUN[@clearD][@widenK][@recallN]``); the check itself, its frames and its training are
``train.clearance``.

:class:`SafeController` wraps a controller: when the action it chooses has less than ``clear`` m
free ahead, as read from the current image, it takes the action nearest in heading that has, or, if
none has, the one with most room. Two ways of reading an action's free distance more strictly:

- ``widen`` K (:func:`widened`): the least over the action's heading and K neighbours on each side;
- ``recall`` N (:class:`ObstacleMemory`): also the disc's sweep distance to the obstacles that the
  readings of the last N steps placed, carried along by the odometry of the executed steps. The
  collisions the check lets through are misreads of obstacles beside the robot, mostly out of its
  90-degree view (README, session 42), which earlier frames saw ahead.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from lvs.geometry import HEADING_OFFSETS, STEP_FORWARD, move_pose
from lvs.scenes import ROBOT_RADIUS

#: a heading read this free or more places no obstacle in the memory (the net's readings saturate at 1 m)
RECALL_MAX = 0.9


def widened(free: np.ndarray, k: int) -> np.ndarray:
    """Each heading's free distance as the least over it and its ``k`` neighbours on each side (@widenK)."""
    return free if k <= 0 else np.array([free[max(0, a - k) : a + k + 1].min() for a in range(len(free))], dtype=free.dtype)


def sweep(points: np.ndarray, pose, radius: float = ROBOT_RADIUS) -> np.ndarray:
    """How far a disc of ``radius`` at ``pose`` can drive along each action's heading before touching
    one of ``points`` (``(P, 2)``, the same frame as ``pose``): ``(7,)``, inf where none is in its way.
    A point behind the disc's centre (along the heading) never blocks it."""
    x, y, th = pose
    head = th + np.asarray(HEADING_OFFSETS)
    u = np.stack([np.cos(head), np.sin(head)], 1)  # (7, 2)
    rel = np.asarray(points, np.float64).reshape(-1, 2) - (x, y)
    along = rel @ u.T  # (P, 7)
    lateral = np.abs(rel[:, :1] * u[:, 1] - rel[:, 1:] * u[:, 0])
    hits = (lateral < radius) & (along > 0)
    dist = np.where(hits, np.maximum(0.0, along - np.sqrt(np.maximum(radius ** 2 - lateral ** 2, 0.0))), np.inf)
    return dist.min(0) if len(rel) else np.full(len(HEADING_OFFSETS), np.inf)


class ObstacleMemory:
    """Obstacle points placed by the clearance readings of the last ``steps`` steps, in the odometry
    frame of the episode's first pose (the commanded steps, which the simulator executes exactly; on a
    robot, wheel odometry over a metre or two). A heading read ``d`` < ``RECALL_MAX`` m free places
    one point ``d`` + the robot's radius along it: the front of the disc where it would touch, which
    lies in free space in front of the obstacle (a conservative place for it)."""

    def __init__(self, steps: int, radius: float = ROBOT_RADIUS):
        if not (int(steps) == steps >= 1):
            raise ValueError(f"ObstacleMemory needs an integer number of steps >= 1, got {steps}")
        self.radius = float(radius)
        self.frames: deque = deque(maxlen=int(steps))
        self.reset()

    def reset(self) -> None:
        self.pose = (0.0, 0.0, 0.0)
        self.frames.clear()

    def move(self, forward: float, heading_offset: float) -> None:
        self.pose = move_pose(self.pose, forward, heading_offset)

    def free(self) -> np.ndarray:
        """``(7,)``: each action's sweep distance to the remembered points from the current pose (inf where none)."""
        pts = [f for f in self.frames if len(f)]
        return sweep(np.concatenate(pts), self.pose, self.radius) if pts else np.full(len(HEADING_OFFSETS), np.inf)

    def add(self, free: np.ndarray) -> None:
        """Remember the obstacles of one reading (``(7,)`` free distances along the actions' headings) from the current pose."""
        x, y, th = self.pose
        near = np.flatnonzero(np.asarray(free) < RECALL_MAX)
        r = np.asarray(free, np.float64)[near] + self.radius
        head = th + np.asarray(HEADING_OFFSETS)[near]
        self.frames.append(np.stack([x + r * np.cos(head), y + r * np.sin(head)], 1))


class SafeController:
    """``inner``'s action, unless the clearance net reads less than ``clear`` m free along it (with
    ``widen`` K, :func:`widened`; with ``recall`` N, also bounded by :class:`ObstacleMemory`): then
    the nearest in heading with that much room, or the roomiest."""

    def __init__(self, inner, net, clear: float = 0.2, name: str | None = None, widen: int = 0, recall: int = 0):
        from lvs.proc import compile_default, compiled
        from train.clearance import SIDE

        self.inner, self.net, self.clear, self.widen = inner, net, float(clear), int(widen)
        self.memory = ObstacleMemory(recall) if recall else None
        self._forward = net  # through torch.compile under lvs eval --compile
        if compile_default():
            import torch

            self._forward = compiled(net, torch.zeros(1, 3, SIDE, SIDE), what="the clearance check")
        self.name = name or f"{inner.name}@safe"
        self.last_free: np.ndarray | None = None
        self.overrides = 0  # steps where the action was changed, since construction

    def __getattr__(self, item):  # resolution, explain, last_pose, …: the inner controller's
        if item == "inner":
            raise AttributeError(item)
        return getattr(self.inner, item)

    def reset(self, episode) -> None:
        self.inner.reset(episode)
        if self.memory is not None:
            self.memory.reset()

    def _free(self, rgb: np.ndarray, threads: int | None = None) -> np.ndarray:
        """The free distance (m) the net reads along each action, on ``threads`` torch threads (lvs.proc.on_threads)."""
        import torch

        from lvs.proc import on_threads
        from train.clearance import pool

        on_threads(threads)
        with torch.no_grad():
            return self._forward(self.net.tensor(pool(rgb)[None]))[0].numpy()

    def act(self, observation: dict, info: dict):
        import torch

        from lvs.controllers import STOP, Motion
        from lvs.proc import mirror_thread

        odometry = getattr(self.inner, "filter", None)  # a pose servo's @odo / @commit: it moved by the action it chose
        before = odometry.pose if odometry is not None else None
        second = mirror_thread()  # the check reads only the current image: on the second core, beside the inner step
        job = None if second is None else second.submit(self._free, observation["rgb"], torch.get_num_threads())
        action = self.inner.act(observation, info)
        free = job.result() if job is not None else None
        if isinstance(action, Motion) or int(action) == STOP:
            if isinstance(action, Motion) and self.memory is not None:
                self.memory.move(action.forward, action.heading_offset)
            return action
        self.last_free = raw = self._free(observation["rgb"]) if free is None else free
        free = widened(raw, self.widen)
        if self.memory is not None:  # what the last N steps saw, from here
            free = np.minimum(free, self.memory.free())
        new = self._choose(int(action), raw, free)
        if self.memory is not None:
            self.memory.add(raw)
            self.memory.move(STEP_FORWARD, HEADING_OFFSETS[new])
        if new != action and odometry is not None:  # the step executed is this one
            odometry.pose = move_pose(before, STEP_FORWARD, HEADING_OFFSETS[new])
        return new

    def _choose(self, action: int, raw: np.ndarray, free: np.ndarray) -> int:
        """``action`` if ``free`` along it reaches ``clear``, else the nearest in heading that does; if none
        does, the roomiest, ties broken by the net's own reading ``raw``."""
        if free[action] >= self.clear:
            return action
        off = np.asarray(HEADING_OFFSETS)
        ok = np.flatnonzero(free >= self.clear)
        self.overrides += 1
        if len(ok):
            return int(ok[np.argmin(np.abs(off[ok] - off[action]))])
        best = np.flatnonzero(free == free.max())
        return int(best[np.argmax(raw[best])])
