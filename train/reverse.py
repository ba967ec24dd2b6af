"""Reverse pairs for the correspondence estimator: each dataset frame read backwards.

A dataset frame pairs the current view with the episode's goal view and carries the exact map
current -> goal. Along the oracle's rollouts the robot approaches its goal, so the goal view is
nearly always the closer one to what both see: the map expands (a point's image moves away from
the horizon, ``(v_goal - cy) / (v - cy) = Z / Z_goal > 1``). A servo that has driven past its goal
sees the other case: the goal view is behind it and the map contracts. On such states the estimator
trained on the oracle's frames still answers with an expanding map (session 39: of the closed-loop
steps with the goal more than 120 degrees off the heading, 90% had the estimate's median ratio above
1, and none of the GT maps did), so the pose regressor reads the goal as ahead and the robot drives
away from it.

``build_reverse_cache`` computes, for every frame, the exact map of the reversed pair (the goal
view as the current one, the frame as the goal) from the dataset's own depth images and poses
(``lvs.correspondence.correspondence_map``, CONTRACTS §2), and caches it beside the dataset's
training cache (``train.data.build_cache``), float16, in the same frame order.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from lvs import features as F
from lvs.camera import Intrinsics
from lvs.correspondence import correspondence_map
from lvs.dataset import dataset_meta

REVERSE_VERSION = 1


def _decode_depth_column(col) -> list[np.ndarray]:
    import cv2

    out = []
    for item in col.to_pylist():
        d = cv2.imdecode(np.frombuffer(item["bytes"], np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise ValueError("a depth image of the dataset does not decode")
        out.append(np.asarray(d, np.float32).reshape(d.shape[0], d.shape[1]))
    return out


def build_reverse_cache(root: Path) -> Path:
    """``<train cache>-reverse-v1.h5`` with ``rev`` (N, R, R, 3) float16: the exact map goal ->
    current of every frame, in the order of ``TrainData.load(root)`` (built once, atomically)."""
    import h5py
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from train.data import build_cache

    root = Path(root)
    base = build_cache(root)
    path = base.with_name(f"{base.stem}-reverse-v{REVERSE_VERSION}.h5")
    if path.exists():
        return path
    meta = dataset_meta(root)
    K = Intrinsics.from_dict(meta["intrinsics"])
    res = int(meta["resolution"])
    keys, maps = [], []
    files = sorted((root / "data").rglob("*.parquet"))
    bar = tqdm(total=sum(pq.ParquetFile(f).metadata.num_rows for f in files), desc=f"reverse maps {root.name}", unit="frame",
               file=sys.stderr, dynamic_ncols=True)
    for f in files:
        t = pq.read_table(f, columns=["episode_index", "frame_index", F.DEPTH, F.GOAL_DEPTH, F.STATE, F.GOAL_POSE])
        ep, fr = t["episode_index"].to_numpy(), t["frame_index"].to_numpy()
        depth = _decode_depth_column(t[F.DEPTH])
        goal_depth = {int(e): _decode_depth_column(t[F.GOAL_DEPTH].slice(int(i), 1))[0]  # constant within an episode: once each
                      for e, i in zip(*np.unique(ep, return_index=True))}
        state = t[F.STATE].combine_chunks().flatten().to_numpy().reshape(-1, 3)
        goal = t[F.GOAL_POSE].combine_chunks().flatten().to_numpy().reshape(-1, 3)
        for i in range(len(ep)):
            keys.append((int(ep[i]), int(fr[i])))
            maps.append(correspondence_map(goal_depth[int(ep[i])], goal[i], depth[i], state[i], K).astype(np.float16))
            bar.update(1)
    bar.close()
    order = sorted(range(len(keys)), key=lambda i: keys[i])  # (episode, frame), as build_cache sorts
    rev = np.stack([maps[i] for i in order]) if maps else np.zeros((0, res, res, 3), np.float16)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with h5py.File(tmp, "w") as h:
        h.create_dataset("rev", data=rev)
    os.replace(tmp, path)
    return path


def load_reverse(roots) -> np.ndarray:
    """The reverse maps of several datasets, concatenated as ``TrainData.load_union`` joins them."""
    import h5py

    parts = []
    for r in roots:
        with h5py.File(build_reverse_cache(Path(r)), "r") as h:
            parts.append(h["rev"][()])
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
