"""Dataset card: README.md in the dataset folder, with histograms as PNG."""

from __future__ import annotations

import shlex
from collections import Counter
from pathlib import Path

import numpy as np


def write_card(root: Path, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = meta["episodes"]
    overlap = np.array([e["overlap_px"] for e in eps])
    dist = np.array([np.hypot(e["goal_pose"][0] - e["start_pose"][0], e["goal_pose"][1] - e["start_pose"][1]) for e in eps])
    steps = np.array([e["oracle_steps"] for e in eps])
    n = meta["resolution"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    axes[0].hist(overlap / (n * n), bins=30, color="tab:blue")
    axes[0].axvline(1 / 256, color="k", ls="--", lw=1, label="1/256 threshold")
    axes[0].set_xlabel("start/goal overlap (fraction of the image)")
    axes[0].legend()
    axes[1].hist(dist, bins=30, color="tab:green")
    axes[1].set_xlabel("start-goal distance [m]")
    axes[2].hist(steps, bins=range(0, int(steps.max()) + 2), color="tab:orange")
    axes[2].axvline(10.5, color="k", ls=":", lw=1)
    axes[2].axvline(14.5, color="k", ls=":", lw=1)
    axes[2].set_xlabel("oracle steps (short <= 10 | long >= 15)")
    for a in axes:
        a.set_ylabel("episodes")
    fig.suptitle(f"{meta['split']} split: {len(eps)} episodes")
    fig.tight_layout()
    (root / "meta").mkdir(exist_ok=True)
    fig.savefig(root / "meta" / "histograms.png", dpi=80)
    plt.close(fig)

    per_scene = Counter(e["scene"] for e in eps)
    ranges = Counter(e["range"] for e in eps)
    rej = meta.get("rejections", {})
    tried = len(eps) + sum(rej.values())
    frames = int(steps.sum())
    lines = [
        f"# lvs dataset: {meta['split']} split",
        "",
        "Start/goal pairs with an overlap of at least 1/256 of the image and oracle rollouts in lvs's",
        "procedural PyBullet scenes, written with LeRobot's own writer (LeRobot v3 format).",
        "",
        "Made by:",
        "",
        "```",
        shlex.join(meta["generator"]["arguments"]),
        "```",
        "",
        "| | |",
        "|---|---|",
        f"| episodes | {len(eps)} |",
        f"| frames | {frames} |",
        f"| resolution | {n} x {n} |",
        f"| scenes | {len(per_scene)} ({', '.join(sorted(per_scene))}) |",
        f"| range classes | short {ranges.get('short', 0)}, mid {ranges.get('mid', 0)}, long {ranges.get('long', 0)} |",
        f"| overlap px (min / median) | {overlap.min()} / {int(np.median(overlap))} |",
        f"| goal distance m (min / median / max) | {dist.min():.2f} / {np.median(dist):.2f} / {dist.max():.2f} |",
        f"| oracle steps (median / max) | {int(np.median(steps))} / {steps.max()} |",
        *_goal_rows(meta, eps),
        f"| candidate pairs rejected | {sum(rej.values())} of {tried} ({', '.join(f'{k} {v}' for k, v in sorted(rej.items()))}) |",
        "",
        "![histograms](meta/histograms.png)",
        "",
        "Open it with `LeRobotDataset(repo_id, root=DIR, video_backend=\"pyav\", depth_output_unit=\"m\")`;",
        "`meta/lvs.json` holds intrinsics, camera height, robot radius, actions and every episode's",
        "scene, start and goal poses, overlap, d_init, oracle steps and range class.",
        "",
    ]
    (root / "README.md").write_text("\n".join(lines))


def _goal_rows(meta: dict, eps: list) -> list[str]:
    """Card rows of an object-goal (``--goal object`` / ``mixed``) dataset."""
    goal = meta.get("goal", "view")
    if goal == "view":
        return []
    obj = [e for e in eps if e.get("extra", {}).get("goal_object") is not None]
    bare = sorted({e["scene"] for e in eps} - {e["scene"] for e in obj})
    row = f"| goals | {goal}: {len(obj)} object crops (`observation.goal_box`, `observation.goal_object`), {len(eps) - len(obj)} whole views |"
    return [row] + ([f"| view goals only (no furniture) | {', '.join(bare)} |"] if goal == "mixed" and bare else [])
