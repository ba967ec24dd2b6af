"""``lvs report``: summaries of run folders.

- ``pretrain``: held-out accuracy of pretrain runs on a dataset, with what limits it: mirror-TTA
  accuracy, accuracy within one action, and accuracy by how clear the oracle's decision was (the gap
  between its best and second-best action value);
- ``finetune``: success before finetuning, at the best evaluation and at the end, with the update
  speed and every evaluation of the learning curve.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lvs.errors import UserError
from lvs.metrics import chosen_success


def _run_kind(run: Path, kinds: tuple[str, ...]) -> dict:
    from train.rundir import read_run_config

    cfg = read_run_config(run, "run")
    if cfg.get("kind") not in kinds:
        raise UserError(f"{run} is a {cfg.get('kind', 'unknown')!r} folder, not a {' or '.join(kinds)} run; give such a run folder")
    return cfg


def oracle_gaps(root: Path) -> np.ndarray:
    """Gap between the oracle's best and second-best action value of every frame (episode, frame order)."""
    import pyarrow.parquet as pq

    from lvs import features as F

    v, e, f = [], [], []
    for p in sorted(Path(root).glob("data/*/*.parquet")):
        t = pq.read_table(p, columns=[F.ORACLE_VALUES, "episode_index", "frame_index"])
        v.append(t[F.ORACLE_VALUES].combine_chunks().flatten().to_numpy().reshape(-1, 7))
        e.append(t["episode_index"].to_numpy())
        f.append(t["frame_index"].to_numpy())
    v = np.concatenate(v)[np.lexsort((np.concatenate(f), np.concatenate(e)))]
    s = np.sort(v, 1)
    return s[:, -1] - s[:, -2]


def pretrain_report(dataset: Path, runs: list[Path]) -> dict:
    from train.data import TrainData
    from train.models import load_model
    from train.pretrain import evaluate

    for r in runs:
        _run_kind(r, ("lvs-pretrain", "lvs-finetune"))
    data = TrainData.load(dataset)
    gap = oracle_gaps(dataset)
    out = {}
    for run in runs:
        m = load_model(run)
        if m.cfg.resolution != data.resolution:
            raise UserError(f"{run} is {m.cfg.resolution}x{m.cfg.resolution} but {dataset} is {data.resolution}x{data.resolution}; use a dataset of the run's resolution")
        idx = data.indices(m.cfg.name)
        ev = evaluate(m, data, m.cfg, idx, "cpu")
        p, y, clear = ev["predictions"], data.action[idx], gap[idx] > 0.02
        out[str(run)] = {
            "model": m.cfg.name,
            "frames": int(len(idx)),
            "accuracy": round(ev["accuracy"], 4),
            "accuracy_mirror_tta": round(ev["accuracy_mirror_tta"], 4),
            "within_one_action": round(float((np.abs(p - y) <= 1).mean()), 4),
            "accuracy_clear_decisions": round(float((p == y)[clear].mean()), 4),
            "clear_fraction": round(float(clear.mean()), 4),
            "accuracy_near_ties": round(float((p == y)[~clear].mean()), 4),
        }
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def finetune_report(runs: list[Path]) -> str:
    from train.rundir import read_metrics

    for r in runs:
        _run_kind(r, ("lvs-finetune",))
    lines = ["| run | updates | before (short / long) | best (at update) | last (short / long) | last SPL | ms / update | success at each evaluation |",
             "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        rows = read_metrics(r)
        ev = [x for x in rows if "eval_success_rate" in x]
        ms = sorted(x["update_ms"] for x in rows if "update_ms" in x)
        if not ev:
            lines.append(f"| {r.name} | – | no evaluations (run without --val) | | | | | |")
            continue
        a, z = ev[0], ev[-1]
        chose = lambda x: chosen_success(x, "eval_")  # what chose best/
        best = max(ev, key=chose)
        f = lambda x: f"{_pct(x['eval_success_rate'])} ({_pct(x['eval_success_rate_short'])} / {_pct(x['eval_success_rate_long'])})"
        med = ms[len(ms) // 2] if ms else float("nan")
        curve = " → ".join(f"{100 * x['eval_success_rate']:.0f}" for x in ev)
        lines.append(f"| {r.name} | {z['updates']} | {f(a)} | {_pct(chose(best))} ({best['updates']}) | {f(z)} | "
                     f"{z['eval_spl']:.3f} | {med:.0f} | {curve} |")
    return "\n".join(lines) + "\n"


def pretrain_report_json(dataset: Path, runs: list[Path]) -> str:
    return json.dumps(pretrain_report(dataset, runs), indent=1) + "\n"
