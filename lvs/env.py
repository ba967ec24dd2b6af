"""Gymnasium environment ``lvs/ServoNav-v0`` (CONTRACTS §5).

The robot sees its current view and a goal view; 7 discrete actions (CONTRACTS §1). Observations:
``rgb``, ``goal_rgb`` (uint8 H x W x 3), ``depth``, ``goal_depth`` (float32 metres) and
``correspondence`` (float32 H x W x 3, GT map current -> goal). ``reset(options={"episode": ep})``
takes an explicit :class:`lvs.episodes.Episode` (or its dict); without one it samples a start/goal
pair with the paper's rules and the 1/256 overlap check from the env's scenes.

``correspondence="learned:CORR_RUN"`` fills ``correspondence`` with a trained estimator's map of the
two RGB images (``lvs.corrnet``) instead of the GT map (``"gt"``, the default); the GT map is then
in ``info["correspondence_gt"]``, for comparison and never for the policy.

``goal="object"`` makes every goal an object crop (``lvs.objects``: the goal view black outside a
furniture piece's box, the map restricted to matches inside it; textured scenes only), ``"mixed"``
half of them where the scene has furniture (``crop_share=P``: a crop in the share P of the
episodes, each drawn on a furnished scene, and view goals on any scene in the others). The crop is in ``info["goal_box"]`` and
``info["goal_object"]``; when an object-goal episode ends, ``info["object_success"]`` says whether
the final view reaches the object (with ``object_iou`` and ``object_size_ratio``). An object-goal
episode terminates when the view reaches the object (the true crop: ``box_noise`` > 0 gives the
controllers a detector's jittered and rescaled crop instead, ``box_part`` > 0 one with a side cut off) (the position need not be within 0.2 m:
``info["success"]`` still reports that, the pose success); a view-goal episode at the pose success.
"""

from __future__ import annotations

import zlib

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lvs.camera import DEFAULT_RESOLUTION, FAR, check_resolution
from lvs.correspondence import correspondence_map, min_overlap, overlap
from lvs.episodes import Episode, RejectionStats, sample_goal, sample_start
from lvs.geometry import (
    DEFAULT_MAX_STEPS,
    DISTANCES,
    NUM_ACTIONS,
    REWARDS,
    STEP_FORWARD,
    d_polar,
    is_success,
    move_pose,
    step_pose,
)
from lvs.objects import candidates, crop_box, crop_share_problem, furniture, jitter_box, mask_outside, object_labels, reached, restrict_map, truncate_box
from lvs.scenes import SPLITS, ROBOT_RADIUS, default_scene_ids, load_scene
from lvs.sim import World

DEFAULT_SCENE = "textured_0000"
GOALS = ("view", "object", "mixed")


class ServoNavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenes: str | list[str] | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        max_steps: int = DEFAULT_MAX_STEPS,
        reward: str = "dist-minimize",
        distance: str = "polar",
        success_bonus: float = 0.0,
        collision_penalty: float = 0.0,
        renderer: str = "tiny",
        render_mode: str | None = None,
        max_sample_tries: int = 200,
        correspondence: str = "gt",
        goal: str = "view",
        box_noise: float = 0.0,
        box_part: float = 0.0,
        crop_share: float | None = None,
    ):
        if scenes is None:
            scenes = [DEFAULT_SCENE]
        elif isinstance(scenes, str):
            scenes = default_scene_ids(scenes) if scenes in SPLITS else [scenes]
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; use one of {', '.join(REWARDS)}")
        if distance not in DISTANCES:
            raise ValueError(f"unknown distance {distance!r}; use one of {', '.join(DISTANCES)}")
        self.scene_ids = list(scenes)
        if goal not in GOALS:
            raise ValueError(f"unknown goal {goal!r}; use one of {', '.join(GOALS)}")
        if goal == "object" and not any(furniture(load_scene(sid)) for sid in self.scene_ids):
            raise ValueError(f"goal='object' needs furniture, and scenes {', '.join(self.scene_ids)} have none (the nontextured "
                             "family has no furniture); use textured scenes, or goal='mixed' to give view goals there")
        self.goal_kind = goal
        if crop_share is not None:
            loaded = {sid: load_scene(sid) for sid in self.scene_ids}
            if why := crop_share_problem(goal, crop_share, loaded):
                raise ValueError(why)
        self.crop_share = crop_share  # mixed: the share of crop goals, on furnished scenes (None: half, where there is furniture)
        self._furnished = [sid for sid, sc in loaded.items() if furniture(sc)] if crop_share is not None else []
        self.box_noise = float(box_noise)  # object goals: detector noise, sigma of the crop's shift and log-scale (of its size)
        self.box_part = float(box_part)  # and a partial detection: this share of the crop cut off one side
        self._object = None  # (object index, crop box) of the current episode's object goal
        self.resolution = check_resolution(resolution)
        self._estimator = None
        if correspondence.startswith("learned:") and len(correspondence) > 8:
            from lvs.estimator import Estimator

            self._estimator = Estimator(correspondence[8:], self.resolution, what='correspondence="learned:..."')
        elif correspondence != "gt":
            raise ValueError(f"unknown correspondence {correspondence!r}; use 'gt' or 'learned:CORR_RUN'")
        self.correspondence = correspondence
        self._gt_map = None
        self.max_steps = int(max_steps)
        self.reward_name, self.distance_name = reward, distance
        self._reward_fn, self._dist_fn = REWARDS[reward], DISTANCES[distance]
        self.success_bonus = float(success_bonus)
        if not collision_penalty >= 0:
            raise ValueError(f"collision_penalty must be >= 0, got {collision_penalty}")
        self.collision_penalty = float(collision_penalty)
        self.renderer = renderer
        self.render_mode = render_mode
        self.max_sample_tries = max_sample_tries
        self._worlds: dict[str, World] = {}
        self.rejections = RejectionStats()
        n = self.resolution
        img = spaces.Box(0, 255, (n, n, 3), np.uint8)
        dep = spaces.Box(0.0, FAR, (n, n), np.float32)
        self.observation_space = spaces.Dict(
            {
                "rgb": img,
                "goal_rgb": img,
                "depth": dep,
                "goal_depth": dep,
                # |du|, |dv| < n: a valid target lies inside the goal image
                "correspondence": spaces.Box(-float(n), float(n), (n, n, 3), np.float32),
            }
        )
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.episode: Episode | None = None
        self.world: World | None = None
        self._goal_view = None
        self._start_view = None

    # ------------------------------------------------------------------ worlds
    def world_for(self, sid: str) -> World:
        if sid not in self._worlds:
            self._worlds[sid] = World(load_scene(sid), self.resolution, renderer=self.renderer)
        return self._worlds[sid]

    @property
    def intrinsics(self):
        return (self.world or self.world_for(self.scene_ids[0])).intrinsics

    # ------------------------------------------------------------------ episodes
    def sample_episode(self, rng: np.random.Generator, scene: str | None = None) -> Episode:
        """A start/goal pair with the paper's rules and at least 1/256 image overlap."""
        need = min_overlap(self.resolution, self.resolution)
        # the goal kind is drawn once per episode (not per try: object tries fail more often)
        share = 0.5 if self.crop_share is None else self.crop_share
        want_object = self.goal_kind == "object" or (self.goal_kind == "mixed" and rng.random() < share)
        pool = self._furnished if want_object and self.crop_share is not None else self.scene_ids
        for _ in range(self.max_sample_tries):
            sid = scene or pool[int(rng.integers(len(pool)))]
            world = self.world_for(sid)
            start, why = sample_start(world.scene, rng)
            if start is None:
                self.rejections[why] += 1
                continue
            goal, why = sample_goal(world.scene, start, rng)
            if goal is None:
                self.rejections[why] += 1
                continue
            grgb, dg = world.render(goal)
            srgb, ds = world.render(start)
            cmap = correspondence_map(ds, start, dg, goal, world.intrinsics)
            extra = {}
            if want_object and furniture(world.scene):  # mixed: a view goal where there is no furniture
                extra = self._sample_object(world, goal, dg, (start, ds), cmap, need, rng)
                if extra is None:
                    continue
                cmap = restrict_map(cmap, extra["goal_box"])
            ov = overlap(cmap)
            if ov < need:
                self.rejections["low_overlap"] += 1
                continue
            self.rejections["accepted"] += 1
            # reset() reuses both renders instead of rendering again
            self._goal_view = (sid, goal, grgb, dg)
            self._start_view = (sid, start, srgb, ds)
            return Episode(sid, start, goal, overlap_px=ov, d_init=d_polar(start, goal), extra=extra)
        raise RuntimeError(f"no valid episode after {self.max_sample_tries} tries in {self.scene_ids}")

    def _sample_object(self, world, goal, goal_depth, start_view, cmap, need, rng):
        """An object goal in this goal view (``Episode.extra``), or None with the reason counted: the
        object covers ``OBJECT_SHARE`` of the view, the map restricted to its crop passes the overlap
        check, and the start view does not already reach it."""
        labels = object_labels(goal_depth, goal, world.intrinsics, world.scene)
        objs = candidates(labels)
        if not objs:
            self.rejections["no_object"] += 1
            return None
        rng.shuffle(objs)
        for obj in objs:
            box = crop_box(labels == obj)
            if overlap(restrict_map(cmap, box)) < need:
                self.rejections["object_low_overlap"] += 1
                continue
            start_labels = object_labels(start_view[1], start_view[0], world.intrinsics, world.scene)
            if reached(start_labels, obj, box)["object_success"]:
                self.rejections["object_reached_at_start"] += 1
                continue
            return {"goal_object": int(obj), "goal_box": [int(v) for v in box]}
        return None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        ep = (options or {}).get("episode")
        if ep is None:
            ep = self.sample_episode(self.np_random)
        elif isinstance(ep, dict):
            ep = Episode.from_dict(ep)
        self.episode = ep
        self.world = self.world_for(ep.scene)
        self.pose = tuple(float(v) for v in ep.start_pose)
        self.goal = tuple(float(v) for v in ep.goal_pose)
        cached = self._goal_view
        if cached is not None and cached[0] == ep.scene and tuple(cached[1]) == self.goal:
            self.goal_rgb, self.goal_depth = cached[2], cached[3]
        else:
            self.goal_rgb, self.goal_depth = self.world.render(self.goal)
        self._goal_view = None
        self._object = None
        self._goal_depth_full = self.goal_depth
        if ep.extra.get("goal_object") is not None:  # an object goal: the controllers see its crop only
            self._object = (int(ep.extra["goal_object"]), tuple(int(v) for v in ep.extra["goal_box"]))
            self._box = self._object[1]
            if self.box_noise > 0 or self.box_part > 0:  # an imperfect detector's crop, the same for every controller on this episode
                rng = np.random.default_rng(zlib.crc32(repr((ep.scene, tuple(self.goal), tuple(self.pose))).encode()))
                if self.box_noise > 0:
                    self._box = jitter_box(self._box, self.box_noise, self.box_noise, self.goal_rgb.shape[:2], rng)
                if self.box_part > 0:
                    self._box = truncate_box(self._box, self.box_part, rng)
            self.goal_rgb = mask_outside(self.goal_rgb, self._box)
            self.goal_depth = mask_outside(self.goal_depth, self._box)
        start_view, self._start_view = self._start_view, None
        self.steps = 0
        self.d_init = self._dist_fn(self.pose, self.goal)
        self._d = self.d_init
        self.collided = False
        if start_view is not None and start_view[0] == ep.scene and tuple(start_view[1]) == self.pose:
            obs = self._observe(start_view[2], start_view[3])
        else:
            obs = self._observe()
        return obs, self._info(success=False)

    def _observe(self, rgb=None, depth=None) -> dict:
        if rgb is None:
            rgb, depth = self.world.render(self.pose)
        self._rgb, self._depth = rgb, depth
        cmap = correspondence_map(depth, self.pose, self._goal_depth_full, self.goal, self.world.intrinsics)
        if self._object is not None:
            cmap = restrict_map(cmap, self._box)
        if self._estimator is not None:
            self._gt_map = cmap
            n = float(self.resolution)
            cmap = np.clip(self._estimator.estimate(rgb, self.goal_rgb), -n, n)
            if self._object is not None:  # the crop's box is part of the goal: matches outside it are not
                cmap = restrict_map(cmap, self._box)
        # fresh goal arrays each step: callers may keep (and modify) what they were given
        return {
            "rgb": rgb,
            "goal_rgb": self.goal_rgb.copy(),
            "depth": depth,
            "goal_depth": self.goal_depth.copy(),
            "correspondence": cmap,
        }

    def _info(self, success: bool, outcome: dict | None = None) -> dict:
        """``outcome``: the object outcome (``object_outcome``) to report, at the end of an object-goal episode."""
        extra = {} if self._estimator is None else {"correspondence_gt": self._gt_map}
        if self._object is not None:
            extra["goal_object"], extra["goal_box"] = self._object[0], self._box
            extra.update(outcome or {})
        return {
            **extra,
            "pose": self.pose,
            "goal": self.goal,
            "scene": self.episode.scene,
            "d_polar": d_polar(self.pose, self.goal),
            "distance": self._d,
            "success": success,
            "collision": self.collided,
            "steps": self.steps,
        }

    def object_outcome(self) -> dict:
        """Whether the current view reaches the episode's object goal (``lvs.objects.reached``); {}
        for a view goal."""
        if self._object is None:
            return {}
        labels = object_labels(self._depth, self.pose, self.world.intrinsics, self.world.scene)
        return reached(labels, *self._object)

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        return self._move(step_pose(self.pose, int(action)))

    def step_motion(self, forward: float, heading_offset: float):
        """A continuous step (outside the 7 actions, for controllers that command one, such as
        IBVS's continuous execution): rotate by ``heading_offset`` (clipped to +-pi/4), then move
        ``forward`` metres (clipped to 0..0.1), with the same collision, reward and limits as ``step``."""
        if self.episode is None:
            raise RuntimeError("call reset() before step_motion()")
        f = float(np.clip(forward, 0.0, STEP_FORWARD))
        return self._move(move_pose(self.pose, f, float(np.clip(heading_offset, -np.pi / 4, np.pi / 4))))

    def _move(self, new):
        self.steps += 1
        if self.world.scene.segment_collides(self.pose, new, ROBOT_RADIUS, step=0.05):
            # the robot stops where it was; the episode ends as a failure, with reward -collision_penalty (default 0)
            self.collided = True
            obs = self._observe()
            return obs, -self.collision_penalty, True, False, self._info(success=False, outcome=self.object_outcome())
        self.pose = new
        d = self._dist_fn(self.pose, self.goal)
        reward = self._reward_fn(self._d, d, self.d_init)
        self._d = d
        success = is_success(self.pose, self.goal)
        obs = self._observe()
        # a view goal is reached at the goal position; an object goal when the view frames the object as the crop does
        outcome = self.object_outcome()  # {} for a view goal
        done = outcome["object_success"] if outcome else success
        if done:
            reward += self.success_bonus
        truncated = (not done) and self.steps >= self.max_steps
        return obs, float(reward), bool(done), bool(truncated), self._info(success=success, outcome=outcome if done or truncated else None)

    def render(self):
        if self.render_mode == "rgb_array" and self.episode is not None:
            return np.concatenate([self._rgb, self.goal_rgb], axis=1)
        return None

    def close(self):
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()
        self.world = None
