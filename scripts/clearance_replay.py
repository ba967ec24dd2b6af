"""What a memory for the clearance check would have done on a servo's own steps (docs/images-only-history.md, session 43):
``uv run python scripts/clearance_replay.py DATASET METHOD OUT.json --episodes 13,21,...``.

Drives METHOD (any method guarded by ``@safe:RUN``) on the chosen episodes of DATASET and logs, at
each step, the pose, the clearance net's reading of the 7 headings, the scene's exact free distances
along them and the action taken. Then, for two memories of the last ``--steps`` readings, it prints
how many of the collisions' final actions each would have blocked (remembered free distance below
``--clear``) and how many steps of the successes it would have blocked where the true free distance
was at least ``--clear``:

- *points*: each reading places a point one robot radius beyond it (the first ``@recall`` design,
  commit a4d05de; the disc's sweep to the points of the earlier steps);
- *grid*: ``train.safe.ObstacleMemory``, the carved grid of the robot's centre that ``@recallN`` keeps.

With ``--summary`` an existing OUT.json is read instead of driving again."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def drive(dataset: Path, method: str, episodes: list[int]) -> list[dict]:
    from eval.methods import make_controller
    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv
    from lvs.proc import use_servo_threads
    from lvs.rollout import run_episode
    from train.clearance import free_distances

    eset = load_episodes(dataset, None)
    use_servo_threads()
    ctrl = make_controller(method, eset.resolution)
    rows = []
    for i in episodes:
        ep = eset.episodes[i]
        env = ServoNavEnv(scenes=[ep.scene], resolution=eset.resolution)
        steps: list[dict] = []

        def hook(obs, info, action, reward, term, trunc, ninfo, c, env=env, steps=steps):
            steps.append({"pose": [float(v) for v in info["pose"]], "raw": [float(v) for v in c.last_free],
                          "true": free_distances(env.world.scene, info["pose"]).tolist(), "action": int(action)})

        rec = run_episode(env, ctrl, ep, on_step=hook)
        env.close()
        rows.append({"ep": i, "scene": ep.scene, "range": ep.range, "end": "S" if rec.success else "C" if rec.collision else "T", "steps": steps})
        print(i, rows[-1]["end"], len(steps), flush=True)
    return rows


def points_free(steps: list[dict], t: int, n: int) -> np.ndarray:
    """The first design: a point one radius beyond each reading below 0.9 m of the ``n`` steps before ``t``."""
    from lvs.geometry import HEADING_OFFSETS
    from lvs.scenes import ROBOT_RADIUS
    from train.safe import sweep

    pts = []
    for s in steps[max(0, t - n) : t]:
        x, y, th = s["pose"]
        raw = np.asarray(s["raw"])
        near = np.flatnonzero(raw < 0.9)
        head = th + np.asarray(HEADING_OFFSETS)[near]
        r = raw[near] + ROBOT_RADIUS
        pts.append(np.stack([x + r * np.cos(head), y + r * np.sin(head)], 1))
    return sweep(np.concatenate(pts) if pts else np.zeros((0, 2)), steps[t]["pose"], ROBOT_RADIUS)


def grid_free(steps: list[dict], t: int, n: int) -> np.ndarray:
    """``train.safe.ObstacleMemory(n)`` after the readings of steps ``t - n`` .. ``t``, at step ``t``'s pose
    (the simulator's poses are the odometry's, up to the frame)."""
    from train.safe import ObstacleMemory

    mem = ObstacleMemory(n)
    for s in steps[max(0, t - n) : t + 1]:
        mem.pose = tuple(s["pose"])
        mem.add(np.asarray(s["raw"]))
    return mem.free()


def summary(rows: list[dict], n: int, clear: float) -> None:
    for name, free in (("points", points_free), ("grid", grid_free)):
        caught = cols = blocked = steps = spoiled = wins = 0
        for ep in rows:
            st = ep["steps"]
            if ep["end"] == "C":
                cols += 1
                caught += bool(free(st, len(st) - 1, n)[st[-1]["action"]] < clear)
            elif ep["end"] == "S":
                wins += 1
                bad = [bool(free(st, t, n)[s["action"]] < clear and s["true"][s["action"]] >= clear) for t, s in enumerate(st)]
                blocked, steps, spoiled = blocked + sum(bad), steps + len(bad), spoiled + any(bad)
        print(f"{name}: collisions whose last action it blocks {caught}/{cols}; successes' steps blocked though free "
              f"{blocked}/{steps} (in {spoiled} of {wins} successes)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("method")
    ap.add_argument("out", type=Path)
    ap.add_argument("--episodes", default="", help="comma-separated episode indices")
    ap.add_argument("--steps", type=int, default=30, help="readings remembered besides the current one")
    ap.add_argument("--clear", type=float, default=0.4, help="the free distance the check keeps (m)")
    ap.add_argument("--summary", action="store_true", help="read OUT.json instead of driving")
    a = ap.parse_args()
    if a.summary:
        rows = json.loads(a.out.read_text())
    else:
        rows = drive(a.dataset, a.method, [int(i) for i in a.episodes.split(",") if i])
        a.out.write_text(json.dumps(rows))
    summary(rows, a.steps, a.clear)


if __name__ == "__main__":
    main()
