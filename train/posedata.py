"""The pose regressor's training data (``train.posetrain``): pooled estimator maps with exact labels.

- ``first_frames``: the first frames of fresh start/goal pairs of a split, from the env's own
  sampler (the paper's rules and the 16 x 16 overlap check), the estimator's map of each pooled to
  32 x 32 (``train.pose.pooled``, float16) and the exact ``(alpha, psi, rho)`` of the goal. Cached
  in ``$LVS_CACHE/pose-pairs/``, keyed by the split, count, seed and the estimator's weights, so
  every training seed of one setting reads the same pairs. Written in chunks of ``chunk`` pairs
  with the sampler's state after each: an interrupted run resumes where it stopped and gives the
  pairs an uninterrupted run gives.
- ``visited_states``: DAgger. Drive a regressor's controller on fresh episodes of a split and keep
  every state it visits, labelled with the exact pose of the goal from there. The oracle's
  dataset frames never show the states a servo that misreads the map drives into; these do.

Trained on the datasets' oracle frames instead, the regressor learnt the oracle's prior and could
not read first-frame bearings (its slope against the true bearing was 0.08): first frames span the
poses evenly; a rollout's later frames mostly face the goal.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np

from lvs.cache import build_chunked, cache_dir, locked, save_npz

CHUNK = 500
PAIRS_VERSION = 1


def estimator_key(corr: Path) -> str:
    h = hashlib.sha1(f"pose-pairs v{PAIRS_VERSION}".encode())
    for name in ("model.safetensors", "config.json"):
        p = Path(corr) / name
        h.update(p.read_bytes() if p.exists() else b"")
    return h.hexdigest()[:16]


def first_frames(split: str, n: int, seed: int, corr: Path, resolution: int, desc: str | None = None, chunk: int = CHUNK,
                 inputs: str = "map") -> Path:
    """``$LVS_CACHE/pose-pairs/<split>-<n>-s<seed>-<estimator>[-<inputs>].npz`` with ``x`` (N, C, 32,
    32) float16 (``train.pose.features``) and ``pose`` (N, 3) float32; built (resumably, under a
    lock) when missing."""
    kind = "" if inputs == "map" else f"-{inputs}"  # the chunk size does not change the pairs
    path = cache_dir() / "pose-pairs" / f"{split}-{n}-s{seed}-{estimator_key(corr)}{kind}.npz"
    if path.exists():
        return path
    with locked(path):  # several seeds started together: one builds, the others wait
        if not path.exists():
            _build(path, split, n, seed, corr, resolution, desc, chunk, inputs)
    return path


def _build(path: Path, split: str, n: int, seed: int, corr: Path, resolution: int, desc: str | None, chunk: int, inputs: str) -> None:
    import torch
    from tqdm import tqdm

    from lvs.estimator import Estimator
    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from train.pose import features, pose_targets

    rng = np.random.default_rng(seed)
    threads = use_servo_threads()  # one pair at a time beside the renderer: a second thread does not pay
    env = ServoNavEnv(scenes=split, resolution=resolution)
    est = Estimator(Path(corr), resolution, what="--corr")
    bar = tqdm(total=n, desc=desc or f"pose pairs ({split})", unit="pair", file=sys.stderr, dynamic_ncols=True)

    def make(k: int) -> dict:
        maps, poses = [], []
        for _ in range(k):
            ep = env.sample_episode(rng)
            obs, _ = env.reset(options={"episode": ep})
            maps.append(features(est, obs["rgb"], obs["goal_rgb"], inputs)[1].half().numpy())
            poses.append(pose_targets(ep.start_pose, ep.goal_pose))
            bar.update(1)
        return {"x": np.stack(maps), "pose": np.array(poses, np.float32)}

    try:
        build_chunked(path, n, chunk, rng, make, bar)
    finally:
        bar.close()
        env.close()
        torch.set_num_threads(threads)


def visited_states(controller, split: str, episodes: int, seed: int | list[int], out: Path, desc: str = "dagger") -> dict:
    """Drive ``controller`` (a ``train.poseservo.PoseController``) on ``episodes`` fresh episodes of
    ``split``; write every state it acted in, what the regressor read there and the goal's exact pose from there,
    to ``out`` (npz, atomically). Returns the rollouts' success rate and the state count."""
    import torch
    from tqdm import tqdm

    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from lvs.rollout import run_episode
    from train.pose import pose_targets

    threads = use_servo_threads()
    env = ServoNavEnv(scenes=split, resolution=controller.resolution)
    rng = np.random.default_rng(seed)
    X, P, ok = [], [], []

    def keep(obs, info, action, reward, term, trunc, ninfo, c):
        X.append(c.last_input.half().numpy())
        P.append(pose_targets(info["pose"], info["goal"]))

    try:
        for _ in tqdm(range(episodes), desc=desc, unit="episode", file=sys.stderr, dynamic_ncols=True):
            ok.append(run_episode(env, controller, env.sample_episode(rng), on_step=keep).success)
    finally:
        env.close()
        torch.set_num_threads(threads)
    save_npz(Path(out), x=np.stack(X), pose=np.array(P, np.float32))
    return {"rollout_success": float(np.mean(ok)), "states": len(X)}
