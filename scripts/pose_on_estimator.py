"""Pose regressors reading another estimator (README, session 45):
``uv run python scripts/pose_on_estimator.py CORR_RUN TAG RUN [RUN ...]``.

Writes ``out/pose-on/NAME-TAG`` for each pose run folder RUN: its ``model.safetensors`` unchanged
and its ``config.json`` with ``model.corr`` set to CORR_RUN, so that ``lvs eval --method
out/pose-on/NAME-TAG…`` drives the same regressor on CORR_RUN's maps instead of the estimator it was
trained on. Session 45 read ``models/pose-128-ft4-sK`` this way on ``models/corr-128-ft5``."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit(__doc__.split("\n\n")[0])
    corr, tag, runs = Path(sys.argv[1]).resolve(), sys.argv[2], [Path(r) for r in sys.argv[3:]]
    if not (corr / "config.json").exists():
        print(f"error: {corr} is not an estimator run folder (no config.json)", file=sys.stderr)
        sys.exit(2)
    for src in runs:
        cfg = json.loads((src / "config.json").read_text())
        if cfg.get("kind") != "lvs-pose":
            print(f"error: {src} is not a pose run (`lvs pretrain --model pose`)", file=sys.stderr)
            sys.exit(2)
        dst = Path("out/pose-on") / f"{src.name}-{tag}"
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / "model.safetensors", dst / "model.safetensors")
        cfg["model"]["corr"] = str(corr)
        cfg["note"] = f"{src}'s weights reading {corr} instead of the estimator it was trained on"
        (dst / "config.json").write_text(json.dumps(cfg, indent=1))
        print(dst)
