"""Merging the shards into one LeRobot dataset: LeRobot's own aggregation, with a data step that scales.

LeRobot's ``aggregate_datasets`` (lerobot 0.6.1) spends almost all of its time in ``aggregate_data``:
for a dataset with image features it reads each source file through Hugging Face ``datasets``
(which first converts it into an Arrow cache file), turns it into a pandas frame of Python
objects (our 128 x 128 x 3 correspondence maps become nested lists), adds the episode / frame
offsets, and rebuilds and re-embeds the whole table to write it. Only three integer columns
change: ``episode_index``, ``index`` and ``task_index``.

Reading each source's metadata costs as much again: ``LeRobotDatasetMetadata`` loads the
episode table through HF ``datasets`` too (an Arrow cache build, then feature inference over
hundreds of per-episode statistics columns), ~1.5 s per shard. Here that table is read by pandas.

The data step rewrites just those columns at the Arrow level, with every other column
carried over as stored, and writes each file with LeRobot's own one-row-group-per-episode
writer. The files are independent once the offsets are known (from each shard's
``meta/info.json``), so they are rewritten in parallel: a local process pool or Ray tasks.
Everything else (metadata, episode table, tasks, info, statistics) is LeRobot's code, called in
the order ``aggregate_datasets`` calls it. ``tests/test_datagen.py`` checks the result against
``aggregate_datasets`` itself.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable


def reindex_file(src: str, dst: str, episode_offset: int, frame_offset: int, task_map: list[int]) -> None:
    """Copy one data file, shifting episode and frame indices and mapping task indices."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from lerobot.datasets.io_utils import write_table_one_row_group_per_episode

    t = pq.read_table(src)

    def put(name: str, values) -> None:
        nonlocal t
        i = t.schema.get_field_index(name)
        t = t.set_column(i, t.schema.field(i), values)

    put("episode_index", pc.add(t["episode_index"], pa.scalar(episode_offset, t["episode_index"].type)))
    put("index", pc.add(t["index"], pa.scalar(frame_offset, t["index"].type)))
    tasks = np.asarray(task_map, dtype=np.int64)[t["task_index"].to_numpy()]
    put("task_index", pa.array(tasks, type=t["task_index"].type))
    # HF datasets stamps a per-process cache fingerprint into the schema; a fingerprint of the file's
    # place in the merged dataset makes the bytes the same whichever process wrote the shard
    meta = dict(t.schema.metadata or {})
    if b"huggingface" in meta:
        hf = json.loads(meta[b"huggingface"])
        hf["fingerprint"] = hashlib.sha1(f"{episode_offset}:{frame_offset}:{t.num_rows}".encode()).hexdigest()[:16]
        meta[b"huggingface"] = json.dumps(hf).encode()
        t = t.replace_schema_metadata(meta)
    out = Path(dst)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    write_table_one_row_group_per_episode(t, tmp)
    tmp.replace(out)


def _shard_metadata(repo_id: str, root: Path):
    """LeRobot's metadata of one shard, its episode table read by pandas (columns are what the
    aggregation reads of it)."""
    import pandas as pd
    from lerobot.datasets import dataset_metadata as dm

    class ShardMetadata(dm.LeRobotDatasetMetadata):
        def _load_metadata(self):
            self.info = dm.load_info(self.root)
            dm.check_version_compatibility(self.repo_id, self._version, dm.CODEBASE_VERSION)
            self.tasks = dm.load_tasks(self.root)
            files = sorted((self.root / "meta" / "episodes").rglob("*.parquet"))
            self.episodes = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
            self.stats = dm.load_stats(self.root)

    return ShardMetadata(repo_id, root=root)


