"""A trained network as a Controller: the greedy policy (argmax of its 7 outputs) of a pretrained
``ServoNet`` or of the finetune's Q-network, fed through the one input adapter
(``train.inputs``) with a correspondence source (``lvs.sources``: ground truth, smoothed,
corrupted or estimated from the images) and optional mirror test-time augmentation. ``lvs eval``
and the finetune's periodic evaluation both use it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lvs.controllers import Explanation, Motion
from lvs.sources import CorrespondenceSource


def view_signature(rgb: np.ndarray, cmap: np.ndarray | None) -> np.ndarray:
    """What a revisit is judged on (``@unloop``): the view as 16 x 16 mean grey levels and, for a
    policy that reads one, its map pooled the same way (offsets in px, the valid share in percent)."""
    import cv2

    parts = [cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32), (16, 16), interpolation=cv2.INTER_AREA).ravel()]
    if cmap is not None:
        m = np.asarray(cmap, np.float32) * np.array([1.0, 1.0, 100.0], np.float32)
        parts.append(cv2.resize(m, (16, 16), interpolation=cv2.INTER_AREA).ravel())
    return np.concatenate(parts)


class LoopBreaker:
    """``@unloop``: a memory-less greedy policy in a deterministic world repeats its whole path once
    it sees a view (and map) it saw before: the same few steps, round and round until the time is
    up. On such a revisit (every signature entry within ``tol`` of an earlier step's) this takes the
    best-valued action not yet taken there, and a random one once all were tried; anywhere else the
    argmax. Only the robot's own views are used (no pose)."""

    def __init__(self, tol: float = 1.0):
        self.tol = tol
        self._seen: list = []  # (signature, actions taken there)

    def reset(self) -> None:
        self._seen = []

    def choose(self, signature: np.ndarray, values: np.ndarray, rng: np.random.Generator) -> int:
        for sig, tried in self._seen:
            if np.abs(sig - signature).max() < self.tol:  # a revisit
                left = [int(a) for a in np.argsort(-values, kind="stable") if int(a) not in tried]
                a = left[0] if left else int(rng.integers(len(values)))
                tried.add(a)
                return a
        a = int(np.argmax(values))
        self._seen.append((signature, {a}))
        return a


def column_bearing(u, K) -> np.ndarray:
    """The bearing of image column ``u`` (radians, counter-clockwise as the actions' heading offsets:
    the camera's x axis points right, so a column right of centre is a clockwise bearing)."""
    return -np.arctan((np.asarray(u, dtype=np.float64) - K.cx) / K.fx)


class BearingTracker:
    """``@track``: where the map has no valid pixel (the target is out of view) the policy has nothing
    to act on; a memory-less one then takes a fixed turn and circles. This instead turns toward where
    the target was last seen: the bearing of the valid pixels' mean column in the last map that had
    any, minus the turns the robot made since (its own actions: odometry, no pose). The forward
    motion's effect on the bearing is ignored. Anywhere else the policy acts."""

    def __init__(self, resolution: int):
        from lvs.camera import renderer_intrinsics

        self.K = renderer_intrinsics(resolution)
        self.bearing: float | None = None  # radians, counter-clockwise (as the heading offsets)

    def reset(self) -> None:
        self.bearing = None

    def choose(self, cmap: np.ndarray) -> int | None:
        """The action toward the last-seen target when ``cmap`` has no valid pixel (None otherwise, or
        when the target was never seen)."""
        from lvs.geometry import nearest_action

        cols = np.nonzero(np.asarray(cmap)[..., 2] > 0)[1]
        if cols.size:  # in view
            self.bearing = float(column_bearing(cols.mean(), self.K))
            return None
        return None if self.bearing is None else nearest_action(self.bearing)

    def turned(self, offset: float) -> None:
        """The robot turned by ``offset`` (radians, counter-clockwise)."""
        from lvs.geometry import wrap

        if self.bearing is not None:
            self.bearing = wrap(self.bearing - offset)


class Aligner:
    """``@align``, for an object goal: where the map's matches show the target at the crop's apparent
    size (the spread of the matched pixels against that of their goal positions, within the reach
    tolerance ``lvs.objects.REACH_SIZE``) but off its place, rotate in place by the mean angle
    between each matched pixel and its goal position (camera model): a continuous ``Motion`` outside
    the 7 actions, as IBVS's continuous execution. Every action also moves 0.1 m, and the smallest
    turn, 12 degrees, shifts a 128-px view by 14 px, more than a small crop's IoU allows. An episode
    still running is not yet framed, so no IoU test is needed. Anywhere else, and for view goals
    (no crop), the policy acts."""

    def __init__(self, resolution: int):
        from lvs.camera import renderer_intrinsics

        self.K = renderer_intrinsics(resolution)

    def choose(self, cmap: np.ndarray, goal_box) -> "Motion | None":
        from lvs.objects import REACH_SIZE

        cmap = np.asarray(cmap)
        v, u = np.nonzero(cmap[..., 2] > 0)
        if goal_box is None or u.size < 2:
            return None
        tu, tv = u + cmap[v, u, 0], v + cmap[v, u, 1]  # where each matched pixel is in the goal view
        spread = lambda x, y: float(np.sqrt(x.std() * y.std()))  # noqa: E731
        if not spread(tu, tv) > 0 or abs(spread(u, v) / spread(tu, tv) - 1.0) > REACH_SIZE:
            return None
        turn = float(np.mean(column_bearing(u, self.K) - column_bearing(tu, self.K)))
        return Motion(0.0, turn) if abs(turn) > 0.5 / self.K.fx else None


class PolicyController:
    def __init__(self, net, source: CorrespondenceSource | None = None, seed: int = 0, device: str = "cpu",
                 name: str = "policy"):
        self.net, self.cfg = net, net.cfg
        self.source = source or CorrespondenceSource.for_model(self.cfg)
        self.seed, self.device, self.name = seed, device, name
        self._values = np.zeros(self.cfg.num_actions, dtype=np.float32)
        self._cmap = None
        self._prev = None
        self._loops = LoopBreaker(self.source.unloop) if self.source.unloop else None
        if (self.source.track or self.source.align) and "correspondence" not in self.cfg.inputs:
            from lvs.errors import UserError

            raise UserError(f"@track and @align need a policy that reads a correspondence map (an lvs model); this one reads {', '.join(self.cfg.inputs)}")
        self._track = BearingTracker(self.cfg.resolution) if self.source.track else None
        self._align = Aligner(self.cfg.resolution) if self.source.align else None
        from train.inputs import HeldMap

        self._held = HeldMap() if "held_correspondence" in self.cfg.inputs else None  # --memory models

    @classmethod
    def from_run(cls, run_dir: Path, source: CorrespondenceSource | None = None, seed: int = 0,
                 device: str = "cpu") -> "PolicyController":
        """The model of an ``lvs pretrain`` or ``lvs finetune`` run folder (or its ``best/``), named
        after the run and its correspondence options."""
        from train.models import load_model

        run_dir = Path(run_dir)
        ctrl = cls(load_model(run_dir, device, what="method"), source, seed, device)
        ctrl.source.load(ctrl.resolution)  # a learned estimator of another resolution fails here
        tag = ctrl.source.tag
        base = run_dir.name if run_dir.name != "best" else f"{run_dir.parent.name}-best"  # a finetune run's best/
        ctrl.name = base + (f"@{tag}" if tag else "")
        return ctrl

    @property
    def resolution(self) -> int:
        return self.cfg.resolution

    def reset(self, episode) -> None:
        self._prev = None
        for memory in (self._loops, self._held, self._track):
            if memory is not None:
                memory.reset()
        self.source.reset()
        self.rng = np.random.default_rng([self.seed, *[int(abs(x) * 1000) for x in episode.start_pose]])

    def act(self, observation: dict, info: dict) -> "int | Motion":
        import torch

        from train.inputs import mirror_average, observation_inputs, to_tensors

        self._cmap = self.source.apply(observation, self.rng) if "correspondence" in self.cfg.inputs else None
        arrays = observation_inputs(observation, self.cfg, self._cmap, self._prev, self._held)
        self._prev = observation["rgb"]
        views = [v.to(self.device) for v in to_tensors({k: a[None] for k, a in arrays.items()}, self.cfg)]
        with torch.no_grad():
            out = mirror_average(self.net, views, self.cfg) if self.source.mirror else self.net(*views)
        self._values = out[0].float().cpu().numpy().astype(np.float32)
        action = self._choose(observation, info)
        if self._track is not None:
            from lvs.geometry import HEADING_OFFSETS

            self._track.turned(action.heading_offset if isinstance(action, Motion) else HEADING_OFFSETS[action])
        return action

    def _choose(self, observation: dict, info: dict) -> "int | Motion":
        if self._align is not None and (m := self._align.choose(self._cmap, info.get("goal_box"))) is not None:
            return m
        if self.source.eps and self.rng.random() < self.source.eps:  # @epsP: a random action now and then
            return int(self.rng.integers(len(self._values)))
        if self._track is not None and (a := self._track.choose(self._cmap)) is not None:
            return a
        if self._loops is not None:
            return self._loops.choose(view_signature(observation["rgb"], self._cmap), self._values, self.rng)
        return int(np.argmax(self._values))

    def explain(self) -> Explanation:
        return Explanation(self._values.copy(), self._cmap)
