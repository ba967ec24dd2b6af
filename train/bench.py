"""Pretrain benchmark: loader samples/s against what a training step consumes at batch 128, and
ms per training step (forward + backward + Adam) of every model at 128x128 and 256x256."""

from __future__ import annotations

import os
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
            ms = out["step_ms"].get(f"{name}_{res}")
            consume = batch / ((ms if ms is not None else _step_ms(name, res, batch, reps)) / 1e3)
            load = _loader_samples_per_s(data, name, batch, 2.0)
            out["loader"][name] = {
                "loader_samples_per_s": round(load, 1),
                "train_consumes_samples_per_s": round(consume, 1),
                "ratio": round(load / consume, 2),
            }
    return out


def _update_ms(resolution: int, batch: int, reps: int, amp: bool, channels_last: bool, compile: bool) -> float:
    """Median ms of one full DQN update of the default finetune (target + double-DQN passes, Huber,
    clamp, the expert-margin loss, RMSprop)."""
    import torch

    from train import dqn
    from train.configs import FinetuneConfig, ModelConfig
    from train.models import build_model
    from train.qnet import QNetwork

    cfg = FinetuneConfig(out="/nonexistent", model="lvs", resolution=resolution, batch_size=batch, learning_starts=batch)
    kw = dict(dueling=True, amp=amp, channels_last=channels_last, compile_batch=batch if compile else None)
    q = QNetwork(build_model(ModelConfig(resolution=resolution)), **kw)
    q_target = QNetwork(build_model(ModelConfig(resolution=resolution)), **kw)
    dqn.hard_update(q_target, q)
    q_target.eval()
    opt = torch.optim.RMSprop(q.trainable(), lr=cfg.lr)
    rng = np.random.default_rng(0)

    def arrays():
        c = rng.normal(0, 8, (batch, resolution, resolution, 3)).astype(np.float16)
        c[..., 2] = 1
        out = {"correspondence": c}
        if cfg.oracle_margin > 0:  # the default update includes the expert-margin loss
            out["oracle_action"] = rng.integers(0, 7, batch).astype(np.int16)
        return out

    b = (arrays(), rng.integers(0, 7, batch), rng.random(batch, dtype=np.float32) * 0.1, rng.random(batch) < 0.1, arrays())
    warm = 3 if compile else 1
    times = []
    for i in range(reps + warm):
        t0 = time.perf_counter()
        dqn.td_update(q, q_target, opt, b, cfg)
        if i >= warm:
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _collector_steps_per_s(cfg, resolution: int, n_workers: int, seconds: float, act) -> float:
    """The finetune's own collector (``train.envpool.Collector``) without updates: env workers step
    round-robin, this process acts (epsilon 0.3) and stores every observation in the replay buffer.
    The clock starts once every worker has delivered its first observation."""
    from train.envpool import Collector, env_kwargs, make_envs, stored_arrays
    from train.replay import ReplayBuffer

    envs = make_envs(n_workers, env_kwargs(cfg, resolution), cfg.model_config, 0, 0, cfg.oracle_margin > 0)
    buf = ReplayBuffer(4096, stored_arrays(cfg), streams=n_workers)
    col = Collector(envs, buf, act, lambda t: 0.3, 0, {"env_steps": 0, "episodes": 0})
    try:
        while any(o is None for o in col.obs) or col.i != 0:
            col.next()
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            steps += col.next().stepped
        return steps / (time.perf_counter() - t0)
    finally:
        col.close()


