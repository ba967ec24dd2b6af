"""The safety layer a learned clearance check gives any discrete-action servo (``lvs eval --method
METHOD@safe:RUN[@clearD][@widenK][@recallN]``); the check itself, its frames and its training are
``train.clearance``.

:class:`SafeController` wraps a controller: when the action it chooses has less than ``clear`` m
free ahead, as read from the current image, it takes the action nearest in heading that has, or, if
none has, the one with most room. Two ways of reading an action's free distance more strictly:

- ``widen`` K (:func:`widened`): the least over the action's heading and K neighbours on each side;
- ``recall`` N (:class:`ObstacleMemory`): also how far the robot's centre can move before it nears
  an obstacle that this step's reading and the last N steps' readings mark, on a grid carried along
  by the odometry of the executed steps. The collisions the check lets through are misreads of
  obstacles beside the robot, mostly out of its 90-degree view (docs/images-only-history.md, session 42), which earlier
  frames saw ahead.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from lvs.geometry import HEADING_OFFSETS, MAX_TURN, STEP_FORWARD, move_pose
from lvs.scenes import ROBOT_RADIUS

#: a heading read this free or more marks nothing occupied in the memory (the net's readings saturate at 1 m)
RECALL_MAX = 0.95
#: the memory's grid cell (m), the log-odds a reading adds to a cell it says is occupied and takes from one it says is free
CELL, OCCUPIED, FREE = 0.05, 2.0, 1.0
#: how near the robot's centre may come to an occupied cell of the memory (m)
RECALL_RADIUS = 0.08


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
    """What the clearance readings of the current step and the last ``steps`` ones say about the space
    around the robot, kept in the odometry frame of the episode's first pose (the commanded steps,
    which the simulator executes exactly; on a robot, wheel odometry over a metre or two).

    The grid is of the robot's *centre* (configuration space), ``CELL`` m a side, in log-odds: a
    reading of ``d`` m along a heading says the centre can travel its first ``d`` m and, if ``d`` <
    ``RECALL_MAX``, no further. The ray is sampled every ``CELL / 2`` m up to ``d - CELL``, and each
    sample takes ``FREE`` from the cell it rounds to (so a cell a ray crosses loses one to three
    votes, as the ray lines up with the grid); the cell at ``d + CELL / 2`` gains ``OCCUPIED``. Later
    readings through a cell carve it free again (one or two views, as they line up), so a misread
    does not outlive the views that contradict it. An action's remembered free distance is how far
    the centre can move along its heading before coming within ``RECALL_RADIUS`` of an occupied cell
    (:func:`sweep`). The current step's own reading is in the grid too, so along the heading it read
    the bound is a few centimetres below the reading itself (``d + CELL / 2 - RECALL_RADIUS``, up to
    the cell's rounding), and a near obstacle also bounds the headings beside it."""

    def __init__(self, steps: int, radius: float = RECALL_RADIUS):
        if not (int(steps) == steps >= 1):
            raise ValueError(f"ObstacleMemory needs an integer number of steps >= 1, got {steps}")
        self.radius = float(radius)
        self.frames: deque = deque(maxlen=int(steps) + 1)  # (pose, reading) of the current step and the last ``steps``
        self.reset()

    def reset(self) -> None:
        self.pose = (0.0, 0.0, 0.0)
        self.frames.clear()

    def move(self, forward: float, heading_offset: float) -> None:
        self.pose = move_pose(self.pose, forward, heading_offset)

    def add(self, free: np.ndarray) -> None:
        """Remember one reading (``(7,)`` free distances along the actions' headings) from the current pose."""
        self.frames.append((self.pose, np.asarray(free, np.float64)))

    def occupied(self) -> np.ndarray:
        """``(P, 2)``: the centres of the grid's occupied cells (log-odds above 0)."""
        if not self.frames:
            return np.zeros((0, 2))
        poses = np.array([p for p, _ in self.frames])
        d = np.stack([r for _, r in self.frames])  # (F, 7)
        head = poses[:, 2:3] + np.asarray(HEADING_OFFSETS)  # (F, 7)
        k = np.arange(0.0, RECALL_MAX, CELL / 2)
        along = np.concatenate([np.broadcast_to(k, d.shape + k.shape), (d + CELL / 2)[..., None]], -1)  # (F, 7, K + 1)
        weight = np.concatenate([np.where(k < d[..., None] - CELL, -FREE, 0.0), np.where(d < RECALL_MAX, OCCUPIED, 0.0)[..., None]], -1)
        px = poses[:, 0, None, None] + along * np.cos(head)[..., None]
        py = poses[:, 1, None, None] + along * np.sin(head)[..., None]
        key = (np.round(px / CELL).astype(np.int64) << 32) + np.round(py / CELL).astype(np.int64)  # one int per cell
        cells, inverse = np.unique(key.ravel(), return_inverse=True)
        odds = np.bincount(inverse, weights=weight.ravel(), minlength=len(cells))
        hit = cells[odds > 0]
        return np.stack([(hit + (1 << 31)) >> 32, ((hit + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)], 1) * CELL

    def free(self) -> np.ndarray:
        """``(7,)``: how far the centre can move along each action's heading from the current pose (inf where nothing is in its way)."""
        return sweep(self.occupied(), self.pose, self.radius)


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
            blank = net.tensor(np.zeros((1, SIDE, SIDE, 3), np.uint8))  # as a step makes it (channels-last strides): no compile in a step
            self._forward = compiled(net, blank, what="the clearance check")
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
            if isinstance(action, Motion) and self.memory is not None:  # as the env executes it (ServoNavEnv.step_motion's clips)
                self.memory.move(float(np.clip(action.forward, 0.0, STEP_FORWARD)), float(np.clip(action.heading_offset, -MAX_TURN, MAX_TURN)))
            return action
        self.last_free = raw = self._free(observation["rgb"]) if free is None else free
        free = widened(raw, self.widen)
        if self.memory is not None:  # what this step and the last N saw, from here
            self.memory.add(raw)
            free = np.minimum(free, self.memory.free())
        new = self._choose(int(action), raw, free)
        if self.memory is not None:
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
