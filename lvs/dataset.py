"""Reading an lvs dataset's own metadata (``meta/lvs.json``, CONTRACTS §3): the one place that
checks a folder is an lvs dataset and reads its episodes and their step limit, for ``lvs eval``,
the finetune's periodic evaluation and the training cache alike. json only: no torch, no pybullet."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lvs.episodes import Episode
from lvs.errors import UserError

GENERATOR = "lvs.datagen"


def dataset_id(root: Path) -> str:
    """What identifies a dataset's episodes: a hash of its ``meta/lvs.json`` (split, seed, scenes,
    every episode's start and goal); ``lvs eval`` records it so reports never mix test sets."""
    import hashlib

    p = Path(root) / "meta" / "lvs.json"
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.exists() else ""


def dataset_meta(root: Path) -> dict:
    """``meta/lvs.json`` of an lvs dataset, or a UserError naming what is wrong."""
    root = Path(root)
    if not root.exists():
        raise UserError(f"dataset {root} does not exist; make one with `lvs datagen --out {root}`")
    try:
        meta = json.loads((root / "meta" / "lvs.json").read_text())
        json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{root} is not an lvs dataset (no meta/lvs.json + meta/info.json); point at a `lvs datagen` output") from None
    if meta.get("generator", {}).get("name") != GENERATOR:
        raise UserError(f"{root} was not written by lvs datagen; point at a `lvs datagen` output")
    return meta


def check_view_goals(root: Path, meta: dict, what: str, tool: str) -> None:
    """``tool`` needs whole-view goals: an object-goal dataset (``lvs datagen --goal object|mixed``)
    is a UserError naming ``what`` (the option) and the fix."""
    goal = meta.get("goal", "view")
    if goal != "view":
        raise UserError(f"{what} {root} has {goal} goals (object crops), but {tool} needs whole-view goals; "
                        "give a dataset made without --goal (or --goal view)")


@dataclass
class EpisodeSet:
    """The fixed episodes of a dataset, with what every evaluation of them must share."""

    root: Path
    split: str
    resolution: int
    max_steps: int  # the dataset's own step limit: every evaluation of these episodes uses it
    episodes: list[Episode]

    @property
    def scenes(self) -> list[str]:
        return sorted({e.scene for e in self.episodes})


def load_episodes(root: Path, n: int | None = None, resolution: int | None = None, what: str = "dataset") -> EpisodeSet:
    """The first ``n`` (all by default) episodes of the dataset at ``root``. With ``resolution``, a
    dataset of another resolution is a UserError (``what`` names the option in the message)."""
    meta = dataset_meta(root)
    res = int(meta["resolution"])
    if resolution is not None and res != resolution:
        raise UserError(f"{what} {root} is {res}x{res} but the policy is {resolution}x{resolution}; "
                        "use a dataset of the policy's resolution")
    eps = [Episode.from_dict(e) for e in meta["episodes"]][:n]
    return EpisodeSet(Path(root), meta["split"], res, int(meta["max_steps"]), eps)