def bench_finetune(resolution: int = 128, seconds: float = 4.0, reps: int = 8, compile: bool = True) -> dict:
    """Finetune figures: the collector's env steps/s - the training path without updates - with 1
    and 2 workers, beside the bare render fps of one process (measured before and after); ms per
    DQN update at batch 128 for each CPU variant tried (float32, channels-last, + bfloat16
    autocast, + torch.compile); the extrapolated hours of the paper's 50k updates."""
    import torch

    from lvs.scenes import default_scene_ids, load_scene
    from lvs.sim import World
    from train import dqn
    from train.configs import FinetuneConfig, ModelConfig
    from train.models import build_model
    from train.qnet import QNetwork

    world = World(load_scene(default_scene_ids("train")[0]), resolution)
    rng = np.random.default_rng(0)
    poses = [world.scene.sample_free_pose(rng, 0.3) for _ in range(64)]

    def bare_render_fps(sec: float) -> float:
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < sec:
            world.render(poses[k % len(poses)])
            k += 1
        return k / (time.perf_counter() - t0)

    from lvs.proc import bf16_native

    q = QNetwork(build_model(ModelConfig(resolution=resolution)), dueling=True, amp=True, channels_last=True).eval()

    def act(arrays: dict) -> int:
        with torch.inference_mode():
            return int(dqn.q_values(q, {k: v[None] for k, v in arrays.items()})[0].argmax())

    # one scene, as the render figure: a worker loads each scene it meets once (~1 s), which a long
    # run amortises but a few seconds of benchmark would not
    cfg = FinetuneConfig(out="/nonexistent", model="lvs", resolution=resolution, max_steps=50,
                         scenes=[default_scene_ids("train")[0]])
    r0 = bare_render_fps(seconds / 2)
    c1 = _collector_steps_per_s(cfg, resolution, 1, seconds, act)
    c2 = _collector_steps_per_s(cfg, resolution, 2, seconds, act)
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
        "bf16_native": bf16_native(),
    }
    step_med = 1.0 / c2
    variants = [("float32", False, False, False), ("channels_last", False, True, False), ("channels_last_bf16", True, True, False)]
    if compile:  # what lvs finetune runs by default: bfloat16 only where this CPU has it in hardware
        variants.append(("channels_last_bf16_compile", True, True, True) if bf16_native() else ("channels_last_compile", False, True, True))
    for name, amp, cl, comp in variants:
        out[f"update_ms_{resolution}_{name}"] = round(_update_ms(resolution, 128, reps, amp, cl, comp), 1)
    default = variants[-1][0] if compile else "channels_last_bf16" if bf16_native() else "channels_last"
    best = out[f"update_ms_{resolution}_{default}"]
    out["default_variant"] = default
    # the env steps in a worker while the learner updates, so an update costs the larger of the two
    per_update_s = max(best / 1e3, step_med)
    out["paper_50k_updates_hours"] = round(50000 * per_update_s / 3600, 2)
    out["paper_50k_updates_hours_float32"] = round(50000 * max(out[f"update_ms_{resolution}_float32"] / 1e3, step_med) / 3600, 2)
    return out


