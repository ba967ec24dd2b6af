"""Training data: decode an lvs dataset once into an h5py cache, then serve batches from RAM.

LeRobot's per-index reading decodes one frame at a time (tens of frames/s here), far below what
training consumes. The cache reads the parquet files directly (PNG bytes decoded with OpenCV, the
correspondence map straight from its float16 column), stores one goal image per episode, and is
keyed by the dataset's metadata and file sizes, so it is reused across runs and rebuilt when the
dataset changes.
"""

from __future__ import annotations

import dataclasses
import functools

import hashlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvs import features as F
from lvs.cache import cache_dir
from lvs.correspondence import smooth as smooth_map
from lvs.dataset import dataset_meta

CACHE_VERSION = 1


def _cache_key(root: Path) -> str:
    h = hashlib.sha1(f"v{CACHE_VERSION}".encode())
    for rel in ("meta/info.json", "meta/lvs.json"):
        h.update((root / rel).read_bytes())
    for f in sorted((root / "data").rglob("*.parquet")):
        st = f.stat()
        h.update(f"{f.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:20]


def _decode_png_column(col) -> np.ndarray:
    out = []
    for item in col.to_pylist():
        img = cv2.imdecode(np.frombuffer(item["bytes"], np.uint8), cv2.IMREAD_COLOR)
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)


def _decode_corr_column(col, res: int) -> np.ndarray:
    arr = col.combine_chunks()
    if hasattr(arr, "storage"):  # HF datasets' Array3D extension type
        arr = arr.storage
    flat = arr.flatten().flatten().flatten().to_numpy(zero_copy_only=False)
    return flat.astype(np.float16, copy=False).reshape(-1, res, res, 3)


def build_cache(root: Path) -> Path:
    """Decode ``root`` into ``$LVS_CACHE/train-cache/<key>.h5`` (atomic; reused when up to date)."""
    import h5py
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    meta = dataset_meta(root)
    res = int(meta["resolution"])
    path = cache_dir() / "train-cache" / f"{root.name}-{_cache_key(root)}.h5"
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["episode_index", "frame_index", F.ACTION, F.RGB, F.GOAL_RGB, F.CORRESPONDENCE, F.STATE, F.GOAL_POSE]
    files = sorted((root / "data").rglob("*.parquet"))
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    parts: dict[str, list] = {k: [] for k in ("episode", "frame", "action", "rgb", "corr", "state", "goal_pose")}
    goals: dict[int, np.ndarray] = {}
    for f in files:
        t = pq.read_table(f, columns=cols)
        ep = np.asarray(t["episode_index"].to_numpy(), dtype=np.int32)
        parts["episode"].append(ep)
        parts["frame"].append(np.asarray(t["frame_index"].to_numpy(), dtype=np.int32))
        a = t[F.ACTION].combine_chunks()
        a = a.flatten() if pa.types.is_list(a.type) or pa.types.is_fixed_size_list(a.type) else a
        parts["action"].append(np.asarray(a.to_numpy(), dtype=np.int64))
        parts["rgb"].append(_decode_png_column(t[F.RGB]))
        parts["corr"].append(_decode_corr_column(t[F.CORRESPONDENCE], res))
        parts["state"].append(t[F.STATE].combine_chunks().flatten().to_numpy().reshape(-1, 3))
        parts["goal_pose"].append(t[F.GOAL_POSE].combine_chunks().flatten().to_numpy().reshape(-1, 3))
        first = np.unique(ep, return_index=True)
        gcol = t[F.GOAL_RGB]
        for e, i in zip(*first):
            if int(e) not in goals:
                goals[int(e)] = _decode_png_column(gcol.slice(int(i), 1))[0]
    data = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.lexsort((data["frame"], data["episode"]))
    data = {k: v[order] for k, v in data.items()}
    eps = np.array(sorted(goals), dtype=np.int32)
    with h5py.File(tmp, "w") as h:
        for k, v in data.items():
            h.create_dataset(k, data=v)
        h.create_dataset("goal_rgb", data=np.stack([goals[int(e)] for e in eps]))
        h.create_dataset("episodes", data=eps)
        h.attrs["resolution"] = res
        h.attrs["source"] = str(root.resolve())
    os.replace(tmp, path)
    return path


