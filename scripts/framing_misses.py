"""How the object-goal failures of a policy miss the framing: at every step, the true object box's
IoU with the crop and its apparent size ratio (``lvs.objects.reached``, from the env), and the
object-reached rate by the crop's share of the image.

    .venv/bin/python scripts/framing_misses.py DATASET RUN[@option...] N

prints the rate per quartile of crop area and, over the failures, how many ever had the size
within the reach tolerance and how many ever had IoU >= 0.5 (docs/object-goals-history.md, "Aligning in place")."""

import sys

import numpy as np

from lvs.objects import REACH_IOU, REACH_SIZE
from lvs.rollout import run_episode
from trace_object_episodes import object_episodes  # scripts/, beside this file


def main(dataset: str, method: str, n: int) -> None:
    eset, env, ctrl, eps = object_episodes(dataset, method, n)
    rows = []
    for ep in eps:
        trace = []
        rec = run_episode(env, ctrl, ep, lambda *a: trace.append(env.object_outcome()))
        x0, y0, x1, y1 = ep.extra["goal_box"]
        rows.append((rec.object_success, (x1 - x0) * (y1 - y0) / eset.resolution ** 2,
                     [(o["object_iou"], o["object_size_ratio"]) for o in trace]))
    env.close()
    areas = np.array([a for _, a, _ in rows])
    edges = np.quantile(areas, [0, 0.25, 0.5, 0.75, 1])
    for lo, hi in zip(edges, edges[1:]):
        sel = [ok for ok, a, _ in rows if lo <= a <= hi]
        print(f"crop area {100 * lo:.1f}-{100 * hi:.1f}% of the image: {100 * np.mean(sel):.1f}% reached ({len(sel)} episodes)")
    bad = [t for ok, _, t in rows if not ok]
    size = sum(any(abs(r - 1) <= REACH_SIZE for _, r in t) for t in bad)
    place = sum(any(i >= REACH_IOU for i, _ in t) for t in bad)
    print(f"{len(bad)} failures: {size} had the apparent size within the tolerance at some step, {place} ever had IoU >= {REACH_IOU}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
