"""``lvs eval``: every controller on the same held-out episodes, through the one rollout loop.

The episodes are read from a ``--split test`` dataset's ``meta/lvs.json`` (scene, start, goal,
oracle steps, range class), so every method faces exactly the same starts and goals.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.methods import detector_of, detector_suffix, make_controller
from lvs.errors import UserError
from lvs.metrics import summarize
from lvs.rollout import run_episode

@dataclass
class EvalConfig:
    dataset: Path
    out: Path
    methods: list[str] = field(default_factory=lambda: ["oracle"])
    episodes: int | None = None
    seed: int = 0
    overwrite: bool = False
    suite: str | None = None
    video: int = 0  # record the first N episodes of every method as videos/<method>.mp4
    backend: str = "local"  # local (this process) | ray (chunks of one method's episodes as Ray tasks)
    ray_address: str | None = None
    workers: int = 1  # CPUs of the local Ray instance (--backend ray without --ray-address)
    compile: bool = False  # the servo networks through torch.compile (lvs.proc.COMPILE_ENV)

    def __post_init__(self):
        self.dataset, self.out = Path(self.dataset), Path(self.out)
        if self.suite:
            from eval.suites import expand

            self.methods = expand(self.suite, list(self.methods))
        if not self.methods:
            raise UserError("give at least one --method (see lvs eval --help)")
        if self.video < 0:
            raise UserError(f"--video must be 0 or more episodes, got {self.video}")
        if self.episodes is not None and self.episodes <= 0:
            raise UserError(f"--episodes must be positive, got {self.episodes}")
        if self.workers < 1:
            raise UserError(f"--workers must be >= 1, got {self.workers}")


def _check_out(cfg: EvalConfig) -> None:
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder for the results")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "results.json").exists():
            raise UserError(f"--out {out} holds other files; choose a new or empty folder")
        if not cfg.overwrite:
            raise UserError(f"--out {out} holds earlier results; pass --overwrite to replace them or choose a new folder")


def run(cfg: EvalConfig) -> dict:
    """Evaluate every method; write the outputs; return the results dict. With ``cfg.compile``
    every servo network made for it (here and in Ray workers) runs through torch.compile."""
    from lvs.proc import COMPILE_ENV

    before = os.environ.get(COMPILE_ENV)
    if cfg.compile:
        os.environ[COMPILE_ENV] = "1"
    try:
        return _run(cfg)
    finally:
        if before is None:
            os.environ.pop(COMPILE_ENV, None)
        else:
            os.environ[COMPILE_ENV] = before


def _run(cfg: EvalConfig) -> dict:
    from lvs.backend import check_backend

    check_backend(cfg.backend, cfg.ray_address)
    if cfg.suite == "corr" and cfg.backend != "local":
        raise UserError("--suite corr scores frames in one process; drop --backend ray")
    if cfg.suite == "corr":
        from eval.corrsuite import run as run_corr

        return run_corr(cfg)
    import torch
    from tqdm import tqdm

    from lvs.dataset import dataset_id, load_episodes
    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from train.policy import PolicyController

    eset = load_episodes(cfg.dataset, cfg.episodes)
    res, episodes = eset.resolution, eset.episodes
    if cfg.suite == "detector" and not any(e.extra.get("goal_object") is not None for e in episodes):
        raise UserError(f"--suite detector perturbs object crops, and {cfg.dataset} has none; give a `lvs datagen --goal object` dataset")
    if eset.split != "test":
        print(f"lvs: warning: {cfg.dataset} is a {eset.split} split, not the test split: its scores are not the held-out benchmark", file=sys.stderr)
    noise = [detector_of(m) for m in cfg.methods]
    controllers = [make_controller(m, res, cfg.seed) for m, _ in noise]  # validate all before any work
    names = []
    for m, c, (_, det) in zip(cfg.methods, controllers, noise):
        n = c.name + detector_suffix(det) if isinstance(c, PolicyController) else m
        names.append(n if n not in names else f"{n}#{len(names)}")
    _check_out(cfg)
    results = {"methods": {}, "split": eset.split, "seed": cfg.seed, "dataset": str(cfg.dataset),
               "dataset_id": dataset_id(cfg.dataset), "resolution": res, "episodes": len(episodes), "suite": cfg.suite,
               "compile": cfg.compile}
    jobs = [(m, n, det) for m, n, (_, det) in zip(cfg.methods, names, noise)]
    tmp_videos = cfg.out.parent / f".{cfg.out.name}.videos-tmp"  # beside --out (which may hold old results until the end)
    if cfg.backend == "ray":
        from eval.parallel import run_ray

        scored = run_ray(cfg, jobs, len(episodes), tmp_videos)
    else:
        threads = use_servo_threads()  # what a robot's servo loop runs: batch-1 inference, one step at a time
        env = ServoNavEnv(scenes=eset.scenes, resolution=res, max_steps=eset.max_steps)
        scored = {}
        try:
            for (method, name, det), ctrl in zip(jobs, controllers):
                bar = tqdm(total=len(episodes), desc=f"eval {name}", unit="ep", file=sys.stderr, dynamic_ncols=True)
                t0 = time.perf_counter()
                recs, rows, video = score_episodes(env, ctrl, name, det, episodes, range(len(episodes)), cfg.video,
                                                   tmp_videos, on_episode=lambda *_: bar.update(1))
                bar.close()
                scored[name] = (recs, rows, video, time.perf_counter() - t0)
        finally:
            env.close()
            torch.set_num_threads(threads)  # a caller that trains next (the demo) gets its threads back
    rows, records_by, videos = [], {}, {}
    for (method, name, _), ctrl in zip(jobs, controllers):
        recs, method_rows, video, seconds = scored[name]
        rows += method_rows
        summary = summarize(recs)
        if isinstance(ctrl, PolicyController):
            summary["model"] = ctrl.cfg.name
        summary["seconds"] = round(seconds, 1)
        summary["method"] = method
        results["methods"][name] = summary
        records_by[name] = recs
        if video:
            videos[name] = f"videos/{video}"
    if cfg.out.exists() and cfg.overwrite:
        shutil.rmtree(cfg.out)
    cfg.out.mkdir(parents=True, exist_ok=True)
    if videos:
        (cfg.out / "videos").mkdir(exist_ok=True)
        for name, rel in videos.items():
            src = tmp_videos / Path(rel).name
            if src.exists():
                os.replace(src, cfg.out / rel)
                results["methods"][name]["video"] = rel
    shutil.rmtree(tmp_videos, ignore_errors=True)
    (cfg.out / "results.json").write_text(json.dumps(results, indent=1))
    with open(cfg.out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    md = markdown_table(results)
    if cfg.suite:
        from eval.suites import report

        md += f"\n### {cfg.suite} (paper beside ours)\n\n" + report(cfg.suite, results, dict(zip(cfg.methods, names)), cfg.out)
    (cfg.out / "results.md").write_text(md)
    _plots(cfg.out, results, records_by, episodes)
    return results


def score_episodes(env, ctrl, name: str, det: tuple[float, float], episodes: list, indices, n_video: int, video_dir: Path,
                   on_episode=None) -> tuple[list, list, str | None]:
    """Run ``ctrl`` on ``episodes[i]`` for ``i in indices`` (object goals: detector noise ``det``, see ``detector_of``);
    the first ``n_video`` episodes are also recorded to ``video_dir``. Returns the records, the
    episodes.csv rows and the video's file name (or None). Used by both backends."""
    env.box_noise, env.box_part = det
    recorder, video = None, None
    if n_video and any(i < n_video for i in indices):
        from eval.video import EpisodeRecorder

        video = f"{name.replace('/', '_')}.mp4"
        recorder = EpisodeRecorder(video_dir / video)
    recs, rows = [], []
    for i in indices:
        ep = episodes[i]
        hook = None
        if recorder is not None and i < n_video:
            recorder.caption = f"{name}  episode {i} ({ep.scene}, {ep.range})"
            hook = recorder.on_step
        rec = run_episode(env, ctrl, ep, on_step=hook)
        if hook is not None:
            recorder.end_episode()
        recs.append(rec)
        rows.append({"method": name, "episode": i, "scene": ep.scene, "range": ep.range, "success": int(rec.success),
                     "collision": int(rec.collision), "stopped": int(rec.stopped), "steps": rec.steps,
                     "oracle_steps": ep.oracle_steps, "final_position_error_m": round(rec.final_position_error_m, 4),
                     "final_heading_error_rad": round(rec.final_heading_error_rad, 4),
                     "path_length_m": round(rec.path_length, 3),
                     "object_success": "" if rec.object_success is None else int(rec.object_success)})
        if on_episode is not None:
            on_episode(name, i)
    if recorder is not None and recorder.close() is None:
        video = None
    return recs, rows, video


