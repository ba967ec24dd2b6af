"""The output folder of ``lvs datagen``: what it may overwrite, the work folder beside it (its lock,
its arguments, its shards), the libraries' console output, and the final merge into DIR with
``meta/lvs.json`` and the dataset card."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from lvs import __version__
from lvs import features as F
from lvs.camera import CAMERA_HEIGHT
from lvs.dataset import GENERATOR
from lvs.errors import UserError
from lvs.geometry import ACTIONS, DEFAULT_MAX_STEPS
from lvs.scenes import ROBOT_RADIUS, default_scene_ids

if TYPE_CHECKING:
    from datagen.generate import DatagenConfig


def shard_name(k: int) -> str:
    return f"shard-{k:05d}"


def _is_lvs_dataset(d: Path) -> bool:
    try:
        return json.loads((d / "meta" / "lvs.json").read_text()).get("generator", {}).get("name") == GENERATOR
    except (OSError, ValueError, AttributeError):
        return False


def check_out(cfg: DatagenConfig) -> str:
    """Refuse outputs we must not touch; return 'new', 'resume' or 'overwrite'."""
    out = cfg.out
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder path for the dataset")
    if out.is_dir() and any(out.iterdir()):
        if not _is_lvs_dataset(out):
            raise UserError(
                f"--out {out} already holds other files (not an lvs dataset); choose a new or empty folder"
            )
        meta = json.loads((out / "meta" / "lvs.json").read_text())
        same = meta.get("generator", {}).get("identity") == cfg.identity()
        if not cfg.overwrite:
            what = "this dataset" if same else "an lvs dataset made with other arguments"
            raise UserError(f"--out {out} already holds {what} (complete); pass --overwrite to replace it")
        return "overwrite"
    return "new"


def prepare_work(cfg: DatagenConfig):
    work = cfg.work
    work.mkdir(parents=True, exist_ok=True)
    lock = open(work / "lock", "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise UserError(f"another lvs datagen is writing {cfg.out} (lock {work / 'lock'}); wait for it to finish") from None
    cfg_file = work / "config.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        if old != cfg.identity():
            if not cfg.overwrite:
                lock.close()
                raise UserError(
                    f"{work} holds a partial run of {cfg.out} with other arguments; rerun with the same "
                    "arguments to resume it, or pass --overwrite to start over"
                )
            for p in work.iterdir():
                if p.name != "lock":
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
    cfg_file.write_text(json.dumps(cfg.identity(), indent=1))
    return lock


@contextlib.contextmanager
def quiet_libraries():
    """LeRobot and HF datasets print a progress bar per episode and per merge step; keep only ours.
    Every process-wide setting changed here is restored on exit, so a stage that runs after datagen
    in the same process (the demo's pretrain and finetune) keeps its progress bars and logging:

    - tqdm is imported first, so it binds its ``TQDM_*`` environment defaults without the
      ``TQDM_DISABLE`` set below, which only the worker processes spawned meanwhile inherit;
    - LeRobot's merge bars (``lerobot.datasets.aggregate``) are silenced for the duration;
    - HF datasets' progress bars are disabled, and LeRobot's ``SuppressProgressBars`` (which
      re-enables them on exit, whatever they were) may not turn them back on meanwhile;
    - the root logger's level and HF datasets' progress bars are put back as they were.
    """
    import functools
    import logging
    import types

    import tqdm
    from lerobot.datasets import aggregate

    import datasets as hf  # Hugging Face datasets (LeRobot's dependency), not our datasets/ folder
    from datasets.utils import logging as hf_logging

    saved_env = os.environ.get("TQDM_DISABLE")
    root = logging.getLogger()
    saved_level = root.level
    hf_was_enabled = hf.is_progress_bar_enabled()
    saved_tqdm, saved_enable = aggregate.tqdm, hf_logging.enable_progress_bar
    os.environ["TQDM_DISABLE"] = "1"
    root.setLevel(logging.WARNING)
    hf.disable_progress_bars()
    aggregate.tqdm = types.SimpleNamespace(tqdm=functools.partial(tqdm.tqdm, disable=True))
    hf_logging.enable_progress_bar = lambda: None
    try:
        yield
    finally:
        aggregate.tqdm, hf_logging.enable_progress_bar = saved_tqdm, saved_enable
        if saved_env is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = saved_env
        root.setLevel(saved_level)
        if hf_was_enabled:
            hf.enable_progress_bars()


def finish(cfg: DatagenConfig, mode: str) -> Path:
    """Merge the shards into DIR (replacing an older one only now), with its lvs.json and card."""
    from datagen.card import write_card
    from datagen.merge import merge_shards
    from datagen.parallel import run_all

    shards = [cfg.work / shard_name(k) for k in range(cfg.n_shards)]
    merged = cfg.work / "merged"
    shutil.rmtree(merged, ignore_errors=True)
    t_merge = time.perf_counter()
    # LeRobot's aggregation with the data files re-indexed in parallel (datagen/merge.py); one
    # parquet file per shard, as aggregate_datasets(concatenate_data=False) writes
    merge_shards(shards, [f"lvs/{cfg.split}-{s.name}" for s in shards], f"lvs/{cfg.out.name}", merged, run_all(cfg))
    episodes, rejections, timings = [], Counter(), []
    for s in shards:
        meta = json.loads((s / "meta" / "lvs_shard.json").read_text())
        episodes.extend(meta["episodes"])
        rejections.update(meta["rejections"])
        timings.append(meta.get("timing", {}))
    from lvs.camera import renderer_intrinsics

    lvs_meta = {
        "intrinsics": renderer_intrinsics(cfg.resolution).to_dict(),
        "camera_height": CAMERA_HEIGHT,
        "robot_radius": ROBOT_RADIUS,
        "actions": ACTIONS,
        "split": cfg.split,
        "seed": cfg.seed,
        "scenes": list(cfg.scenes),
        "max_steps": cfg.max_steps,
        "resolution": cfg.resolution,
        "correspondence_dtype": F.CORRESPONDENCE_DTYPE,
        "goal": cfg.goal,
        "generator": {
            "name": GENERATOR,
            "version": __version__,
            "arguments": cfg.argv or _default_argv(cfg),
            "identity": cfg.identity(),
        },
        "rejections": dict(rejections),
        "merge_s": round(time.perf_counter() - t_merge, 2),
        "shard_timings": timings,
        "episodes": episodes,
    }
    (merged / "meta" / "lvs.json").write_text(json.dumps(lvs_meta, indent=1))
    write_card(merged, lvs_meta)
    out = cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    old = cfg.work / "old"
    if out.exists():
        if mode == "overwrite" or not any(out.iterdir()):
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
    os.replace(merged, out)
    shutil.rmtree(cfg.work, ignore_errors=True)
    return out


def _default_argv(cfg: DatagenConfig) -> list[str]:
    return ["lvs", "datagen", "--out", str(cfg.out), "--split", cfg.split, "--episodes", str(cfg.episodes),
            "--seed", str(cfg.seed), "--resolution", str(cfg.resolution), *(["--goal", cfg.goal] if cfg.goal != "view" else []),
            *([a for sid in cfg.scenes for a in ("--scene", sid)] if cfg.scenes != default_scene_ids(cfg.split) else []),
            *(["--max-steps", str(cfg.max_steps)] if cfg.max_steps != DEFAULT_MAX_STEPS else []),
            *(["--shard-size", str(cfg.shard_size)] if cfg.shard_size != 10 else [])]