def merge_shards(roots: list[Path], repo_ids: list[str], aggr_repo_id: str, aggr_root: Path,
                 run_all: Callable[[Callable, list[tuple]], None]) -> None:
    """Merge LeRobot datasets ``roots`` (in order) into ``aggr_root``, as ``aggregate_datasets(...,
    concatenate_data=False)`` does: one data file per source file. ``run_all(fn, arg_tuples)``
    calls ``fn(*args)`` for every tuple, in any order and in parallel if it can."""
    import pandas as pd
    from lerobot.datasets.aggregate import (aggregate_metadata, finalize_aggregation, merge_video_feature_info_for_aggregate,
                                            update_meta_data, validate_all_metadata)
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.utils import (DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_DATA_PATH,
                                        DEFAULT_EPISODES_PATH, update_chunk_file_indices)

    # absolute paths: the copies may run as Ray tasks, whose working directory is not the driver's
    roots, aggr_root = [Path(r).resolve() for r in roots], Path(aggr_root).resolve()
    metas = [_shard_metadata(r, root) for r, root in zip(repo_ids, roots, strict=True)]
    fps, robot_type, _ = validate_all_metadata(metas)
    features = merge_video_feature_info_for_aggregate(metas)
    if any(f["dtype"] == "video" for f in features.values()):
        raise ValueError("merge_shards copies parquet data only; video features need LeRobot's aggregate_datasets")
    dst = LeRobotDatasetMetadata.create(repo_id=aggr_repo_id, fps=fps, robot_type=robot_type, features=features,
                                        root=aggr_root, use_videos=False, chunks_size=DEFAULT_CHUNK_SIZE)
    names = pd.concat([m.tasks for m in metas]).index.unique()
    dst.tasks = pd.DataFrame({"task_index": range(len(names))}, index=pd.Index(names, name="task"))
    dst.episodes = {}

    # plan: the destination file of every source file, and the offsets its rows get
    jobs, plans = [], []
    idx = {"chunk": 0, "file": 0}
    episodes = frames = 0
    for m in metas:
        task_map = [int(dst.tasks.loc[name, "task_index"]) for name in m.tasks.index]
        mapping = {}
        for c, f in sorted({(int(c), int(f)) for c, f in zip(m.episodes["data/chunk_index"], m.episodes["data/file_index"])}):
            if jobs:
                idx["chunk"], idx["file"] = update_chunk_file_indices(idx["chunk"], idx["file"], DEFAULT_CHUNK_SIZE)
            mapping[(c, f)] = (idx["chunk"], idx["file"])
            jobs.append((str(m.root / DEFAULT_DATA_PATH.format(chunk_index=c, file_index=f)),
                         str(aggr_root / DEFAULT_DATA_PATH.format(chunk_index=idx["chunk"], file_index=idx["file"])),
                         episodes, frames, task_map))
        plans.append({**idx, "src_to_dst": mapping})
        episodes += m.total_episodes
        frames += m.total_frames
    run_all(reindex_file, jobs)

    # metadata: LeRobot's own steps, in aggregate_datasets' order. aggregate_metadata re-reads and
    # re-writes the growing episode table once per source (quadratic in shards); when the table
    # stays within one file, as LeRobot's would, its rows are updated by LeRobot's update_meta_data
    # and written once instead
    sources = [[m.root / DEFAULT_EPISODES_PATH.format(chunk_index=int(c), file_index=int(f)) for c, f in
                sorted({(int(c), int(f)) for c, f in zip(m.episodes["meta/episodes/chunk_index"], m.episodes["meta/episodes/file_index"])})]
               for m in metas]
    one_file = sum(p.stat().st_size for ps in sources for p in ps) < 0.9 * DEFAULT_DATA_FILE_SIZE_IN_MB * 2**20
    meta_idx, tables = {"chunk": 0, "file": 0}, []
    for m, data_idx, paths in zip(metas, plans, sources):
        if one_file:
            tables += [update_meta_data(pd.read_parquet(p), dst, meta_idx, data_idx, {}) for p in paths]
        else:
            meta_idx = aggregate_metadata(m, dst, meta_idx, data_idx, {})
        dst.info.total_episodes += m.total_episodes
        dst.info.total_frames += m.total_frames
    if one_file:
        path = aggr_root / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pd.concat(tables, ignore_index=True).to_parquet(path)
    finalize_aggregation(dst, metas)
    # LeRobot collects the statistics' keys in a set (ordered by the process's string hash seed)
    stats = aggr_root / "meta" / "stats.json"
    stats.write_text(json.dumps(json.loads(stats.read_text()), indent=4, sort_keys=True))