def bench_corr(resolution: int = 128, seconds: float = 4.0, reps: int = 5) -> dict:
    """The correspondence estimator (``lvs.corrnet``, default size; timing does not depend on the
    weights, so a freshly initialised one is saved and loaded): training ms per step at its batch;
    inference ms per pair at batch 1 (both images through the backbone, and servoing, where the goal
    image's features are kept for the episode) and at batch 128; the lvs policy's and the pose
    regressor's (``train.pose``) ms at batch 1; estimator + policy, and estimator + pose regressor
    (the whole ``PoseController.act``), and that with the clearance check's safety layer (``@safe``), also for an ensemble of 3 regressors and that with test-time mirror augmentation (``@mirror``), per servo step, and the same with the servo's networks compiled (``lvs eval --compile``; the chosen servo's also on an estimator grown to 3 and 4 layers; ``compile_s`` the estimator's compile time), the guarded ones also with all of a step's work on one thread (``…_one_core``: the flipped side and the clearance check after the plain side instead of beside it on a second core); and the finetune collector's env steps/s (2 workers) with
    the estimator in the env workers beside the GT map, measured in this one run. The batch-1
    figures run on one torch thread, as ``lvs eval`` does (``lvs.proc.use_servo_threads``); the
    servo step is also timed on the process's default threads, for comparison."""
    import tempfile
    from pathlib import Path

    import torch

    from lvs.corrnet import CorrConfig, build
    from lvs.estimator import Estimator
    from lvs.proc import COMPILE_ENV, MIRROR_THREAD_ENV, mirror_thread, use_servo_threads
    from lvs.scenes import default_scene_ids
    from train.configs import FinetuneConfig, ModelConfig
    from train.corrtrain import CorrTrainConfig, loss_terms
    from train.models import build_model, save_model

    def median_ms(fn, n=reps):
        fn()
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times) * 1e3)

    bs = CorrTrainConfig.batch_size
    torch.manual_seed(0)
    net = build(CorrConfig(resolution=resolution))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    a, b = torch.rand(bs, 3, resolution, resolution) - 0.5, torch.rand(bs, 3, resolution, resolution) - 0.5
    gt = torch.cat([torch.randn(bs, 2, resolution, resolution) * 10, (torch.rand(bs, 1, resolution, resolution) > 0.7).float()], 1)

    def train_step():
        loss = loss_terms(net(a, b), gt, 5.0)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    out: dict = {"batch": bs}
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (129, resolution, resolution, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        save_model(net, Path(tmp), {"kind": "lvs-corr"})
        est = Estimator(Path(tmp), resolution)
        k = iter(range(10**9))
        policy = build_model(ModelConfig(resolution=resolution)).eval()
        x = torch.zeros(1, 3, resolution, resolution)

        def servo_step():
            m = est.estimate(imgs[next(k) % 128], imgs[128])
            with torch.inference_mode():
                policy(torch.from_numpy(m).permute(2, 0, 1)[None] / resolution)

        out[f"servo_step_ms_{torch.get_num_threads()}_threads"] = round(median_ms(servo_step, 50), 2)  # for comparison, in this run
        threads = use_servo_threads()  # batch 1 as the servo loop runs it (lvs eval sets the same)
        out["servo_torch_threads"] = torch.get_num_threads()
        out["infer_ms_per_pair_batch1"] = round(median_ms(lambda: est.estimate(imgs[next(k) % 128], imgs[(next(k) + 1) % 128]), 50), 2)
        out["infer_ms_per_pair_batch1_goal_cached"] = round(median_ms(lambda: est.estimate(imgs[next(k) % 128], imgs[128]), 50), 2)
        with torch.inference_mode():
            out["policy_ms_batch1"] = round(median_ms(lambda: policy(x), 50), 2)
        out["servo_step_ms_estimator_plus_policy"] = round(median_ms(servo_step, 50), 2)
        out["servo_hz"] = round(1000.0 / out["servo_step_ms_estimator_plus_policy"], 1)
        from train.pose import PoseConfig, build as build_pose, pooled
        from train.poseservo import PoseController

        pose = PoseController(build_pose(PoseConfig(resolution=resolution)).eval(), estimator=est)  # the whole controller step
        with torch.inference_mode():
            out["pose_regressor_ms_batch1"] = round(median_ms(lambda: pose.net(pooled(np.zeros((1, resolution, resolution, 3), np.float32))), 50), 2)
        out["servo_step_ms_estimator_plus_pose"] = round(
            median_ms(lambda: pose.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        from train.clearance import ClearanceModel, build as build_clearance
        from train.safe import SafeController

        safe = SafeController(pose, build_clearance(ClearanceModel(resolution=resolution)).eval(), clear=2.0)  # @safe: never clear, always read
        out["servo_step_ms_estimator_plus_pose_safe"] = round(
            median_ms(lambda: safe.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        from train.pose import ensemble

        ens = PoseController(ensemble([build_pose(PoseConfig(resolution=resolution)).eval() for _ in range(3)]), estimator=est)
        ens_safe = SafeController(ens, safe.net, clear=2.0)  # 3 regressors as one (RUN+RUN+RUN), guarded
        out["servo_step_ms_estimator_plus_pose_ensemble3_safe"] = round(
            median_ms(lambda: ens_safe.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        pose.mirror = True  # one regressor, each reading averaged with the flipped pair's (RUN@mirror), guarded
        out["servo_step_ms_estimator_plus_pose_mirror_safe"] = round(
            median_ms(lambda: safe.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        pose.mirror = False
        ens.mirror = True  # ...and the ensemble's (RUN+RUN+RUN@mirror)
        out["servo_step_ms_estimator_plus_pose_ensemble3_mirror_safe"] = round(
            median_ms(lambda: ens_safe.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        native = PoseController(build_pose(PoseConfig(resolution=resolution, inputs="native")).eval(), estimator=est)  # --pose-inputs native
        out["servo_step_ms_estimator_plus_pose_native"] = round(
            median_ms(lambda: native.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        before = os.environ.get(COMPILE_ENV)
        os.environ[COMPILE_ENV] = "1"  # lvs eval --compile: the estimator, the regressors and the clearance net compiled
        try:
            t0 = time.perf_counter()
            fast = Estimator(Path(tmp), resolution)
            out["compile_s"] = round(time.perf_counter() - t0, 1)  # the estimator's
            fpose = PoseController(pose.net, estimator=fast)
            fmirror = PoseController(pose.net, estimator=fast)
            fmirror.mirror = True  # each side read at batch 1, the flipped one on the second core
            fens = PoseController(ens.net, estimator=fast)
            fens_mirror = PoseController(ens.net, estimator=fast)
            fens_mirror.mirror = True  # the chosen servo's networks: RUN+RUN+RUN@mirror@safe
            steps = {"pose": fpose, "pose_safe": SafeController(fpose, safe.net, clear=2.0),
                     "pose_ensemble3_safe": SafeController(fens, safe.net, clear=2.0),
                     "pose_mirror_safe": SafeController(fmirror, safe.net, clear=2.0),
                     "pose_ensemble3_mirror_safe": SafeController(fens_mirror, safe.net, clear=2.0),
                     "pose_ensemble3_mirror_safe_recall30": SafeController(fens_mirror, safe.net, clear=2.0, recall=30)}  # + @recall30's grid
            for layers in (3, 4):  # the chosen servo's networks on an estimator grown to 3 / 4 layers (`--grow`; the size sets the time, not the weights)
                save_model(build(CorrConfig(resolution=resolution, layers=layers)), Path(tmp) / f"l{layers}", {"kind": "lvs-corr"})
                grown = PoseController(ens.net, estimator=Estimator(Path(tmp) / f"l{layers}", resolution))
                grown.mirror = True
                steps[f"pose_ensemble3_mirror_safe_estimator{layers}layers"] = SafeController(grown, safe.net, clear=2.0)
        finally:
            os.environ.pop(COMPILE_ENV) if before is None else os.environ.update({COMPILE_ENV: before})
        out["infer_ms_per_pair_batch1_goal_cached_compiled"] = round(median_ms(lambda: fast.estimate(imgs[next(k) % 128], imgs[128]), 50), 2)
        for key, ctrl in steps.items():  # the same steps as above, compiled
            out[f"servo_step_ms_estimator_plus_{key}_compiled"] = round(
                median_ms(lambda: ctrl.act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        out["mirror_thread"] = mirror_thread() is not None  # the flipped side and the check on a second core (lvs.proc.mirror_thread)
        before = os.environ.get(MIRROR_THREAD_ENV)
        os.environ[MIRROR_THREAD_ENV] = "0"  # the guarded steps again with all their work on one thread
        try:
            for key in ("pose_safe", "pose_mirror_safe", "pose_ensemble3_mirror_safe"):
                out[f"servo_step_ms_estimator_plus_{key}_compiled_one_core"] = round(
                    median_ms(lambda: steps[key].act({"rgb": imgs[next(k) % 128], "goal_rgb": imgs[128]}, {}), 50), 2)
        finally:
            os.environ.pop(MIRROR_THREAD_ENV) if before is None else os.environ.update({MIRROR_THREAD_ENV: before})
        torch.set_num_threads(threads)
        out["infer_ms_per_pair_batch128"] = round(median_ms(lambda: est.estimate_batch(imgs[:128], imgs[1:129]), 2) / 128, 2)
        out[f"train_step_ms_{resolution}"] = round(median_ms(train_step), 1)  # after the inference figures
        for label, corr in (("gt_map", None), ("estimator", tmp)):
            cfg = FinetuneConfig(out="/nonexistent", model="lvs", resolution=resolution, max_steps=50,
                                 scenes=[default_scene_ids("train")[0]], corr=corr)
            out[f"collector_env_steps_per_s_2_workers_{label}"] = round(
                _collector_steps_per_s(cfg, resolution, 2, seconds, lambda arrays: int(rng.integers(7))), 1)
    out["collector_estimator_over_gt"] = round(out["collector_env_steps_per_s_2_workers_estimator"] / out["collector_env_steps_per_s_2_workers_gt_map"], 3)
    return out
