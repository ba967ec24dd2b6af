"""Episode metrics, each a small function of episode records, with 95% intervals.

- success rate (overall, short, long, per scene family): Wilson score interval;
- SPL (Anderson et al. 2018, "On Evaluation of Embodied Navigation Agents"):
  ``S * l / max(l, p)`` with ``l`` the oracle's path length for the episode (0.1 m per oracle step)
  and ``p`` the path the agent drove; mean with a normal-approximation interval;
- final position / heading error, steps: mean with a normal-approximation interval;
- collisions: count and rate;
- object goals (``lvs.objects``): the object-reaching success rate over the episodes that have an
  object goal, overall and per family, with its Wilson interval.
"""

from __future__ import annotations

import math

import numpy as np

from lvs.geometry import STEP_FORWARD

Z95 = 1.959963984540054


def wilson(k: int, n: int) -> tuple[float, float]:
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + Z95**2 / n
    c = (p + Z95**2 / (2 * n)) / d
    h = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def mean_ci(x) -> tuple[float, tuple[float, float]]:
    x = np.asarray(list(x), dtype=float)
    if len(x) == 0:
        return float("nan"), (float("nan"), float("nan"))
    m = float(x.mean())
    if len(x) < 2:
        return m, (m, m)
    h = Z95 * float(x.std(ddof=1)) / math.sqrt(len(x))
    return m, (m - h, m + h)


def spl(record) -> float:
    if not record.success:
        return 0.0
    steps = record.episode.oracle_steps
    shortest = (steps * STEP_FORWARD) if steps else record.path_length
    return shortest / max(shortest, record.path_length, 1e-9)


def _rate(records) -> dict:
    k = sum(r.success for r in records)
    lo, hi = wilson(k, len(records))
    return {"rate": (k / len(records)) if records else float("nan"), "ci95": [lo, hi], "n": len(records)}


def chosen_success(summary: dict, prefix: str = "") -> float:
    """What chooses a finetune's ``best/`` on --val: each goal's own success where the val split has
    crop goals (``task_success_rate``), else the success rate. ``prefix``: ``"eval_"`` for a row of
    a run's metrics.jsonl."""
    return summary.get(prefix + "task_success_rate", summary[prefix + "success_rate"])


def summarize(records) -> dict:
    """The CONTRACTS §4 fields (plus intervals, per-family rates and more) for one method."""
    from lvs.scenes import parse_scene_id

    short = [r for r in records if r.episode.range == "short"]
    long_ = [r for r in records if r.episode.range == "long"]
    fams: dict[str, list] = {}
    for r in records:
        fams.setdefault(parse_scene_id(r.episode.scene)[0], []).append(r)
    overall = _rate(records)
    spl_m, spl_ci = mean_ci(spl(r) for r in records)
    pos_m, pos_ci = mean_ci(r.final_position_error_m for r in records)
    head_m, head_ci = mean_ci(r.final_heading_error_rad for r in records)
    steps_m, steps_ci = mean_ci(r.steps for r in records)
    coll = sum(r.collision for r in records)
    objs = [r for r in records if getattr(r, "object_success", None) is not None]
    extra = {}
    if objs:
        k = sum(r.object_success for r in objs)
        ofams: dict[str, list] = {}
        for r in objs:
            ofams.setdefault(parse_scene_id(r.episode.scene)[0], []).append(r)
        task = sum(r.object_success if r.object_success is not None else r.success for r in records)
        extra = {"object_episodes": len(objs), "object_success_rate": k / len(objs), "object_success_rate_ci95": list(wilson(k, len(objs))),
                 "object_success_rate_by_family": {f: {"rate": sum(r.object_success for r in v) / len(v),
                                                       "ci95": list(wilson(sum(r.object_success for r in v), len(v))), "n": len(v)}
                                                   for f, v in sorted(ofams.items())},
                 # each goal's own success: the object reached for a crop goal, the pose for a view goal
                 "task_success_rate": task / len(records)}
    return {
        "success_rate": overall["rate"],
        "success_rate_ci95": overall["ci95"],
        "success_rate_short": _rate(short)["rate"],
        "success_rate_short_ci95": _rate(short)["ci95"],
        "success_rate_long": _rate(long_)["rate"],
        "success_rate_long_ci95": _rate(long_)["ci95"],
        "success_rate_by_family": {f: _rate(v) for f, v in sorted(fams.items())},
        "spl": spl_m,
        "spl_ci95": list(spl_ci),
        "episodes": len(records),
        "episodes_short": len(short),
        "episodes_long": len(long_),
        "final_position_error_m": pos_m,
        "final_position_error_m_ci95": list(pos_ci),
        "final_heading_error_rad": head_m,
        "final_heading_error_rad_ci95": list(head_ci),
        "steps": steps_m,
        "steps_ci95": list(steps_ci),
        "collisions": coll,
        "collision_rate": coll / len(records) if records else float("nan"),
        **extra,
    }