def build_corr_cache(root: Path, corr_run: Path, batch: int = 64) -> Path:
    """The learned estimator's map of every frame of ``root`` (current view -> its goal view), as
    float16 in ``$LVS_CACHE/train-cache/``, keyed by the dataset's cache and the estimator's weights,
    so a policy trained ``--corr RUN`` reads what it will see at test time."""
    import h5py
    from tqdm import tqdm

    from lvs.estimator import Estimator

    base = build_cache(root)
    weights = Path(corr_run) / "model.safetensors"
    h = hashlib.sha1(weights.read_bytes() if weights.exists() else b"")
    h.update((Path(corr_run) / "config.json").read_bytes() if (Path(corr_run) / "config.json").exists() else b"")
    path = base.with_name(f"{base.stem}-corr-{h.hexdigest()[:16]}.h5")
    if path.exists():
        return path
    with h5py.File(base, "r") as f:
        rgb, goals, eps, episode = f["rgb"][()], f["goal_rgb"][()], f["episodes"][()], f["episode"][()]
        res = int(f.attrs["resolution"])
    est = Estimator(Path(corr_run), res, what="--corr")
    row = {int(e): i for i, e in enumerate(eps)}
    goal_of = np.array([row[int(e)] for e in episode])
    out = np.zeros(rgb.shape, np.float16)
    for i in tqdm(range(0, len(rgb), batch), desc=f"estimate maps ({Path(corr_run).name})", unit="batch", file=sys.stderr):
        out[i : i + batch] = est.estimate_batch(rgb[i : i + batch], goals[goal_of[i : i + batch]])
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("corr", data=out)
    os.replace(tmp, path)
    return path


