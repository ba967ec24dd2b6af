"""Pretrain benchmark: loader samples/s against what a training step consumes at batch 128, and
ms per training step (forward + backward + Adam) of every model at 128x128 and 256x256."""

from __future__ import annotations

import time

import numpy as np


def _step_ms(name: str, resolution: int, batch: int, reps: int) -> float:
    import torch

    from train.models import ModelConfig, build_model

    cfg = ModelConfig(name=name, resolution=resolution)
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    n_in = 1 if name in ("lvs", "locomotion") else 2
    xs = [torch.randn(batch, cfg.in_channels, resolution, resolution) for _ in range(n_in)]
    y = torch.randint(0, 7, (batch,))
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        loss = torch.nn.functional.cross_entropy(model(*xs), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _loader_samples_per_s(data, name: str, batch: int, seconds: float) -> float:
    from train.data import model_inputs
    from train.models import ModelConfig

    cfg = ModelConfig(name=name, resolution=data.resolution)
    pool = data.indices(name)
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        model_inputs(data, rng.choice(pool, batch), cfg)
        n += batch
    return n / (time.perf_counter() - t0)


def bench_pretrain(dataset=None, batch: int = 128, reps: int = 3) -> dict:
    import torch

    from train.models import MODEL_NAMES

    torch.set_num_threads(max(1, torch.get_num_threads()))
    out: dict = {"batch": batch, "torch_threads": torch.get_num_threads(), "step_ms": {}}
    for res in (128, 256):
        for name in MODEL_NAMES:
            out["step_ms"][f"{name}_{res}"] = round(_step_ms(name, res, batch, reps), 1)
    if dataset is not None:
        from train.data import TrainData

        data = TrainData.load(dataset)
        res = data.resolution
        out["loader"] = {}
        for name in MODEL_NAMES:
            consume = batch / (out["step_ms"].get(f"{name}_{res}", _step_ms(name, res, batch, reps)) / 1e3)
            load = _loader_samples_per_s(data, name, batch, 2.0)
            out["loader"][name] = {
                "loader_samples_per_s": round(load, 1),
                "train_consumes_samples_per_s": round(consume, 1),
                "ratio": round(load / consume, 2),
            }
    return out
