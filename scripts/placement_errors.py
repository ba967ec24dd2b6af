"""How far from the goal a pose servo's readings place it (docs/images-only-history.md, session 42):
``uv run python scripts/placement_errors.py DATASET METHOD OUT.json``, or
``uv run python scripts/placement_errors.py --from OUT.json`` to summarise a log already written.

Drives METHOD (a pose regressor, with any options) on every episode of DATASET and logs, at each
step, the true pose, the goal and the reading (alpha, psi, rho, the map's co-visible share). A
reading places the goal at the pose + rho along alpha. Printed: the median error of that placement
and the share within the 0.2 m success radius, by the true distance to the goal (near < 0.6 m, mid
< 1.5 m, far), for the current reading and for fusions of the episode's placements so far (the
first, the mean, the last three, and means weighted by the co-visible share, its square, or the
share / rho^2). Then, by scene family (session 44), over the trusted readings (co-visible share
>= 0.2, the ones ``@keep0.2`` places): the median error of the reading and of ``@fuse``'s
share / rho^2 mean of the trusted placements so far, how often the mean is nearer, and the same
where the reading lies more than 0.25 / 0.5 / 1 m from the mean before it (a gate that fused only
where readings contradict each other)."""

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


def family_summary(rows: list[dict], keep: float = 0.2) -> None:
    by = defaultdict(list)
    for r in rows:
        by[r["ep"]].append(r)
    out = defaultdict(list)  # family -> (reading error, fused error, distance of the reading from the mean before it)
    for steps in by.values():
        g = np.array(steps[0]["goal"][:2])
        pts: list = []
        for r in steps:
            if r["valid"] < keep:
                continue
            x, y, th = r["pose"]
            p = np.array([x + r["rh"] * math.cos(th + r["ah"]), y + r["rh"] * math.sin(th + r["ah"])])
            before = sum(w * q for q, w in pts) / sum(w for _, w in pts) if pts else None
            pts.append((p, r["valid"] / max(r["rh"], 0.2) ** 2))
            mean = sum(w * q for q, w in pts) / sum(w for _, w in pts)
            out[steps[-1]["scene"].rpartition("_")[0]].append(
                (np.linalg.norm(p - g), np.linalg.norm(mean - g), np.nan if before is None else np.linalg.norm(p - before)))
    for fam, v in sorted(out.items()):
        a = np.array(v)
        ok = ~np.isnan(a[:, 2])
        line = [f"{fam}: {len(a)} trusted readings, reading {np.median(a[:, 0]):.2f} m, fused {np.median(a[:, 1]):.2f} m, "
                f"fused nearer on {np.mean(a[:, 1] < a[:, 0]):.0%}"]
        for t in (0.25, 0.5, 1.0):
            hi = ok & (a[:, 2] > t)
            gated = np.where(hi, a[:, 1], a[:, 0])[ok]
            line.append(f"  reading > {t} m from the mean before it: {hi.mean():.0%} of them, fused nearer there on "
                        f"{np.mean(a[hi, 1] < a[hi, 0]) if hi.any() else float('nan'):.0%}; fused only there {np.median(gated):.2f} m")
        print("\n".join(line))


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--from":
        rows = json.loads(Path(sys.argv[2]).read_text())
    elif len(sys.argv) == 4:
        rows = drive(Path(sys.argv[1]), sys.argv[2])
        Path(sys.argv[3]).write_text(json.dumps(rows))
    else:
        sys.exit(__doc__.split("\n\n")[0])
    summary(rows)
    family_summary(rows)


if __name__ == "__main__":
    main()
