"""Datagen benchmark: frames/s per worker against bare render fps, 2-worker scaling, oracle success
rate and bytes per frame, from real runs of ``datagen.generate.run`` into a temporary folder."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

from datagen.generate import DatagenConfig, run


def _du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _one(root: Path, name: str, episodes: int, workers: int, resolution: int, seed: int, backend: str = "local",
         shard_size: int | None = None) -> dict:
    out = root / name
    t0 = time.perf_counter()
    run(DatagenConfig(out=out, split="train", episodes=episodes, seed=seed, resolution=resolution, backend=backend,
                      workers=workers, shard_size=shard_size or max(1, episodes // max(workers, 2))))
    wall = time.perf_counter() - t0
    meta = json.loads((out / "meta" / "lvs.json").read_text())
    tim = meta["shard_timings"]
    frames = sum(t["frames"] for t in tim)
    span = max(t["end"] for t in tim) - min(t["start"] for t in tim)
    sim = sum(t["simulate_s"] for t in tim)
    wr = sum(t["write_s"] for t in tim)
    rej = meta["rejections"]
    oracle_fail = rej.get("oracle_timeout", 0) + rej.get("oracle_collision", 0)
    return {
        "frames": frames,
        "frames_per_s": round(frames / span, 1),  # generation span, without process start-up and merge
        "frames_per_s_per_worker": round(frames / span / workers, 1),
        "simulate_ms_per_frame": round(sim / frames * 1e3, 2),
        "lerobot_write_ms_per_frame": round(wr / frames * 1e3, 2),
        "merge_s": meta["merge_s"],
        "wall_s": round(wall, 1),
        "bytes_per_frame": int(_du(out) / frames),
        "oracle_success_rate": round(len(meta["episodes"]) / (len(meta["episodes"]) + oracle_fail), 4),
    }


def bench_datagen(episodes: int = 16, resolution: int = 128, seed: int = 0, then=None) -> dict:
    """``then(dataset_dir)``, if given, runs on the 2-worker dataset before the folder is removed."""
    from lvs.bench import bench_world

    root = Path(tempfile.mkdtemp(prefix="lvs-bench-dg-"))
    after = None
    try:
        _one(root, "warmup", 2, 1, resolution, seed + 99)  # imports, texture cache
        one = _one(root, "w1", episodes, 1, resolution, seed)
        two = _one(root, "w2", 2 * episodes, 2, resolution, seed + 1)
        render = bench_world(resolutions=(resolution,), seconds=1.5)[f"render_fps_{resolution}"]
        if then is not None:
            after = then(root / "w2")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    res = {
        "resolution": resolution,
        "bare_render_fps": render,
        "one_worker": one,
        "two_workers": two,
        "per_worker_over_render": round(one["frames_per_s_per_worker"] / render, 3),
        "two_over_one": round(two["frames_per_s"] / one["frames_per_s"], 3),
    }
    return res if then is None else (res, after)


def bench_datagen_backends(episodes: int = 16, resolution: int = 128, seed: int = 0) -> dict:
    """Frames/s of the local pool (2 workers) beside Ray with 1 and 2 workers (one CPU each), over the
    generation span (without process or Ray start-up, and without the merge), in one run; the same
    shards (4 episodes each) everywhere."""
    root = Path(tempfile.mkdtemp(prefix="lvs-bench-ray-"))
    try:
        _one(root, "warmup", 2, 1, resolution, seed + 99)  # imports, texture cache
        runs = {
            "local_1_worker": _one(root, "l1", episodes, 1, resolution, seed, shard_size=4),
            "local_pool_2_workers": _one(root, "l2", 2 * episodes, 2, resolution, seed + 1, shard_size=4),
            "ray_1_worker": _one(root, "r1", episodes, 1, resolution, seed, "ray", shard_size=4),
            "ray_2_workers": _one(root, "r2", 2 * episodes, 2, resolution, seed + 1, "ray", shard_size=4),
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)
    fps = {k: v["frames_per_s"] for k, v in runs.items()}
    return {
        "resolution": resolution,
        **runs,
        "ray_2_over_local_pool_2": round(fps["ray_2_workers"] / fps["local_pool_2_workers"], 3),
        "ray_2_over_ray_1": round(fps["ray_2_workers"] / fps["ray_1_worker"], 3),
        "local_2_over_local_1": round(fps["local_pool_2_workers"] / fps["local_1_worker"], 3),
    }
