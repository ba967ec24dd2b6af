"""Where a policy driven by an estimated map goes wrong: along its own trajectories on a dataset,
at every step, the pooled 16x16 error of the map it saw against the GT map of the same view and
whether it took the action the same policy takes on the GT map.

    .venv/bin/python scripts/corr_closed_loop.py DATASET RUN@corr:CORR_RUN[@option...] [N]

prints, for reached and failed episodes, the agreement with the GT-map action and the pooled error,
by the GT map's valid share of the view (the overlap), and the last steps before each collision."""

import sys

import numpy as np

from eval.methods import make_controller
from lvs.correspondence import pooled
from lvs.dataset import load_episodes
from lvs.env import ServoNavEnv
from lvs.rollout import run_episode


def pooled_error(est: np.ndarray, gt: np.ndarray) -> float:
    pe, pg = pooled(est), pooled(gt)
    cell = pg[..., 2] > 0
    return float(np.hypot(pe[..., 0] - pg[..., 0], pe[..., 1] - pg[..., 1])[cell].mean()) if cell.any() else float("nan")


def main(dataset: str, method: str, n: int | None = None) -> None:
    eset = load_episodes(dataset, None)
    env = ServoNavEnv(scenes=eset.scenes, resolution=eset.resolution, max_steps=eset.max_steps)
    ctrl = make_controller(method, eset.resolution)
    ref = make_controller(method.split("@")[0], eset.resolution)  # the same policy on the GT map
    rows, episodes = [], []
    for ep in eset.episodes[:n]:
        steps = []

        def hook(obs, info, a, *rest):
            gt = obs["correspondence"]
            ref.reset(ep)
            steps.append((float((gt[..., 2] > 0.5).mean()), pooled_error(ctrl.explain().correspondence, gt),
                          int(a) == ref.act(obs, info)))

        rec = run_episode(env, ctrl, ep, hook)
        episodes.append((rec.success, rec.collision, steps))
        rows += [(rec.success, *s) for s in steps]
    env.close()
    r = np.array(rows, dtype=float)
    print(f"{sum(e[0] for e in episodes)} of {len(episodes)} reached, {sum(e[1] for e in episodes)} collisions")
    for name, keep in (("reached", r[:, 0] == 1), ("failed", r[:, 0] == 0)):
        print(f"{name}: {keep.sum():.0f} steps, agreement with the GT-map action {100 * r[keep, 3].mean():.1f}%, "
              f"pooled error {np.nanmean(r[keep, 2]):.1f} px")
    for lo, hi in ((0, 0.05), (0.05, 0.15), (0.15, 0.3), (0.3, 0.6), (0.6, 1.01)):
        keep = (r[:, 1] >= lo) & (r[:, 1] < hi)
        if keep.any():
            print(f"overlap {lo:.2f}-{hi:.2f}: {keep.sum():5d} steps, agreement {100 * r[keep, 3].mean():5.1f}%, "
                  f"pooled error {np.nanmean(r[keep, 2]):5.1f} px")
    for ok, coll, steps in episodes:
        if coll:
            print("collision: " + " ".join(f"{o:.2f}/{e:.0f}{'' if same else '!'}" for o, e, same in steps[-8:]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
