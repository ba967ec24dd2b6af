"""Eval benchmark of the backends: a 10-method table (the oracle and nine IBVS variants) on the same
test episodes, in this process and as Ray tasks with 2 workers; the results must be equal.

It also measures the machine's own ceiling for any 2-process backend: the same table run by two
plain ``lvs eval`` processes at once, without Ray. On a 2-core VM each process then runs ~11%
slower than alone (shared caches and memory bandwidth), so no scheduler can reach 2x there."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

METHODS = ["oracle", "ibvs", "ibvs-gt4-constdepth", "ibvs-gt4-noisydepth", "ibvs-gt4-nodepth", "ibvs-gtdense-gtdepth",
           "ibvs-sift-gtdepth", "ibvs-orb-gtdepth", "ibvs-akaze-gtdepth", "ibvs-sift-noisydepth"]


def _results(out: Path) -> str:
    res = json.loads((out / "results.json").read_text())
    for m in res["methods"].values():
        m.pop("seconds")
    return json.dumps(res, sort_keys=True)  # as text: NaN (a family without episodes) equals NaN


def _episode_seconds(out: Path) -> float:
    """Seconds the methods' episodes took inside their processes (start-up and plots excluded)."""
    return sum(m["seconds"] for m in json.loads((out / "results.json").read_text())["methods"].values())


def _two_at_once(test: Path, root: Path, episodes: int) -> float:
    """The slower of two local ``lvs eval`` processes of the whole table run side by side."""
    args = [a for m in METHODS for a in ("--method", m)]
    procs = [subprocess.Popen([sys.executable, "-m", "lvs.cli.app", "eval", "--dataset", str(test),
                               "--out", str(root / f"pair{k}"), "--episodes", str(episodes), *args], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for k in range(2)]
    if any(p.wait() for p in procs):
        raise RuntimeError("a side-by-side lvs eval failed")
    return max(_episode_seconds(root / f"pair{k}") for k in range(2))


def bench_eval_backends(episodes: int = 60, resolution: int = 128, workers: int = 2, dataset: Path | None = None,
                        repeats: int | None = None) -> dict:
    """Seconds of the whole table (wall clock, results and plots included): locally, and as Ray tasks
    starting their own instance and in a running session, on the first ``episodes`` of ``dataset``
    (a test split; by default one generated here). This VM's speed varies from minute to minute, so
    the local and the running-session runs are each repeated (twice up to 150 episodes, else once)
    and the fastest counts (as ``timeit`` does); every time is reported."""
    from datagen.generate import DatagenConfig, run as datagen
    from eval.runner import EvalConfig, run
    from lvs.backend import ray_session

    repeats = repeats or (2 if episodes <= 150 else 1)
    root = Path(tempfile.mkdtemp(prefix="lvs-bench-eval-"))
    try:
        if dataset is None:
            test = datagen(DatagenConfig(out=root / "test", split="test", episodes=episodes, seed=0, resolution=resolution,
                                         workers=workers))
        else:
            from lvs.dataset import load_episodes

            test, resolution = Path(dataset), load_episodes(Path(dataset)).resolution

        def timed(name: str, **kw) -> float:
            t0 = time.perf_counter()
            run(EvalConfig(dataset=test, out=root / name, methods=list(METHODS), episodes=episodes, overwrite=True, **kw))
            return time.perf_counter() - t0

        local = [timed("local") for _ in range(repeats)]
        ceiling = 2 * _episode_seconds(root / "local") / _two_at_once(test, root, episodes)
        cold = timed("ray-cold", backend="ray", workers=workers)  # starts (and stops) its own Ray instance
        with ray_session(None, workers):
            run(EvalConfig(dataset=test, out=root / "warmup", methods=["oracle"], episodes=2 * workers, backend="ray",
                           workers=workers))  # the workers' imports
            warm = [timed("ray-warm", backend="ray", workers=workers) for _ in range(repeats)]
        same = _results(root / "local") == _results(root / "ray-cold") == _results(root / "ray-warm")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {
        "methods": len(METHODS), "episodes": episodes, "dataset": str(dataset) if dataset else "generated (test split, seed 0)", "resolution": resolution, "ray_workers": workers,
        "local_s": round(min(local), 1),
        "ray_s_including_start": round(cold, 1),
        "ray_s_in_running_session": round(min(warm), 1),
        "speedup_including_start": round(min(local) / cold, 2),
        "speedup_in_running_session": round(min(local) / min(warm), 2),
        "local_s_each": [round(t, 1) for t in local],
        "ray_s_in_running_session_each": [round(t, 1) for t in warm],
        "results_equal": same,
        "two_process_ceiling": round(ceiling, 2),  # 2 x (one process alone / each of two side by side)
    }