@dataclass
class TrainData:
    """A dataset in RAM: every frame's RGB, correspondence, action; one goal image per episode."""

    resolution: int
    rgb: np.ndarray  # (N, R, R, 3) uint8
    corr: np.ndarray  # (N, R, R, 3) float16
    action: np.ndarray  # (N,)
    episode: np.ndarray  # (N,) episode index
    frame: np.ndarray  # (N,)
    goal_rgb: np.ndarray  # (E, R, R, 3)
    goal_of: np.ndarray  # (N,) row into goal_rgb
    has_next: np.ndarray  # (N,) bool: frame t+1 of the same episode exists
    state: np.ndarray
    goal_pose: np.ndarray

    @classmethod
    def load(cls, root: Path, smooth: int = 0, corr: Path | str | None = None) -> "TrainData":
        """``corr``: an estimator run whose maps replace the GT maps (``build_corr_cache``)."""
        import h5py

        path = build_cache(root)
        with h5py.File(path, "r") as h:
            d = {k: h[k][()] for k in ("rgb", "corr", "action", "episode", "frame", "goal_rgb", "episodes", "state", "goal_pose")}
            res = int(h.attrs["resolution"])
        if corr:
            with h5py.File(build_corr_cache(root, Path(corr)), "r") as h:
                d["corr"] = h["corr"][()]
        row = {int(e): i for i, e in enumerate(d["episodes"])}
        goal_of = np.array([row[int(e)] for e in d["episode"]], dtype=np.int64)
        has_next = np.zeros(len(d["episode"]), dtype=bool)
        has_next[:-1] = d["episode"][1:] == d["episode"][:-1]
        corr = d["corr"]
        if smooth and smooth > 1:
            corr = np.stack([smooth_map(c.astype(np.float32), smooth) for c in corr]).astype(np.float16)
        return cls(res, d["rgb"], corr, d["action"], d["episode"], d["frame"], d["goal_rgb"], goal_of, has_next,
                   d["state"], d["goal_pose"])

    def __len__(self) -> int:
        return len(self.action)

    @classmethod
    def load_union(cls, roots, smooth: int = 0, corr: Path | str | None = None) -> "TrainData":
        """``load`` of several datasets of one resolution as one table (``--extra-dataset``, DAgger's
        union of rounds): each frame keeps its own goal image, and episode numbers are shifted so that
        no two parts share one. The table is allocated once and each part copied in and dropped, so
        the peak is the union plus its largest part, not twice the union."""
        import h5py

        roots = list(roots)
        if len(roots) == 1:
            return cls.load(roots[0], smooth, corr)
        sizes = []
        for r in roots:
            with h5py.File(build_cache(r), "r") as h:
                sizes.append((len(h["action"]), len(h["goal_rgb"]), int(h.attrs["resolution"])))
        if len({s[2] for s in sizes}) != 1:
            raise ValueError("datasets of different resolutions")
        n, g = sum(s[0] for s in sizes), sum(s[1] for s in sizes)
        out: dict = {}
        fi = gi = ep_off = 0
        for r, (nf, ng, _) in zip(roots, sizes):
            p = cls.load(r, smooth, corr)
            for name in FIELDS:
                a = getattr(p, name)
                if name not in out:
                    out[name] = np.empty((g if name == "goal_rgb" else n,) + a.shape[1:], a.dtype)
                lo = gi if name == "goal_rgb" else fi
                shift = {"episode": ep_off, "goal_of": gi}.get(name)
                out[name][lo:lo + len(a)] = a if shift is None else a + shift
            ep_off += int(p.episode.max()) + 1 if len(p) else 0
            fi, gi = fi + nf, gi + ng
            del p
        return cls(sizes[0][2], **out)

    @functools.cached_property
    def held_of(self) -> np.ndarray:
        """(N,) ``--memory``'s held map of each frame: the row of the last earlier frame of its
        episode whose map has a valid pixel, or -1 (none yet); what ``train.inputs.HeldMap`` gives online."""
        n = len(self.corr)
        seen = np.concatenate([(self.corr[i:i + 4096, ..., 2] > 0).reshape(-1, self.corr[0, ..., 2].size).any(1)
                               for i in range(0, n, 4096)]) if n else np.zeros(0, bool)
        out = np.full(n, -1, np.int64)
        last = -1
        for i in range(n):
            if i and self.episode[i] != self.episode[i - 1]:
                last = -1
            out[i] = last
            if seen[i]:
                last = i
        return out

    def indices(self, model_name: str) -> np.ndarray:
        """Frames usable by a model (inverse dynamics needs the next frame)."""
        if model_name == "inverse-dynamics":
            return np.nonzero(self.has_next)[0]
        return np.arange(len(self))


#: the per-frame and per-goal arrays of a :class:`TrainData`, in its field order
FIELDS = tuple(f.name for f in dataclasses.fields(TrainData))[1:]


def model_inputs(data: TrainData, idx: np.ndarray, cfg) -> list:
    """The tensors ``cfg``'s model reads for frames ``idx`` (see ``train.inputs``)."""
    from train.inputs import to_tensors

    arrays = {}
    for name in cfg.inputs:
        if name == "correspondence":
            arrays[name] = data.corr[idx]
        elif name == "rgb":
            arrays[name] = data.rgb[idx]
        elif name == "goal_rgb":
            arrays[name] = data.goal_rgb[data.goal_of[idx]]
        elif name == "next_rgb":
            arrays[name] = data.rgb[idx + 1]
        elif name == "prev_rgb":
            arrays[name] = data.rgb[np.where(data.frame[idx] > 0, idx - 1, idx)]
        elif name == "held_correspondence":
            h = data.held_of[idx]
            arrays[name] = np.where((h >= 0)[:, None, None, None], data.corr[np.maximum(h, 0)], np.float16(0))
    return to_tensors(arrays, cfg)
