"""Time one servo step of a shipped pose servo, compiled, on real weights (docs/images-only-history.md, session 41).

    uv run python scripts/servo_step_ms.py [--runs models/pose-128-ft4-s0,...] [--corr CORR_RUN] [--steps 100] [--label NAME]

Prints one JSON line of medians in ms: one estimator pass with the goal's features kept, the
mirrored pair of passes, the regressors at batch 1, the mirrored reading, the whole pose step and
that with the clearance check (``@mirror@safe``, the chosen servo's networks). ``lvs benchmark``
times the same steps on freshly initialised networks; this script exists to compare two
checkouts on one machine, one after the other and alternating, since the machine's speed drifts
between runs more than the change being measured:

    git worktree add /tmp/before COMMIT
    for i in 1 2 3; do
      uv run python scripts/servo_step_ms.py --label after
      (cd /tmp/before && $OLDPWD/.venv/bin/python $OLDPWD/scripts/servo_step_ms.py --label before)
    done

(run from a checkout's root, the script imports that checkout's packages and reads its models).
Two estimators on one checkout alternate the same way, ``--corr A --label a`` then ``--corr B --label b``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.getcwd())  # this checkout's packages, before an installed one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="models/pose-128-ft4-s0,models/pose-128-ft4-s1,models/pose-128-ft4-s2",
                    help="pose run folders joined as one ensemble (comma-separated)")
    ap.add_argument("--corr", default=None, help="an estimator run every member reads instead of its own (RUN@corr:CORR_RUN)")
    ap.add_argument("--clearance", default="models/clearance-128", help="the clearance run of @safe")
    ap.add_argument("--steps", type=int, default=100, help="timed steps per figure (after two warm-up steps)")
    ap.add_argument("--label", default="", help="a name printed with the figures")
    args = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the lvs CLI sets it
    from lvs.proc import COMPILE_ENV, use_servo_threads

    os.environ[COMPILE_ENV] = "1"  # lvs eval --compile
    import torch

    use_servo_threads()
    from train.clearance import load as load_clearance
    from train.safe import SafeController
    from train.poseservo import PoseController

    pose = PoseController.from_run([Path(r) for r in args.runs.split(",")], corr=args.corr and Path(args.corr))
    pose.mirror = True
    safe = SafeController(pose, load_clearance(Path(args.clearance)), clear=2.0)  # never clear: always checks
    est, forward = pose.readers[0][0], pose.readers[0][1]
    imgs = np.random.default_rng(0).integers(0, 256, (129, pose.resolution, pose.resolution, 3), dtype=np.uint8)
    goal, k = imgs[-1], iter(range(10**9))

    def ms(fn) -> float:
        fn(), fn()
        times = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return round(float(np.median(times)) * 1e3, 2)

    est.estimate_pair(imgs[0], goal)  # both goal features kept
    out = {"label": args.label, "pass": ms(lambda: est.estimate(imgs[next(k) % 128], goal)),
           "pair": ms(lambda: est.estimate_pair(imgs[next(k) % 128], goal))}
    pose.act({"rgb": imgs[0], "goal_rgb": goal}, {})
    x = pose.last_input[None]
    with torch.no_grad():
        out["regressors_batch1"] = ms(lambda: forward(x))
    out["pose_step"] = ms(lambda: pose.act({"rgb": imgs[next(k) % 128], "goal_rgb": goal}, {}))
    out["pose_step_safe"] = ms(lambda: safe.act({"rgb": imgs[next(k) % 128], "goal_rgb": goal}, {}))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
