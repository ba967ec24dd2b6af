"""Held-out accuracy of pretrain runs, with what limits it: accuracy within one action, and by how
clear the oracle's decision was (gap between its best and second-best action value).

    uv run python scripts/pretrain_report.py datasets/paper-test-128 runs/pretrain-lvs [runs/...]
"""

import glob
import json
import sys

import numpy as np
import pyarrow.parquet as pq
import torch

from train.data import TrainData, model_inputs
from train.models import load_model
from train.pretrain import evaluate


def oracle_gaps(root):
    v, e, f = [], [], []
    for p in sorted(glob.glob(f"{root}/data/*/*.parquet")):
        t = pq.read_table(p, columns=["observation.oracle_values", "episode_index", "frame_index"])
        v.append(t["observation.oracle_values"].combine_chunks().flatten().to_numpy().reshape(-1, 7))
        e.append(t["episode_index"].to_numpy())
        f.append(t["frame_index"].to_numpy())
    v = np.concatenate(v)[np.lexsort((np.concatenate(f), np.concatenate(e)))]
    s = np.sort(v, 1)
    return s[:, -1] - s[:, -2]


def main(val_root, *runs):
    val = TrainData.load(val_root)
    gap = oracle_gaps(val_root)
    out = {}
    for run in runs:
        m = load_model(run)
        idx = val.indices(m.cfg.name)
        preds = []
        with torch.no_grad():
            for i in range(0, len(idx), 256):
                preds.append(m(*model_inputs(val, idx[i : i + 256], m.cfg)).argmax(1).numpy())
        p = np.concatenate(preds)
        y = val.action[idx]
        g = gap[idx]
        clear = g > 0.02
        out[run] = {
            "model": m.cfg.name,
            "frames": int(len(idx)),
            "accuracy": round(float((p == y).mean()), 4),
            "accuracy_mirror_tta": round(evaluate(m, val, m.cfg, idx, "cpu")["accuracy_mirror_tta"], 4),
            "within_one_action": round(float((np.abs(p - y) <= 1).mean()), 4),
            "accuracy_clear_decisions": round(float((p == y)[clear].mean()), 4),
            "clear_fraction": round(float(clear.mean()), 4),
            "accuracy_near_ties": round(float((p == y)[~clear].mean()), 4),
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:])
