"""Where datagen's shards (and the merge's file copies) run: this process, a local process pool, or
Ray tasks (``--backend ray``, see :mod:`lvs.backend`).

Every shard is written to ``WORK/shard-K.tmp`` and renamed to ``WORK/shard-K`` when complete, so a
unit run twice (a Ray retry after its worker died, or a resumed run) writes the same shard again
and nothing is lost or doubled. Progress comes back per episode as ``(episode, frames,
rejections)``; the driver counts each episode once, whichever attempt reported it.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import Callable

from datagen.generate import DatagenConfig, write_shard
from datagen.output import quiet_libraries, shard_name
from lvs.proc import die_with_parent

_QUEUE = None
_QUIET = False


def _quiet_process() -> None:
    global _QUIET
    if not _QUIET:
        quiet_libraries().__enter__()  # a worker process of its own: quiet for its whole life
        _QUIET = True


def _cfg_dict(cfg: DatagenConfig) -> dict:
    d = asdict(cfg)
    d["out"] = str(cfg.out)
    return d


def run_shards(cfg: DatagenConfig, pending: list[int], report: Callable) -> None:
    if cfg.backend == "ray":
        _run_ray(cfg, pending, report)
    elif cfg.workers == 1 or len(pending) == 1:
        for k in pending:
            write_shard(cfg, k, report)
    else:
        _run_pool(cfg, pending, report)


def run_all(cfg: DatagenConfig) -> Callable[[Callable, list[tuple]], None]:
    """A ``run_all(fn, arg_tuples)`` on the configured backend (for the merge's file copies)."""
    def local(fn, jobs):
        # threads: the copies are parquet decoding and encoding, which pyarrow runs without the GIL,
        # and a thread pool costs nothing to start (a process pool's imports cost seconds)
        with ThreadPoolExecutor(cfg.workers) as pool:
            for _ in pool.map(lambda a: fn(*a), jobs):
                pass

    def on_ray(fn, jobs):
        import ray

        from lvs.backend import TASK_RETRIES

        task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(fn)
        ray.get([task.remote(*a) for a in jobs])

    return on_ray if cfg.backend == "ray" else local


# --------------------------------------------------------------------------- local process pool


def _init_worker(q) -> None:
    global _QUEUE
    die_with_parent()
    _quiet_process()
    _QUEUE = q


def _pool_task(args) -> int:
    cfg_dict, k = args
    write_shard(DatagenConfig(**cfg_dict), k, report=lambda *msg: _QUEUE.put(msg))
    return k


def _run_pool(cfg: DatagenConfig, pending: list[int], report) -> None:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ctx.Pool(min(cfg.workers, len(pending)), initializer=_init_worker, initargs=(q,))
    try:
        res = pool.map_async(_pool_task, [(_cfg_dict(cfg), k) for k in pending], chunksize=1)
        while True:
            try:
                report(*q.get(timeout=0.2))
            except queue.Empty:
                if res.ready():
                    break
        while not q.empty():
            report(*q.get())
        res.get()  # re-raises a worker's exception
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    q.close()
    q.join_thread()


# --------------------------------------------------------------------------- Ray tasks


def _ray_shard_task(cfg_dict: dict, k: int, progress, token: str) -> int:
    from lvs.backend import Reporter, enter_task

    enter_task(token)
    _quiet_process()
    cfg = DatagenConfig(**cfg_dict)
    report = Reporter(progress)
    write_shard(cfg, k, report=report)
    report.flush()
    return k


def _run_ray(cfg: DatagenConfig, pending: list[int], report) -> None:
    import ray

    from lvs.backend import TASK_RETRIES, Progress, drop_token, gather, not_shared_error, visibility_token

    token = visibility_token(cfg.work)
    progress = ray.remote(num_cpus=0)(Progress).remote()
    task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_ray_shard_task)
    try:
        gather([task.remote(_cfg_dict(cfg), k, progress, token) for k in pending], progress, report, cfg.out)
    finally:
        drop_token(token)
        ray.kill(progress)
    missing = [k for k in pending if not (cfg.work / shard_name(k)).exists()]
    if missing:  # written on a node whose folder is not the driver's
        raise not_shared_error(cfg.out)
