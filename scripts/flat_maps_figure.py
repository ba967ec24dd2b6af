"""The estimator's map beside the GT map on first frames of flat-shaded and textured val pairs
(docs/images-only-history.md, session 42): ``uv run python scripts/flat_maps_figure.py DATASET OUT.png [--episodes 169,148,10,0]``.

Each row: the current image, the goal image, the estimate of ``--corr`` (default
``models/corr-128-ft4``) and the GT map; a map's colour is its offset (red du, green dv), black where
it is not co-visible."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def colour(cmap: np.ndarray) -> np.ndarray:
    """RGB of a CONTRACTS §2 map: du, dv scaled by 1/64 px around grey, black where not valid."""
    du, dv = (np.clip(cmap[..., k] / 64 * 0.5 + 0.5, 0, 1) for k in (0, 1))
    return np.stack([du, dv, np.full_like(du, 0.5)], -1) * (cmap[..., 2:3] > 0.5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--episodes", default="169,148,10,0")
    ap.add_argument("--corr", type=Path, default=Path("models/corr-128-ft4"))
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv
    from lvs.estimator import Estimator

    eset = load_episodes(a.dataset, None)
    est = Estimator(a.corr, eset.resolution)
    eps = [int(x) for x in a.episodes.split(",")]
    fig, axes = plt.subplots(len(eps), 4, figsize=(8, 2.1 * len(eps)), squeeze=False)
    for row, i in zip(axes, eps):
        ep = eset.episodes[i]
        env = ServoNavEnv(scenes=[ep.scene], resolution=eset.resolution)
        obs, _ = env.reset(options={"episode": ep})
        env.close()
        imgs = (obs["rgb"], obs["goal_rgb"], colour(est.estimate(obs["rgb"], obs["goal_rgb"])), colour(obs["correspondence"]))
        for k, (ax, img) in enumerate(zip(row, imgs)):
            ax.imshow(img)
            ax.set_xticks([]), ax.set_yticks([])
            if k == 0:
                ax.set_ylabel(f"{ep.scene}\nepisode {i} ({ep.range})", fontsize=7)
    for ax, t in zip(axes[0], ("current", "goal", f"estimate ({a.corr.name})", "GT map")):
        ax.set_title(t, fontsize=8)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(a.out)


if __name__ == "__main__":
    main()
