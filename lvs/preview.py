"""Scene previews: a top-down occupancy map with sampled start/goal pairs, and the robot's views
(RGB, depth, goal RGB, coloured correspondence) for one pair, as one PNG per scene."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lvs.correspondence import colorize, correspondence_map, overlap
from lvs.scenes import OCC_RESOLUTION, Scene, load_scene


def _pairs(env, scene_id: str, n: int, rng):
    return [env.sample_episode(rng, scene=scene_id) for _ in range(n)]


def preview_scene(scene_id: str, out: Path, resolution: int = 128, pairs: int = 6, seed: int = 0) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lvs.env import ServoNavEnv

    env = ServoNavEnv(scenes=[scene_id], resolution=resolution)
    rng = np.random.default_rng(seed)
    eps = _pairs(env, scene_id, pairs, rng)
    world = env.world_for(scene_id)
    scene: Scene = world.scene
    ep = eps[0]
    rgb, depth = world.render(ep.start_pose)
    grgb, gdepth = world.render(ep.goal_pose)
    cmap = correspondence_map(depth, ep.start_pose, gdepth, ep.goal_pose, world.intrinsics)

    fig = plt.figure(figsize=(15, 4.2))
    gs = fig.add_gridspec(1, 5, width_ratios=[1.6, 1, 1, 1, 1])
    ax = fig.add_subplot(gs[0])
    occ = scene.occupancy
    h, w = occ.shape
    ax.imshow(~occ, cmap="gray", origin="lower", extent=(0, w * OCC_RESOLUTION, 0, h * OCC_RESOLUTION), vmin=0, vmax=1)
    for k, e in enumerate(eps):
        c = "tab:red" if k == 0 else "tab:blue"
        for pose, mk in ((e.start_pose, "o"), (e.goal_pose, "*")):
            ax.plot(pose[0], pose[1], mk, color=c, ms=6 if mk == "o" else 10)
            ax.arrow(pose[0], pose[1], 0.35 * math.cos(pose[2]), 0.35 * math.sin(pose[2]), color=c, width=0.02,
                     length_includes_head=True)
        ax.plot([e.start_pose[0], e.goal_pose[0]], [e.start_pose[1], e.goal_pose[1]], ":", color=c, lw=1)
    ax.set_title(f"{scene_id} ({scene.split}) - o start, * goal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    panels = [
        (rgb, "current RGB (red pair)"),
        (depth, "current depth [m]"),
        (grgb, "goal RGB"),
        (colorize(cmap), f"correspondence ({overlap(cmap)} px valid)"),
    ]
    for k, (img, title) in enumerate(panels):
        a = fig.add_subplot(gs[k + 1])
        if img.ndim == 2:
            im = a.imshow(img, cmap="viridis")
            fig.colorbar(im, ax=a, fraction=0.046)
        else:
            a.imshow(img)
        a.set_title(title, fontsize=9)
        a.axis("off")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{scene_id}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    env.close()
    return path


def preview(scene_ids: list[str], out: Path, resolution: int = 128, seed: int = 0) -> list[Path]:
    for sid in scene_ids:
        load_scene(sid)  # validates the id before any work
    return [preview_scene(sid, out, resolution, seed=seed) for sid in scene_ids]
