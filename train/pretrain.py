"""``lvs pretrain``: supervised training on the oracle's actions (cross-entropy), validation
accuracy on a held-out dataset, periodic atomic checkpoints, resume after kill, clean NaN stop.

Run folder (CONTRACTS §4, ``train.rundir``): ``config.json``, ``model.safetensors`` (the latest
weights), ``metrics.jsonl``, ``tb/`` (TensorBoard), ``checkpoints/step-NNNNNNN/`` (model, optimizer,
state).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from lvs.errors import Diverged
from lvs.proc import share_cores
from train.configs import PRETRAIN_KIND, PretrainConfig  # noqa: F401  (PretrainConfig re-exported)

RUN_KIND = PRETRAIN_KIND


def lr_at(cfg: PretrainConfig, step: int) -> float:
    """Learning rate of step ``step`` (0-based): cosine decay to 0 over ``steps``, or constant."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))


def evaluate(model, data, cfg_model, frames: np.ndarray, device: str, batch: int = 256) -> dict:
    """Accuracy, mean cross-entropy and mirror-TTA accuracy on ``frames`` of ``data`` (eval mode,
    no grad); ``predictions`` holds the plain argmax of every frame."""
    import torch
    import torch.nn.functional as Fn

    from train.data import model_inputs
    from train.inputs import mirror_average

    model.eval()
    correct_tta, loss_sum, preds = 0, 0.0, []
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            idx = frames[i : i + batch]
            x = [t.to(device) for t in model_inputs(data, idx, cfg_model)]
            y = torch.from_numpy(data.action[idx]).to(device)
            logits = model(*x)
            loss_sum += float(Fn.cross_entropy(logits, y, reduction="sum"))
            preds.append(logits.argmax(1).cpu().numpy())
            correct_tta += int((mirror_average(model, x, cfg_model, logits).argmax(1) == y).sum())
    model.train()
    p = np.concatenate(preds) if preds else np.zeros(0, np.int64)
    return {"accuracy": float((p == data.action[frames]).mean()) if len(p) else float("nan"),
            "loss": loss_sum / len(frames), "accuracy_mirror_tta": correct_tta / len(frames), "predictions": p}


def run(cfg: PretrainConfig) -> Path:
    import torch
    import torch.nn.functional as Fn
    from tqdm import tqdm

    from lvs.dataset import dataset_meta
    from train.data import TrainData, model_inputs
    from train.inputs import mirror
    from train.models import build_model
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, write_json_atomic

    mcfg = cfg.model
    resuming = prepare_run_dir(cfg.out, RUN_KIND, cfg.identity(), "pretrain")
    run_dir = cfg.out
    vmeta = dataset_meta(cfg.val) if cfg.val else None
    full_cfg = {"kind": RUN_KIND, "identity": cfg.identity(), "steps": cfg.steps,
                "dataset_split": dataset_meta(cfg.dataset)["split"], "val_split": vmeta["split"] if vmeta else None,
                "argv": sys.argv}
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step = 0
    checkpoints = Checkpoints(run_dir, "step")
    ck = checkpoints.latest() if resuming else None
    if ck is not None:
        step = int(checkpoints.load(ck, opt, {"model": model})["step"])
    write_json_atomic(run_dir / "config.json", {**full_cfg, "model": mcfg.to_dict()})

    data = TrainData.load_union([cfg.dataset, *cfg.extra], smooth=mcfg.smooth, corr=mcfg.corr)  # --corr: the estimator's maps
    val = TrainData.load(cfg.val, smooth=mcfg.smooth, corr=mcfg.corr) if cfg.val else None
    pool = data.indices(mcfg.name)
    vframes = None
    if val is not None:
        vpool = val.indices(mcfg.name)
        vframes = np.sort(np.random.default_rng(1234).choice(vpool, size=min(cfg.val_frames, len(vpool)), replace=False))

    log = MetricsLog(run_dir, "step", step if ck is not None else None)
    bar = tqdm(total=cfg.steps, initial=step, desc=f"pretrain {mcfg.name}", unit="step", file=sys.stderr, dynamic_ncols=True)
    model.train()
    last_good = step
    t_last, n_last = time.perf_counter(), step
    try:
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])  # batch of step s is fixed: resume-exact
            idx = rng.choice(pool, size=min(cfg.batch_size, len(pool)), replace=len(pool) < cfg.batch_size)
            x = model_inputs(data, idx, mcfg)
            y = torch.from_numpy(data.action[idx])
            if cfg.augment:
                x, y = mirror(x, y, rng.random(len(idx)) < 0.5, mcfg)
            x, y = [t.to(cfg.device) for t in x], y.to(cfg.device)
            logits = model(*x)
            loss = Fn.cross_entropy(logits, y)
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at step {step + 1}; kept the checkpoint of step {last_good} in {run_dir}")
            for group in opt.param_groups:
                group["lr"] = lr_at(cfg, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0 or step == cfg.steps:
                now = time.perf_counter()
                sps = (step - n_last) * cfg.batch_size / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                acc = float((logits.argmax(1) == y).float().mean())
                log({"step": step, "loss": loss.item(), "train_batch_accuracy": acc, "samples_per_s": sps, "lr": lr_at(cfg, step - 1)})
                bar.set_postfix(loss=f"{loss.item():.3f}", acc=f"{acc:.2f}")
                share_cores()  # under lvs reproduce: follow the steps running beside this one
            if vframes is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                ev = evaluate(model, val, mcfg, vframes, cfg.device)
                log({"step": step, "val_accuracy": ev["accuracy"], "val_loss": ev["loss"],
                     "val_accuracy_mirror_tta": ev["accuracy_mirror_tta"]})
                bar.set_postfix(loss=f"{loss.item():.3f}", val_acc=f"{ev['accuracy']:.3f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                checkpoints.save(step, model, opt, {"step": step}, full_cfg)
                last_good = step
    finally:
        bar.close()
        log.close()
    return run_dir
