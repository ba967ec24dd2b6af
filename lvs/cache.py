"""The cache folder (``$LVS_CACHE``, default ``~/.cache/lvs``): textures, decoded training data.
No simulator import, so offline training and evaluation code can use it without pybullet."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    d = Path(os.environ.get("LVS_CACHE", Path.home() / ".cache" / "lvs"))
    d.mkdir(parents=True, exist_ok=True)
    return d