def markdown_table(results: dict) -> str:
    objects = any("object_success_rate" in m for m in results["methods"].values())  # object-goal episodes: one more column
    lines = ["| method | success | short | long | SPL | final pos. err [m] | collisions | episodes |" + (" object reached |" if objects else ""),
             "|---|---|---|---|---|---|---|---|" + ("---|" if objects else "")]

    def pct(x, ci=None):
        if x != x:
            return "–"
        s = f"{100 * x:.1f}%"
        return s + (f" [{100 * ci[0]:.0f}–{100 * ci[1]:.0f}]" if ci else "")

    for name, m in results["methods"].items():
        lines.append(f"| {name} | {pct(m['success_rate'], m['success_rate_ci95'])} | {pct(m['success_rate_short'])} | "
                     f"{pct(m['success_rate_long'])} | {m['spl']:.3f} | {m['final_position_error_m']:.2f} | "
                     f"{m['collisions']} | {m['episodes']} |"
                     + (f" {pct(m['object_success_rate'], m['object_success_rate_ci95'])} of {m['object_episodes']} |"
                        if "object_success_rate" in m else " – |" if objects else ""))
    return "\n".join(lines) + "\n"


def _plots(out: Path, results: dict, records_by: dict, episodes: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["methods"])
    fig, ax = plt.subplots(figsize=(max(5, 1.3 * len(names)), 3.6))
    x = np.arange(len(names))
    for k, (key, lab) in enumerate((("success_rate", "overall"), ("success_rate_short", "short"), ("success_rate_long", "long"))):
        vals = [results["methods"][n][key] for n in names]
        ax.bar(x + (k - 1) * 0.27, [0 if v != v else v for v in vals], 0.27, label=lab)
    ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=90)
    plt.close(fig)

    # top-down trajectories of the first few episodes, every method
    from lvs.scenes import OCC_RESOLUTION, load_scene

    k = min(4, len(episodes))
    fig, axes = plt.subplots(1, k, figsize=(4 * k, 4), squeeze=False)
    for j in range(k):
        ep = episodes[j]
        a = axes[0, j]
        sc = load_scene(ep.scene)
        occ = sc.occupancy
        a.imshow(~occ, cmap="gray", origin="lower", extent=(0, occ.shape[1] * OCC_RESOLUTION, 0, occ.shape[0] * OCC_RESOLUTION))
        for n in names:
            p = np.array(records_by[n][j].poses)
            a.plot(p[:, 0], p[:, 1], "-", lw=1.5, label=n)
        a.plot(*ep.start_pose[:2], "ko")
        a.plot(*ep.goal_pose[:2], "r*", ms=12)
        xs = [ep.start_pose[0], ep.goal_pose[0]]
        ys = [ep.start_pose[1], ep.goal_pose[1]]
        a.set_xlim(min(xs) - 1.5, max(xs) + 1.5)
        a.set_ylim(min(ys) - 1.5, max(ys) + 1.5)
        a.set_title(f"{ep.scene} ({ep.range})", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=80)
    plt.close(fig)
