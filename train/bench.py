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


def _update_ms(resolution: int, batch: int, reps: int, amp: bool, channels_last: bool, compile: bool) -> float:
    """Median ms of one full DQN update (target + double-DQN passes, Huber, clamp, RMSprop)."""
    import torch

    from train.data import ONLINE_ARRAYS
    from train.finetune import FinetuneConfig, QFunction, dqn_update
    from train.models import ModelConfig, build_model

    cfg = FinetuneConfig(out="/nonexistent", model="lvs", batch_size=batch, learning_starts=batch)
    model, target = build_model(ModelConfig(resolution=resolution)), build_model(ModelConfig(resolution=resolution))
    target.load_state_dict(model.state_dict())
    target.eval()
    cb = batch if compile else None
    q = QFunction(model, amp, channels_last, "cpu", cb, dueling=True)
    qt = QFunction(target, amp, channels_last, "cpu", cb, dueling=True)
    qt.load_from(q)
    params = q.parameters()
    opt = torch.optim.RMSprop(params, lr=cfg.lr)
    rng = np.random.default_rng(0)

    def arrays():
        c = rng.normal(0, 8, (batch, resolution, resolution, 3)).astype(ONLINE_ARRAYS["corr"][0])
        c[..., 2] = 1
        return {"corr": c}

    b = (arrays(), rng.integers(0, 7, batch), rng.random(batch, dtype=np.float32) * 0.1, rng.random(batch) < 0.1, arrays())
    warm = 3 if compile else 1
    times = []
    for i in range(reps + warm):
        t0 = time.perf_counter()
        dqn_update(q, qt, opt, params, b, cfg)
        if i >= warm:
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def bench_finetune(resolution: int = 128, seconds: float = 4.0, reps: int = 8, compile: bool = True) -> dict:
    """Finetune figures: the collector's env steps/s - the training path without updates: env
    worker processes stepping round-robin while this process acts (epsilon-greedy) and stores each
    observation in the replay buffer - with 1 and 2 workers, beside the bare render fps of one
    process (measured before and after); ms per DQN update at batch 128 for each CPU variant tried
    (float32, channels-last, + bfloat16 autocast, + torch.compile); the extrapolated hours of the
    paper's 50k updates."""
    import torch

    from lvs.scenes import default_scene_ids, load_scene
    from lvs.sim import World
    from train.data import ONLINE_ARRAYS
    from train.finetune import EnvWorker, FinetuneConfig, QFunction, ReplayBuffer, _env_kwargs
    from train.models import ModelConfig, build_model

    world = World(load_scene(default_scene_ids("train")[0]), resolution)
    rng = np.random.default_rng(0)
    poses = [world.scene.sample_free_pose(rng, 0.3) for _ in range(64)]

    def bare_render_fps(sec: float) -> float:
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < sec:
            world.render(poses[k % len(poses)])
            k += 1
        return k / (time.perf_counter() - t0)

    model = build_model(ModelConfig(resolution=resolution)).eval()
    q = QFunction(model, True, True, "cpu")
    # one scene, as the render figure: a worker loads each scene it meets once (~1 s), which a long
    # run amortises but a few seconds of benchmark would not
    cfg = FinetuneConfig(out="/nonexistent", model="lvs", max_steps=50, scenes=[default_scene_ids("train")[0]])

    def collector(n_workers: int, sec: float) -> float:
        """The training path without updates: env workers step round-robin, this process acts
        (epsilon 0.3) and stores every observation in the replay buffer."""
        envs = [EnvWorker(_env_kwargs(cfg, resolution), "lvs", 0, 0) for _ in range(n_workers)]
        buf = ReplayBuffer(4096, {"corr": ((resolution, resolution, 3), ONLINE_ARRAYS["corr"][0])}, streams=n_workers)
        started = 0
        for w in envs:
            w.send("reset", started)
            started += 1
        resetting = [True] * n_workers
        obs = [None] * n_workers
        a_sent = [None] * n_workers
        steps, i, t0 = 0, 0, None
        while t0 is None or time.perf_counter() - t0 < sec:
            out = envs[i].recv()
            if resetting[i]:
                obs[i] = out[0]
                buf.start(obs[i], i)
            else:
                obs[i], r, term, trunc, _ = out
                buf.add(a_sent[i], r, term, obs[i], i)
                steps += 1 if t0 is not None else 0
                if term or trunc:
                    envs[i].send("reset", started)
                    started += 1
                    resetting[i] = True
                    i = (i + 1) % n_workers
                    continue
            if t0 is None and all(o is not None for o in obs):
                t0 = time.perf_counter()  # every worker is up: start the clock
            if rng.random() < 0.3:
                a = int(rng.integers(7))
            else:
                with torch.inference_mode():
                    a = int(q({"corr": obs[i]["corr"][None]})[0].argmax())
            a_sent[i] = a
            envs[i].send("step", a)
            resetting[i] = False
            i = (i + 1) % n_workers
        rate = steps / (time.perf_counter() - t0)
        for w in envs:
            w.close()
        return rate

    r0 = bare_render_fps(seconds / 2)
    c1 = collector(1, seconds)
    c2 = collector(2, seconds)
    r1 = bare_render_fps(seconds / 2)
    world.close()
    render = (r0 + r1) / 2
    out = {
        f"render_fps_{resolution}": round(render, 1),
        f"collector_env_steps_per_s_{resolution}_1_worker": round(c1, 1),
        f"collector_env_steps_per_s_{resolution}_2_workers": round(c2, 1),
        f"collector_over_render_{resolution}_1_worker": round(c1 / render, 3),
        f"collector_over_render_{resolution}_2_workers": round(c2 / render, 3),
        "torch_threads": torch.get_num_threads(),
    }
    step_med = 1.0 / c2
    variants = [("float32", False, False, False), ("channels_last", False, True, False), ("channels_last_bf16", True, True, False)]
    if compile:
        variants.append(("channels_last_bf16_compile", True, True, True))
    for name, amp, cl, comp in variants:
        out[f"update_ms_{resolution}_{name}"] = round(_update_ms(resolution, 128, reps, amp, cl, comp), 1)
    best = out[f"update_ms_{resolution}_{variants[-1][0]}"]
    out["default_variant"] = variants[-1][0]
    # the env steps in a worker while the learner updates, so an update costs the larger of the two
    per_update_s = max(best / 1e3, step_med)
    out["paper_50k_updates_hours"] = round(50000 * per_update_s / 3600, 2)
    out["paper_50k_updates_hours_float32"] = round(50000 * max(out[f"update_ms_{resolution}_float32"] / 1e3, step_med) / 3600, 2)
    return out
