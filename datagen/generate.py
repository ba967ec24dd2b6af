"""``lvs datagen``: start/goal pairs with overlap checks, oracle rollouts, LeRobot datasets on disk.

Design (deterministic and resumable):

- episode ``i`` draws all its randomness from ``SeedSequence([seed, split, i])`` and its scene is
  ``scenes[i % len(scenes)]``, so it is the same whatever the number of workers;
- episodes are cut into shards of ``shard_size``; each shard is a separately finalized LeRobot dataset,
  written under a temporary name in the work folder ``.{DIR}.lvs-work`` beside DIR and renamed when
  complete (a killed run leaves at most partial ``*.tmp`` shards, which are redone);
- when every shard is there, they are merged in order into DIR and ``meta/lvs.json`` plus a dataset
  card are written; only then is an older DIR (``--overwrite``) replaced (``datagen/output.py``).

Workers are processes with one PyBullet client each.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lvs import __version__
from lvs import features as F
from lvs.camera import check_resolution
from lvs.errors import UserError
from lvs.geometry import DEFAULT_MAX_STEPS, d_polar, range_class
from lvs.scenes import default_scene_ids, load_scene

from datagen.output import check_out, finish, prepare_work, quiet_libraries, shard_name

SPLIT_CODES = {"train": 0, "test": 1, "val": 2}
MAX_PAIR_TRIES = 200
MIN_ORACLE_STEPS = 3  # an object framed after one or two steps is no task (view goals, 0.5 m away, take >= 3 anyway)


@dataclass
class DatagenConfig:
    out: Path
    split: str
    episodes: int
    seed: int = 0
    resolution: int = 128
    workers: int = 1
    overwrite: bool = False
    shard_size: int = 10
    max_steps: int = DEFAULT_MAX_STEPS
    scenes: list[str] = field(default_factory=list)
    argv: list[str] = field(default_factory=list)
    goal: str = "view"  # view | object (a furniture crop, lvs.objects) | mixed (half object where there is furniture)
    crop_share: float | None = None  # mixed: this share of crop goals, each on a furnished scene (the env draws the scenes)
    backend: str = "local"  # local (process pool) | ray (Ray tasks, lvs.backend): the same data either way
    ray_address: str | None = None
    driver: str | None = None  # a controller (lvs eval's method syntax) that drives the recorded rollouts; the oracle labels each state
    driver_factory: str | None = None  # "module:function" building it from (method, resolution); set by the CLI layer

    def __post_init__(self):
        self.out = Path(self.out)
        if self.split not in SPLIT_CODES:
            raise UserError(f"unknown split {self.split!r}; use --split train, val or test")
        if self.episodes <= 0:
            raise UserError(f"--episodes must be a positive number of episodes, got {self.episodes}")
        try:
            check_resolution(self.resolution)
        except ValueError as e:
            raise UserError(f"--resolution: {e}") from None
        if self.workers < 1:
            raise UserError(f"--workers must be >= 1, got {self.workers}")
        if self.shard_size < 1:
            raise UserError(f"--shard-size must be >= 1, got {self.shard_size}")
        if not self.scenes:
            self.scenes = default_scene_ids(self.split)
        for sid in self.scenes:
            try:
                s = load_scene(sid)
            except ValueError as e:
                raise UserError(str(e)) from None
            if s.split != self.split:
                raise UserError(f"scene {sid} belongs to the {s.split} split, not {self.split}")
        from lvs.env import GOALS
        from lvs.objects import crop_share_problem, furniture

        if self.goal not in GOALS:
            raise UserError(f"unknown --goal {self.goal!r}; use view, object or mixed")
        bare = [sid for sid in self.scenes if not furniture(load_scene(sid))]
        if self.goal == "object" and bare:
            raise UserError(f"--goal object: scenes {', '.join(bare)} have no furniture (the nontextured family has none); "
                            "give --scene of textured scenes, or --goal mixed to give view goals there")
        if why := crop_share_problem(self.goal, self.crop_share, {sid: load_scene(sid) for sid in self.scenes}, cli=True):
            raise UserError(why)
        if self.driver is not None:
            self.make_driver()  # a bad method string fails here, before any episode

    def make_driver(self):
        """The ``--driver`` controller, built by ``driver_factory`` (the CLI passes lvs eval's
        method parser, so that datagen does not import the layers above it). Built once per process:
        the check in ``__post_init__`` and every shard a worker writes share it."""
        import importlib

        if not self.driver_factory:
            raise UserError("--driver needs a driver_factory ('module:function'); the lvs CLI sets it")
        key = (self.driver, self.resolution, self.driver_factory)
        if key not in _DRIVERS:
            mod, fn = self.driver_factory.split(":")
            _DRIVERS.clear()
            _DRIVERS[key] = getattr(importlib.import_module(mod), fn)(self.driver, self.resolution)
        return _DRIVERS[key]

    def identity(self) -> dict:
        """What defines the data: two runs with the same identity write the same episodes."""
        return {
            "split": self.split,
            "episodes": self.episodes,
            "seed": self.seed,
            "resolution": self.resolution,
            "shard_size": self.shard_size,
            "max_steps": self.max_steps,
            "scenes": list(self.scenes),
            "version": __version__,
            **({"goal": self.goal} if self.goal != "view" else {}),  # view datasets keep their older identity
            **({"crop_share": self.crop_share} if self.crop_share is not None else {}),
            **({"driver": self.driver} if self.driver is not None else {}),
        }

    @property
    def n_shards(self) -> int:
        return math.ceil(self.episodes / self.shard_size)

    def shard_range(self, k: int) -> range:
        return range(k * self.shard_size, min(self.episodes, (k + 1) * self.shard_size))

    @property
    def work(self) -> Path:
        return self.out.parent / f".{self.out.name}.lvs-work"


def episode_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODES[split], int(index)]))


# --------------------------------------------------------------------------- one episode


def _frame(cfg: DatagenConfig, obs: dict, info: dict, action: int, values, reward: float, done: bool, success: bool) -> dict:
    return {
        F.RGB: obs["rgb"],
        F.GOAL_RGB: obs["goal_rgb"],
        F.DEPTH: obs["depth"][..., None],
        F.GOAL_DEPTH: obs["goal_depth"][..., None],
        F.CORRESPONDENCE: obs["correspondence"].astype(np.float16),
        F.STATE: np.asarray(info["pose"], dtype=np.float32),
        F.GOAL_POSE: np.asarray(info["goal"], dtype=np.float32),
        F.ORACLE_VALUES: np.asarray(values, dtype=np.float32),
        F.ACTION: np.array([action], dtype=np.int64),
        F.REWARD: np.array([reward], dtype=np.float32),
        F.DONE: np.array([done], dtype=bool),
        F.SUCCESS: np.array([success], dtype=bool),
        **(F.goal_frame(info) if cfg.goal != "view" else {}),
    }


def generate_episode(env, oracle, cfg: DatagenConfig, index: int, driver=None):
    """Sample episode ``index`` (overlap and oracle checks) and return (episode, frames, rejections).
    With a ``driver``, the frames are those of the driver's rollout of the accepted pair instead of
    the oracle's: each still labelled with the oracle's action and values at that state (DAgger's
    data: the states a learned controller visits, the expert's labels)."""
    from lvs.rollout import run_episode

    rng = episode_rng(cfg.seed, cfg.split, index)
    # the scenes in turn; with --crop-share the env draws them (crops only on furnished scenes)
    scene = cfg.scenes[index % len(cfg.scenes)] if cfg.crop_share is None else None
    before = Counter(env.rejections)
    rejections: Counter = Counter()
    for _ in range(MAX_PAIR_TRIES):
        ep = env.sample_episode(rng, scene=scene)
        frames: list[dict] = []

        def on_step(obs, info, action, reward, terminated, truncated, next_info, controller):
            frames.append(_frame(cfg, obs, info, action, controller.explain().values, reward, terminated or truncated,
                                 next_info["success"]))

        rec = run_episode(env, oracle, ep, on_step)
        ok = rec.success if rec.object_success is None else rec.object_success  # object goals: the oracle must reach the object
        if ok and rec.steps >= MIN_ORACLE_STEPS:
            if driver is None:
                break
            driven = _driven_frames(env, oracle, driver, ep, cfg)
            if len(driven) >= 2:  # LeRobot's per-episode statistics need two frames
                frames = driven
                break
            rejections["driver_too_short"] += 1
            continue
        rejections["oracle_too_short" if ok else "oracle_collision" if rec.collision else "oracle_timeout"] += 1
    else:
        raise RuntimeError(f"episode {index}: no pair the oracle solves in {MAX_PAIR_TRIES} tries on {scene}")
    after = Counter(env.rejections)
    rejections.update({k: after[k] - before.get(k, 0) for k in after if k != "accepted"})
    rejections = Counter({k: v for k, v in rejections.items() if v})
    ep.oracle_steps = rec.steps
    ep.range = range_class(rec.steps)
    ep.d_init = d_polar(ep.start_pose, ep.goal_pose)
    return ep, frames, rejections


def _driven_frames(env, oracle, driver, ep, cfg: DatagenConfig) -> list[dict]:
    """The frames of ``driver``'s rollout of ``ep``; ``action`` and ``next.reward`` are the oracle's
    at each visited state (the reward its action would earn), ``driver.action`` what was done."""
    from lvs.controllers import Motion
    from lvs.geometry import reward_dist_minimize, step_pose
    from lvs.rollout import run_episode

    frames: list[dict] = []
    oracle.reset(ep)
    d_init = d_polar(ep.start_pose, ep.goal_pose)

    def on_step(obs, info, action, reward, terminated, truncated, next_info, controller):
        best = oracle.act(obs, info)
        pose, goal = info["pose"], info["goal"]
        r = reward_dist_minimize(d_polar(pose, goal), d_polar(step_pose(pose, best), goal), d_init)
        fr = _frame(cfg, obs, info, best, oracle.explain().values, r, terminated or truncated, next_info["success"])
        fr[F.DRIVER_ACTION] = np.array([-1 if isinstance(action, Motion) else int(action)], dtype=np.int64)
        frames.append(fr)

    run_episode(env, driver, ep, on_step)
    return frames


# --------------------------------------------------------------------------- shards


def write_shard(cfg: DatagenConfig, k: int, report=None) -> None:
    """Write shard ``k`` as its own finalized LeRobot dataset, atomically renamed when complete."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lvs.controllers import Oracle

    final = cfg.work / shard_name(k)
    tmp = cfg.work / (shard_name(k) + ".tmp")
    if final.exists():
        return
    shutil.rmtree(tmp, ignore_errors=True)
    env = _worker_env(cfg)
    oracle = Oracle()
    driver = None if cfg.driver is None else cfg.make_driver()
    ds = LeRobotDataset.create(
        repo_id=f"lvs/{cfg.split}-{shard_name(k)}",
        fps=F.FPS,
        features=F.dataset_features(cfg.resolution, objects=cfg.goal != "view", driven=cfg.driver is not None),
        root=tmp,
        robot_type="lvs-disc",
        use_videos=False,
        video_backend=F.VIDEO_BACKEND,
    )
    episodes, rejections = [], Counter()
    timing = {"start": time.time(), "simulate_s": 0.0, "write_s": 0.0, "frames": 0, "pid": os.getpid()}
    for i in cfg.shard_range(k):
        t0 = time.perf_counter()
        ep, frames, rej = generate_episode(env, oracle, cfg, i, driver)
        t1 = time.perf_counter()
        for fr in frames:
            ds.add_frame({**fr, "task": F.TASK})
        ds.save_episode()
        timing["simulate_s"] += t1 - t0
        timing["write_s"] += time.perf_counter() - t1
        timing["frames"] += len(frames)
        episodes.append({"episode_index": i, **ep.to_dict()})
        rejections.update(rej)
        if report is not None:
            report(i, len(frames), dict(rej))
    t1 = time.perf_counter()
    ds.finalize()
    timing["write_s"] += time.perf_counter() - t1
    timing["end"] = time.time()
    shard_meta = {"episodes": episodes, "rejections": rejections, "timing": timing}
    (tmp / "meta" / "lvs_shard.json").write_text(json.dumps(shard_meta))
    os.replace(tmp, final)


_ENV = None


def _worker_env(cfg: DatagenConfig):
    global _ENV
    from lvs.env import ServoNavEnv

    if _ENV is None or (_ENV.resolution, _ENV.goal_kind, _ENV.crop_share) != (cfg.resolution, cfg.goal, cfg.crop_share):
        _ENV = ServoNavEnv(scenes=cfg.scenes, resolution=cfg.resolution, max_steps=cfg.max_steps, goal=cfg.goal,
                           crop_share=cfg.crop_share)
    return _ENV


#: the driver controller of this process, keyed by (method, resolution, factory): see ``make_driver``
_DRIVERS: dict = {}


# --------------------------------------------------------------------------- run


def run(cfg: DatagenConfig) -> Path:
    from lvs.backend import check_backend, ray_session

    check_backend(cfg.backend, cfg.ray_address)
    with quiet_libraries(), (ray_session(cfg.ray_address, cfg.workers) if cfg.backend == "ray" else contextlib.nullcontext()):
        return _run(cfg)


def _run(cfg: DatagenConfig) -> Path:
    from tqdm import tqdm

    from datagen.parallel import run_shards

    mode = check_out(cfg)
    lock = prepare_work(cfg)
    try:
        pending = [k for k in range(cfg.n_shards) if not (cfg.work / shard_name(k)).exists()]
        done_eps = cfg.episodes - sum(len(cfg.shard_range(k)) for k in pending)
        bar = tqdm(total=cfg.episodes, initial=done_eps, desc=f"datagen {cfg.split}", unit="ep", file=sys.stderr,
                   dynamic_ncols=True, disable=False)
        stats = {"frames": 0, "rej": Counter(), "seen": set(), "t0": time.perf_counter()}

        def report(episode, n_frames, rej):
            if episode in stats["seen"]:  # a retried shard reports its episodes again
                return
            stats["seen"].add(episode)
            stats["frames"] += n_frames
            stats["rej"].update(rej)
            dt = max(time.perf_counter() - stats["t0"], 1e-9)
            tried = len(stats["seen"]) + sum(stats["rej"].values())
            bar.update(1)
            bar.set_postfix(fps=f"{stats['frames'] / dt:.0f}", rejected=f"{sum(stats['rej'].values()) / tried:.0%}")

        if pending:
            run_shards(cfg, pending, report)
        bar.close()
        return finish(cfg, mode)
    finally:
        lock.close()


