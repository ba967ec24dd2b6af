"""How far from the goal a pose servo's readings place it (README, session 42):
``uv run python scripts/placement_errors.py DATASET METHOD OUT.json``.

Drives METHOD (a pose regressor, with any options) on every episode of DATASET and logs, at each
step, the true pose, the goal and the reading (alpha, psi, rho, the map's co-visible share). A
reading places the goal at the pose + rho along alpha. Printed: the median error of that placement
and the share within the 0.2 m success radius, by the true distance to the goal (near < 0.6 m, mid
< 1.5 m, far), for the current reading and for fusions of the episode's placements so far (the
first, the mean, the last three, and means weighted by the co-visible share, its square, or the
share / rho^2)."""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def drive(dataset: Path, method: str) -> list[dict]:
    from eval.methods import make_controller
    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from lvs.rollout import run_episode

    eset = load_episodes(dataset, None)
    use_servo_threads()
    ctrl = make_controller(method, eset.resolution)
    rows: list[dict] = []
    for i, ep in enumerate(eset.episodes):
        env = ServoNavEnv(scenes=[ep.scene], resolution=eset.resolution)

        def hook(obs, info, action, reward, term, trunc, ninfo, c, i=i):
            rows.append({"ep": i, "pose": [float(v) for v in info["pose"]], "goal": [float(v) for v in info["goal"]],
                         "ah": c.last_pose[0], "ph": c.last_pose[1], "rh": c.last_rho, "valid": float(c.last_input[2].mean())})

        rec = run_episode(env, ctrl, ep, on_step=hook)
        env.close()
        rows[-1].update(end="success" if rec.success else "collision" if rec.collision else "timeout", scene=ep.scene, range=ep.range)
    return rows


def summary(rows: list[dict]) -> None:
    by = defaultdict(list)
    for r in rows:
        by[r["ep"]].append(r)
    err = defaultdict(list)
    for steps in by.values():
        g = np.array(steps[0]["goal"][:2])
        pts = np.array([[r["pose"][0] + r["rh"] * math.cos(r["pose"][2] + r["ah"]),
                         r["pose"][1] + r["rh"] * math.sin(r["pose"][2] + r["ah"])] for r in steps])
        valid = np.array([r["valid"] for r in steps]) + 1e-6
        rho = np.maximum([r["rh"] for r in steps], 0.2)
        for t, r in enumerate(steps):
            d = math.dist(r["pose"][:2], g)
            band = "near" if d < 0.6 else "mid" if d < 1.5 else "far"
            p, v, w = pts[: t + 1], valid[: t + 1], valid[: t + 1] / rho[: t + 1] ** 2
            fused = {"current": p[-1], "first": p[0], "mean": p.mean(0), "last3": p[-3:].mean(0),
                     "share": (p * v[:, None]).sum(0) / v.sum(), "share^2": (p * v[:, None] ** 2).sum(0) / (v**2).sum(),
                     "share/rho^2": (p * w[:, None]).sum(0) / w.sum()}
            for k, q in fused.items():
                err[band, k].append(float(np.linalg.norm(q - g)))
    for band in ("near", "mid", "far"):
        cells = [f"{k} {np.median(err[band, k]):.2f} m ({np.mean(np.array(err[band, k]) < 0.2):.0%})"
                 for k in ("current", "first", "mean", "last3", "share", "share^2", "share/rho^2")]
        print(f"{band} ({len(err[band, 'current'])} steps): " + ", ".join(cells))


def main() -> None:
    if len(sys.argv) != 4:
        sys.exit(__doc__.split("\n\n")[0])
    rows = drive(Path(sys.argv[1]), sys.argv[2])
    Path(sys.argv[3]).write_text(json.dumps(rows))
    summary(rows)


if __name__ == "__main__":
    main()
