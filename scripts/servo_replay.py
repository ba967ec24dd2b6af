"""Replay a pose servo's episodes step by step, beside the truth (docs/images-only-history.md, session 39).

    uv run python scripts/servo_replay.py DATASET METHOD OUT.json [--episodes 0,5,9 | --failures EPISODES.csv]
        [--also CORR_RUN] [--summary]

For every step: the goal's true bearing, heading and distance from the robot (``train.pose.pose_targets``),
the regressor's reading, its map's co-visible share, the action, whether the odometry memory
steered (``@keep``), and the median depth ratio ``(v_goal - cy) / (v - cy) = Z / Z_goal`` of the
estimated map and of the GT map (above 1 where the goal view is nearer what both views see, so
the goal is ahead; below 1 where it is behind). With ``--also``, the same ratio for another
estimator's map of the same images. ``--failures`` replays the timeouts of METHOD in an
``lvs eval`` episodes.csv and ``--summary`` prints the failure kinds and the ratio's agreement.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np


def depth_ratio(cmap: np.ndarray, cy: float, margin: float = 16.0) -> float | None:
    """Median ``(v + dv - cy) / (v - cy)`` over valid pixels more than ``margin`` rows off the horizon."""
    v = np.arange(cmap.shape[0], dtype=np.float32)[:, None] - cy
    ok = (cmap[..., 2] > 0.5) & (np.abs(v) > margin)
    return float(np.median(((v + cmap[..., 1]) / v)[ok])) if ok.sum() >= 30 else None


def replay(dataset: Path, method: str, episodes: list[int], also: Path | None) -> list[dict]:
    from eval.methods import make_controller
    from lvs.estimator import Estimator
    from lvs.dataset import dataset_meta, load_episodes
    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from lvs.rollout import run_episode
    from train.pose import pose_targets

    eset = load_episodes(dataset, None)
    cy = float(dataset_meta(dataset)["intrinsics"]["cy"])
    use_servo_threads()
    ctrl = make_controller(method, eset.resolution)
    other = Estimator(also, eset.resolution) if also else None
    rows: list[dict] = []
    for i in episodes:
        ep = eset.episodes[i]
        env = ServoNavEnv(scenes=[ep.scene], resolution=eset.resolution)

        def hook(obs, info, action, reward, term, trunc, ninfo, c, i=i):
            a, p, r = pose_targets(info["pose"], info["goal"])
            mem = getattr(c, "filter", None)
            row = {"ep": i, "step": info["steps"], "alpha": a, "psi": p, "rho": r, "alpha_hat": c.last_pose[0],
                   "psi_hat": c.last_pose[1], "rho_hat": c.last_rho, "valid": float(c.last_input[2].mean()), "action": int(action),
                   "memory": bool(getattr(mem, "committed", False)), "ratio": depth_ratio(np.asarray(c._cmap), cy),
                   "gt_ratio": depth_ratio(np.asarray(obs["correspondence"]), cy) if "correspondence" in obs else None}
            if other is not None:
                row["also_ratio"] = depth_ratio(other.estimate_batch(obs["rgb"][None], obs["goal_rgb"][None])[0], cy)
            rows.append(row)

        rec = run_episode(env, ctrl, ep, on_step=hook)
        rows[-1]["end"] = "success" if rec.success else ("collision" if rec.collision else "timeout")
        env.close()
    return rows


def kind(steps: list[dict]) -> str:
    """``circle``: the last 16 actions repeat with a period of at most 8 and are not all the straight
    action; ``passed``: 10 or more steps
    with the goal behind (|alpha| > 90 deg) read as ahead (|alpha_hat| < 60 deg); else ``other``."""
    from lvs.geometry import NUM_ACTIONS

    last = [s["action"] for s in steps[-16:]]
    periodic = any(all(last[i] == last[i + p] for i in range(16 - p)) for p in range(1, 9))
    if len(last) == 16 and periodic and set(last) != {NUM_ACTIONS // 2}:
        return "circle"
    behind = sum(abs(s["alpha"]) > math.pi / 2 and abs(s["alpha_hat"]) < math.pi / 3 for s in steps)
    return "passed" if behind >= 10 else "other"


def summary(rows: list[dict]) -> None:
    by = defaultdict(list)
    for r in rows:
        by[r["ep"]].append(r)
    ends = {e: s[-1]["end"] for e, s in by.items()}
    print("ends:", dict(Counter(ends.values())))
    print("timeouts by kind:", dict(Counter(kind(s) for e, s in by.items() if ends[e] == "timeout")))
    for name, test in (("ahead (|alpha| < 60)", lambda a: a < math.pi / 3), ("behind (|alpha| > 120)", lambda a: a > 2 * math.pi / 3)):
        sel = [r for r in rows if test(abs(r["alpha"])) and r["gt_ratio"] is not None]
        for key in ("ratio", "also_ratio"):
            got = [(r[key] < 1) == (r["gt_ratio"] < 1) for r in sel if r.get(key) is not None]
            if got:
                print(f"{name}: {len(sel)} steps with a GT map; the sign of {key} - 1 matches the GT map's on {np.mean(got):.0%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("method")
    ap.add_argument("out", type=Path)
    ap.add_argument("--episodes", help="comma-separated episode indices (default: all)")
    ap.add_argument("--failures", type=Path, help="an lvs eval episodes.csv: replay METHOD's timeouts in it")
    ap.add_argument("--also", type=Path, help="another estimator run whose map's depth ratio is logged beside")
    ap.add_argument("--summary", action="store_true")
    a = ap.parse_args()
    if a.failures:
        eps = [int(r["episode"]) for r in csv.DictReader(a.failures.open())
               if r["method"] == a.method and r["success"] != "1" and r["collision"] != "1"]
    elif a.episodes:
        eps = [int(x) for x in a.episodes.split(",")]
    else:
        from lvs.dataset import load_episodes

        eps = list(range(len(load_episodes(a.dataset, None).episodes)))
    rows = replay(a.dataset, a.method, eps, a.also)
    a.out.write_text(json.dumps(rows))
    if a.summary:
        summary(rows)


if __name__ == "__main__":
    main()
