"""``lvs eval --backend ray``: every method's episodes cut into chunks, each chunk a Ray task with
one CPU (retried if its worker dies). A task builds the env and the controller in its worker
(kept for the worker's next chunks and, within one Ray session, for later runs on the same dataset)
and runs its episodes through the same ``score_episodes`` as the local backend. Every controller's randomness is seeded per episode, so the outcomes are the
same as the local run's, whatever the chunking or the number of workers."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

CHUNK = 25  # episodes per task at most: small enough to balance a few methods over many workers
CHUNKS_PER_WORKER = 2  # and at least this many tasks per method and worker

_CACHE: dict = {}


def _chunk_task(dataset: str, data_id: str, method: str, name: str, det: tuple[float, float], seed: int,
                indices: list[int], n_video: int, video_dir: str, progress, token: str):
    from eval.methods import make_controller
    from eval.runner import score_episodes
    from lvs.backend import Reporter, enter_task
    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv

    from lvs.proc import MIRROR_THREAD_ENV

    enter_task(token)
    os.environ[MIRROR_THREAD_ENV] = "0"  # a worker per core: a mirrored estimate's two passes run one after the other
    t0 = time.perf_counter()
    key = (dataset, data_id)  # the dataset's hash: a dataset rewritten at the same path is loaded afresh
    if _CACHE.get("key") != key:  # one env per worker process and dataset, kept for the session's later runs
        if "env" in _CACHE:
            _CACHE["env"].close()
        eset = load_episodes(Path(dataset))  # all of them: the driver's indices select
        _CACHE.update(key=key, eset=eset, ctrls={},
                      env=ServoNavEnv(scenes=eset.scenes, resolution=eset.resolution, max_steps=eset.max_steps))
    eset, env = _CACHE["eset"], _CACHE["env"]
    ctrl = _CACHE["ctrls"].get((method, seed)) or make_controller(method, eset.resolution, seed)
    _CACHE["ctrls"][(method, seed)] = ctrl
    report = Reporter(progress)
    recs, rows, video = score_episodes(env, ctrl, name, det, eset.episodes, indices, n_video, Path(video_dir),
                                       on_episode=report)
    report.flush()
    return recs, rows, video, time.perf_counter() - t0


def run_ray(cfg, jobs: list[tuple[str, str, float]], n: int, video_dir: Path) -> dict:
    """``jobs``: (method, name, detector noise (box, part)). Returns name -> (records, rows, video, seconds)."""
    import ray
    from tqdm import tqdm

    from lvs.backend import TASK_RETRIES, Progress, drop_token, gather, ray_session, visibility_token
    from lvs.dataset import dataset_id

    size = max(cfg.video, min(CHUNK, math.ceil(n / (CHUNKS_PER_WORKER * cfg.workers))))  # the videos come from the first chunk
    chunks = [list(range(a, min(n, a + size))) for a in range(0, n, size)]
    folder = video_dir.parent
    with ray_session(cfg.ray_address, cfg.workers):
        token = visibility_token(folder)
        progress = ray.remote(num_cpus=0)(Progress).remote()
        task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_chunk_task)
        if cfg.compile:  # the workers' estimators compile too (lvs eval --compile)
            from lvs.proc import COMPILE_ENV

            task = task.options(runtime_env={"env_vars": {COMPILE_ENV: "1"}})
        bar = tqdm(total=n * len(jobs), desc=f"eval {len(jobs)} methods on ray", unit="ep", file=sys.stderr,
                   dynamic_ncols=True)
        seen = set()

        def report(name, i):
            if (name, i) not in seen:  # a retried chunk reports its episodes again
                seen.add((name, i))
                bar.update(1)

        data_id = dataset_id(cfg.dataset)
        refs = [task.remote(str(cfg.dataset), data_id, method, name, det, cfg.seed, idx, cfg.video,
                            str(video_dir), progress, token) for method, name, det in jobs for idx in chunks]
        try:
            out = gather(refs, progress, report, folder)
        finally:
            drop_token(token)
            ray.kill(progress)
            bar.close()
    scored, k = {}, 0
    for _, name, _ in jobs:
        parts = out[k:k + len(chunks)]
        k += len(chunks)
        scored[name] = ([r for p in parts for r in p[0]], [r for p in parts for r in p[1]],
                        next((p[2] for p in parts if p[2]), None), sum(p[3] for p in parts))
    return scored
