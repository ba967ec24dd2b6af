"""Per-step trace of a policy on the object-goal episodes of a dataset: at every step, how many
pixels of the map the policy saw are valid (0: the object is out of view) and the action taken.

    .venv/bin/python scripts/trace_object_episodes.py DATASET RUN[@option...] N [OUT.json]

prints the share of steps with an empty map in reached and failed episodes, how the failures end
(collision, timeout) and the last 16 steps of each failure as `valid-pixels:action` (`*`: not the argmax, a step
taken by ``@unloop`` or ``@eps``; `rDEG`: an ``@align`` rotation in place)."""

import json
import sys

import numpy as np

from lvs.dataset import load_episodes
from lvs.env import ServoNavEnv
from eval.methods import make_controller
from lvs.controllers import Motion
from lvs.rollout import run_episode


def object_episodes(dataset: str, method: str, n: int):
    """(episode set, env, controller, the first ``n`` object-goal episodes) of ``dataset`` and the
    ``lvs eval`` method string ``method``: what the object-goal diagnostics run."""
    eset = load_episodes(dataset, None)
    env = ServoNavEnv(scenes=eset.scenes, resolution=eset.resolution, max_steps=eset.max_steps)
    ctrl = make_controller(method, eset.resolution)  # the same method strings as lvs eval
    return eset, env, ctrl, [e for e in eset.episodes if e.extra.get("goal_object") is not None][:n]


def main(dataset: str, method: str, n: int, out: str | None = None) -> None:
    eset, env, ctrl, eps = object_episodes(dataset, method, n)
    episodes = []
    for ep in eps:
        trace = []
        def hook(obs, info, a, *rest):
            x = ctrl.explain()  # "*": the action is not the argmax (an @unloop or @eps step); "rDEG": an @align rotation in place
            step = f"r{np.degrees(a.heading_offset):+.0f}" if isinstance(a, Motion) else f"{int(a)}{'' if int(a) == int(np.argmax(x.values)) else '*'}"
            trace.append((int((x.correspondence[..., 2] > 0).sum()), step))

        rec = run_episode(env, ctrl, ep, hook)
        episodes.append({"reached": bool(rec.object_success), "collision": rec.collision, "trace": trace})
    env.close()
    ok = [e for e in episodes if e["reached"]]
    bad = [e for e in episodes if not e["reached"]]
    empty = lambda es: 100 * np.mean([np.mean([v == 0 for v, _ in e["trace"]]) for e in es]) if es else float("nan")  # noqa: E731
    print(f"{len(ok)} of {len(episodes)} reached; steps with an empty map: {empty(ok):.1f}% in those, {empty(bad):.1f}% in the "
          f"{len(bad)} failures ({sum(e['collision'] for e in bad)} collisions, "
          f"{sum(len(e['trace']) >= eset.max_steps for e in bad)} timeouts)")
    for e in bad:
        print(("collision " if e["collision"] else "") + " ".join(f"{v}:{a}" for v, a in e["trace"][-16:]))
    if out:
        json.dump(episodes, open(out, "w"))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), *sys.argv[4:5])
