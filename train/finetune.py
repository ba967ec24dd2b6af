"""``lvs finetune``: online DQN on ``lvs/ServoNav-v0`` over the train scenes, from a pretrained
perception module (``--init RUN``) or from scratch (``--model lvs``). ``run`` reads top to bottom:

1. the Q-network and its target (``train.qnet``), RMSprop, resume from the last checkpoint;
2. env worker processes and the collector (``train.envpool``) filling the replay buffer
   (``train.replay``) with epsilon-greedy experience, one update per environment step;
3. once ``learning_starts`` transitions are in: the head calibration of a pretrained run, then TD
   updates (``train.dqn``) with hard target copies every ``target_update`` episodes (or Polyak);
4. every ``eval_every`` updates the greedy policy on the ``--val`` episodes (with that dataset's
   own step limit), ``best/``, ``learning_curve.png``; checkpoints every ``checkpoint_every``.

Run folder (CONTRACTS §4, ``train.rundir``): ``config.json``, ``model.safetensors`` (the last policy),
``qnet.safetensors`` (the whole Q-network: dueling stream and output map included), ``best/`` (the
best on --val, the starting policy included), ``evals/update-N/`` (each evaluated policy),
``metrics.jsonl``, ``tb/``, ``checkpoints/update-N/`` and ``learning_curve.png``. The replay buffer
is not checkpointed (5 GB at the default size): a resumed run refills it with ``learning_starts``
fresh transitions, then continues its update, episode and epsilon counters.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from lvs.errors import Diverged
from lvs.proc import share_cores
from train.configs import FINETUNE_KIND, FinetuneConfig  # noqa: F401  (FinetuneConfig re-exported)

RUN_KIND = FINETUNE_KIND


def run(cfg: FinetuneConfig) -> Path:
    import torch
    from tqdm import tqdm

    from lvs.dataset import load_episodes
    from train import dqn
    from train.curves import plot_learning_curve
    from train.envpool import Collector, env_kwargs, make_envs, stored_arrays
    from train.models import build_model, load_model, save_model
    from train.policy import PolicyController
    from train.qnet import QNetwork
    from train.replay import ReplayBuffer
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, write_json_atomic, write_tensors

    mcfg = cfg.model_config
    res, smooth = mcfg.resolution, mcfg.smooth
    init_net = load_model(cfg.init, what="--init") if cfg.init is not None else None
    val = load_episodes(cfg.val, cfg.eval_episodes, res, "--val") if cfg.val else None
    if val is not None and val.split != "val":
        print(f"lvs: warning: --val {cfg.val} is a {val.split} split: best/ is chosen on it; "
              "make a `lvs datagen --split val` dataset to choose on held-out val scenes", file=sys.stderr)
    resuming = prepare_run_dir(cfg.out, RUN_KIND, cfg.identity(), "finetune")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = cfg.out
    full_cfg = {"kind": RUN_KIND, "identity": cfg.identity(), "steps": cfg.steps, "init": str(cfg.init) if cfg.init else None,
                "val_split": val.split if val is not None else None, "argv": sys.argv}
    write_json_atomic(run_dir / "config.json", {**full_cfg, "model": mcfg.to_dict()})

    # ------------------------------------------------------------------ networks
    torch.manual_seed(cfg.seed)
    net, target_net = build_model(mcfg), build_model(mcfg)
    if init_net is not None:
        net.load_state_dict(init_net.state_dict())
    if cfg.freeze_encoder:
        for p in net.encoder.parameters():
            p.requires_grad_(False)
    from lvs.proc import bf16_native

    amp = bf16_native() if cfg.amp is None else cfg.amp
    qkw = dict(dueling=cfg.dueling, amp=amp, channels_last=cfg.channels_last,
               compile_batch=cfg.batch_size if cfg.compile else None)
    q, q_target = QNetwork(net, **qkw).to(cfg.device), QNetwork(target_net, **qkw).to(cfg.device)
    dqn.hard_update(q_target, q)
    q_target.eval().requires_grad_(False)
    opt = torch.optim.RMSprop(q.trainable(), lr=cfg.lr)

    state = {"updates": 0, "env_steps": 0, "episodes": 0, "best_success": -1.0,
             "calibrated": init_net is None or not cfg.calibrate_head}
    checkpoints = Checkpoints(run_dir, "update")
    ck = checkpoints.latest() if resuming else None
    if ck is not None:
        state = checkpoints.load(ck, opt, {"qnet": q, "target": q_target})
        if "q_scale" in state:
            full_cfg["q_scale"], full_cfg["q_offset"] = state["q_scale"], state["q_offset"]
    log = MetricsLog(run_dir, "updates", state["updates"] if ck is not None else None)

    def set_train_mode():
        q.train()
        if cfg.freeze_encoder:
            net.encoder.eval()

    # ------------------------------------------------------------------ periodic evaluation
    eval_env = None
    if val is not None:
        from lvs.env import ServoNavEnv

        eval_env = ServoNavEnv(scenes=val.scenes, resolution=res, max_steps=val.max_steps)

    def run_eval() -> dict:
        from lvs.metrics import summarize
        from lvs.rollout import run_episodes
        from lvs.sources import CorrespondenceSource

        q.eval()
        source = CorrespondenceSource.for_model(mcfg)
        source.smooth = smooth
        policy = PolicyController(q, source, seed=cfg.seed, device=cfg.device, name="dqn")
        s = summarize(run_episodes(eval_env, policy, val.episodes))
        set_train_mode()
        r = {k: s[k] for k in ("success_rate", "success_rate_short", "success_rate_long", "spl", "collision_rate", "steps")}
        if "task_success_rate" in s:  # crop goals in --val (--goal mixed): each goal's own success chooses
            r.update({k: s[k] for k in ("task_success_rate", "object_success_rate")})
        log({"updates": state["updates"], "env_steps": state["env_steps"], **{f"eval_{k}": v for k, v in r.items()}})
        return r

    def keep_evaluated(r: dict, u: int) -> None:
        """Every evaluated policy under ``evals/update-N/`` (for test curves by ``lvs eval``); the
        best on --val so far (the starting policy included) as ``best/``."""
        from lvs.metrics import chosen_success

        score = chosen_success(r)
        meta = {**full_cfg, "evaluated_updates": u, "val_success": score}
        save_model(net, run_dir / "evals" / f"update-{u:07d}", meta)
        if score > state["best_success"]:
            state["best_success"] = score
            save_model(net, run_dir / "best", {**full_cfg, "best_updates": u, "best_success": score})

    if val is not None and ck is None:
        r0 = run_eval()  # the starting policy (pretrained or random), before any update
        keep_evaluated(r0, 0)
        print(f"lvs: before finetune: {val.split} success {r0['success_rate']:.1%} (short {r0['success_rate_short']:.1%}, "
              f"long {r0['success_rate_long']:.1%})", file=sys.stderr)

    # ------------------------------------------------------------------ experience
    envs = make_envs(cfg.workers, env_kwargs(cfg, res), mcfg, smooth, cfg.seed, cfg.oracle_margin > 0)
    buf = ReplayBuffer(cfg.buffer_size, stored_arrays(cfg), streams=len(envs))

    def act(arrays: dict) -> int:  # greedy, with the online net's running statistics
        q.eval()
        with torch.inference_mode():
            a = int(dqn.q_values(q, {k: v[None] for k, v in arrays.items()}, cfg.device)[0].argmax())
        set_train_mode()
        return a

    set_train_mode()
    collector = Collector(envs, buf, act, lambda t: dqn.epsilon(cfg, t), cfg.seed, state)
    bar = tqdm(total=cfg.steps, initial=state["updates"], desc="finetune", unit="upd", file=sys.stderr,
               dynamic_ncols=True, mininterval=2.0)
    t_log, u_log, e_log, w_log = time.perf_counter(), state["updates"], state["env_steps"], 0.0
    t_upd = 0.0
    try:
        while state["updates"] < cfg.steps:
            got = collector.next()
            if got.episode is not None:
                log({"updates": state["updates"], "env_steps": state["env_steps"], **got.episode})
                if cfg.tau >= 1 and state["episodes"] % cfg.target_update == 0 and state["calibrated"]:
                    dqn.hard_update(q_target, q)
            ready = collector.collected >= cfg.learning_starts and buf.transitions() >= cfg.batch_size
            if not (got.stepped and ready):
                continue
            if not state["calibrated"]:
                c = dqn.calibrate_head(q, buf, cfg.gamma, np.random.default_rng([cfg.seed, 13]))
                state.update(calibrated=True, q_scale=c["q_scale"], q_offset=c["q_offset"])
                full_cfg["q_scale"], full_cfg["q_offset"] = c["q_scale"], c["q_offset"]
                dqn.hard_update(q_target, q)
                log({"updates": state["updates"], "env_steps": state["env_steps"], **c})
            if state["env_steps"] % cfg.train_freq:
                continue

            # ---------------------------------------------------------- one update
            tu = time.perf_counter()
            batch = buf.sample(np.random.default_rng([cfg.seed, 17, state["updates"]]), cfg.batch_size)
            loss, q_mean = dqn.td_update(q, q_target, opt, batch, cfg)
            if not math.isfinite(loss):
                raise Diverged(f"TD loss became {loss} at update {state['updates'] + 1}; the last checkpoint in {run_dir} is kept")
            if cfg.tau < 1:
                dqn.soft_update(q_target, q, cfg.tau)
            state["updates"] += 1
            u = state["updates"]
            bar.update(1)
            t_upd += time.perf_counter() - tu

            # ---------------------------------------------------------- logging, evaluation, checkpoints
            if u % 100 == 0:
                now, eps = time.perf_counter(), dqn.epsilon(cfg, state["env_steps"])
                de = max(state["env_steps"] - e_log, 1)
                log({"updates": u, "env_steps": state["env_steps"], "loss": loss, "q_mean": q_mean, "epsilon": eps,
                     "updates_per_s": (u - u_log) / (now - t_log), "env_steps_per_s": (state["env_steps"] - e_log) / (now - t_log),
                     "update_ms": 1e3 * t_upd / max(u - u_log, 1), "env_wait_ms": 1e3 * (collector.wait_s - w_log) / de,
                     "buffer_transitions": buf.transitions()})
                t_log, u_log, e_log, w_log, t_upd = now, u, state["env_steps"], collector.wait_s, 0.0
                bar.set_postfix(loss=f"{loss:.4f}", q=f"{q_mean:.3f}", eps=f"{eps:.2f}")
                share_cores()  # under lvs reproduce: follow the steps running beside this one
            if val is not None and (u % cfg.eval_every == 0 or u == cfg.steps):
                r = run_eval()
                bar.set_postfix(val=f"{r['success_rate']:.1%}")
                keep_evaluated(r, u)
                plot_learning_curve(run_dir)
            if u % cfg.checkpoint_every == 0 or u == cfg.steps:
                checkpoints.save(u, net, opt, dict(state), full_cfg,
                                 {"qnet": q.state_dict(), "target": q_target.state_dict()})
                write_tensors(q.state_dict(), run_dir / "qnet.safetensors")
    finally:
        bar.close()
        collector.close()
        if eval_env is not None:
            eval_env.close()
        log.close()
    if val is not None:
        plot_learning_curve(run_dir)
    return run_dir
