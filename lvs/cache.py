"""The cache folder (``$LVS_CACHE``, default ``~/.cache/lvs``): textures, decoded training data.
No simulator import, so offline training and evaluation code can use it without pybullet."""

from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from pathlib import Path


def cache_dir() -> Path:
    d = Path(os.environ.get("LVS_CACHE", Path.home() / ".cache" / "lvs"))
    d.mkdir(parents=True, exist_ok=True)
    return d


CHUNKS = "chunk-[0-9][0-9][0-9][0-9].npz"


@contextmanager
def locked(path: Path):
    """Hold an exclusive lock on ``path.with_suffix(".lock")`` (its folder made if missing), so that
    of several runs started together to build the same cache entry one builds and the others wait."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def save_npz(path: Path, **arrays) -> None:
    """``np.savez`` atomically: a killed write leaves a ``.tmp…`` file, never a half ``path``."""
    import numpy as np

    tmp = path.with_name(f".tmp{os.getpid()}-{path.name}")  # not a chunk-*.npz: a killed write is never read as a chunk
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def build_chunked(path: Path, n: int, chunk: int, rng, make, bar=None) -> Path:
    """Write ``path`` (npz) of ``n`` rows, built ``chunk`` rows at a time by ``make(k)`` (a dict of
    arrays with ``k`` rows each, drawn from the numpy generator ``rng``), resumably: each chunk is
    saved under ``path.with_suffix(".parts")`` with ``rng``'s state after it, so an interrupted
    build resumes at its last saved chunk with the sampler where it left off, and gives the rows an
    uninterrupted build gives (whatever ``chunk`` the runs used: only the draws' order matters).
    ``bar`` (a tqdm bar, optional) is advanced by the rows already saved; ``make`` advances it by
    the rest. The chunks are then joined into ``path`` atomically and removed."""
    import json
    import shutil

    import numpy as np

    parts = path.with_suffix(".parts")
    parts.mkdir(parents=True, exist_ok=True)
    done = sorted(parts.glob(CHUNKS))
    rows = sum(_rows(np.load(p)) for p in done)
    if done:
        rng.bit_generator.state = json.loads(np.load(done[-1])["rng"].item())  # where the last saved chunk left the sampler
    if bar is not None:
        bar.update(min(rows, n))
    c = len(done)
    while rows < n:
        k = min(chunk, n - rows)
        save_npz(parts / f"chunk-{c:04d}.npz", **make(k), rng=np.array(json.dumps(rng.bit_generator.state)))
        rows, c = rows + k, c + 1
    chunks = [np.load(p) for p in sorted(parts.glob(CHUNKS))]
    keys = [key for key in chunks[0].files if key != "rng"]
    save_npz(path, **{key: np.concatenate([ch[key] for ch in chunks]) for key in keys})
    shutil.rmtree(parts)
    return path


def _rows(npz) -> int:
    return len(npz[next(key for key in npz.files if key != "rng")])
