"""Environment streams for online training, and the one collector that drives them.

- :class:`EnvRunner`: a training env (``lvs/ServoNav-v0`` over the train scenes) and the
  observation -> stored-arrays step (``train.inputs.observation_inputs``), in this process;
- :class:`EnvWorker`: the same runner in a spawned process, so the env steps while the learner
  updates (both cores busy); :class:`InlineEnv`: the same interface in-process (``--workers 0``);
- :class:`Collector`: steps the streams round-robin with an epsilon-greedy policy and writes every
  observation into the replay buffer. The finetune's loop and the finetune benchmark both run it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import numpy as np

INFO_KEYS = ("success", "collision", "steps", "d_polar", "scene")


def stored_arrays(cfg) -> dict:
    """What the replay buffer holds per frame for a finetune config: the model's inputs
    (``train.inputs.online_shapes``) and, with ``--oracle-margin``, the expert's action."""
    from train.inputs import online_shapes

    shapes = online_shapes(cfg.model_config)
    if cfg.oracle_margin > 0:
        shapes["oracle_action"] = ((), np.int16)
    return shapes


def env_kwargs(cfg, resolution: int) -> dict:
    """``ServoNavEnv`` arguments of a finetune config's training env."""
    return dict(scenes=cfg.scenes or "train", resolution=resolution, max_steps=cfg.max_steps, reward=cfg.reward,
                distance=cfg.distance, success_bonus=cfg.success_bonus,
                collision_penalty=getattr(cfg, "collision_penalty", None) or 0.0, goal=getattr(cfg, "goal", None) or "view",
                crop_share=getattr(cfg, "crop_share", None))


class EnvRunner:
    """The training env and the observation -> stored-arrays step, in this process."""

    def __init__(self, env_kwargs: dict, model_cfg, smooth: int, seed: int, oracle_labels: bool = False):
        from lvs.controllers import Oracle
        from lvs.env import ServoNavEnv
        from lvs.sources import CorrespondenceSource

        self.env = ServoNavEnv(**env_kwargs)
        self.cfg, self.seed = model_cfg, seed
        self.source = CorrespondenceSource.for_model(model_cfg)
        self.source.smooth = smooth
        if self.source.estimate == "corr":  # the estimator runs here, in the env worker, at batch 1
            from lvs.proc import use_servo_threads

            use_servo_threads()
        # the expert's action at every stored frame (the finetune's --oracle-margin loss)
        self.oracle = Oracle() if oracle_labels else None
        from train.inputs import HeldMap

        self.held = HeldMap()  # --memory models: the episode's last map that saw the target

    def _arrays(self, obs: dict) -> dict:
        from train.inputs import observation_inputs

        cmap = self.source.apply(obs, None) if "correspondence" in self.cfg.inputs else None
        out = observation_inputs(obs, self.cfg, cmap, held=self.held)
        if self.oracle is not None:
            out["oracle_action"] = np.int16(self.oracle.act(obs, {"pose": self.env.pose, "goal": self.env.goal}))
        return out

    def reset(self, episode_index: int):
        self.source.reset()
        self.held.reset()
        rng = np.random.default_rng([self.seed, 7, episode_index])
        obs, info = self.env.reset(options={"episode": self.env.sample_episode(rng)})
        if self.oracle is not None:
            self.oracle.reset(self.env.episode)
        return self._arrays(obs), {k: info[k] for k in INFO_KEYS}

    def step(self, action: int):
        obs, r, term, trunc, info = self.env.step(action)
        return self._arrays(obs), r, term, trunc, {k: info[k] for k in INFO_KEYS}

    def close(self):
        self.env.close()


def _worker_main(conn, args) -> None:
    from lvs.proc import die_with_parent

    die_with_parent()
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # a worker process of its own: one thread
    import cv2

    cv2.setNumThreads(1)
    runner = EnvRunner(*args)
    while True:
        cmd, arg = conn.recv()
        if cmd == "close":
            runner.close()
            conn.close()
            return
        try:
            conn.send(("ok", getattr(runner, cmd)(arg)))
        except Exception as e:  # pragma: no cover - reported in the learner
            conn.send(("error", f"{type(e).__name__}: {e}"))


class EnvWorker:
    """:class:`EnvRunner` in a spawned process: ``send`` a command, do other work, ``recv`` the result."""

    def __init__(self, *args):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, args), daemon=True)
        self.proc.start()
        child.close()

    def send(self, cmd: str, arg=None) -> None:
        self.conn.send((cmd, arg))

    def recv(self):
        status, out = self.conn.recv()
        if status != "ok":
            raise RuntimeError(f"env worker failed: {out}")
        return out

    def close(self) -> None:
        try:
            self.conn.send(("close", None))
            self.proc.join(timeout=10)
        except (OSError, BrokenPipeError):
            pass
        if self.proc.is_alive():
            self.proc.kill()


class InlineEnv:
    """The same interface as :class:`EnvWorker`, run in this process (``--workers 0``)."""

    def __init__(self, *args):
        self.runner = EnvRunner(*args)
        self._out = None

    def send(self, cmd: str, arg=None) -> None:
        self._out = getattr(self.runner, cmd)(arg)

    def recv(self):
        return self._out

    def close(self) -> None:
        self.runner.close()


def make_envs(n_workers: int, *runner_args) -> list:
    """``n_workers`` env worker processes, or one in-process env for 0."""
    return [EnvWorker(*runner_args) for _ in range(n_workers)] if n_workers else [InlineEnv(*runner_args)]


@dataclass
class Collected:
    """What one :meth:`Collector.next` call observed."""

    stepped: bool  # a transition was stored (False: an episode's first observation)
    episode: dict | None = None  # the finished episode's return, length, success, collision


class Collector:
    """Round-robin over the env streams: each call receives one stream's result (a reset or a step
    it ran while the learner worked), stores it in the replay buffer (stream ``i`` -> segment ``i``),
    then sends the stream its next command - a reset after an episode's end, otherwise the
    epsilon-greedy action (``act`` on the stored arrays, or uniform with probability
    ``epsilon(env_steps)``, drawn from ``rng([seed, 11, env_steps, i])``).

    The counters ``env_steps``, ``episodes`` and ``episodes_started`` live in ``state`` (the
    checkpointed dict), so a resumed run continues its episode indices and its schedule;
    ``collected`` counts the transitions this process stored, ``wait_s`` the time spent waiting."""

    def __init__(self, envs: list, buffer, act, epsilon, seed: int, state: dict):
        self.envs, self.buf, self.act, self.epsilon, self.seed = envs, buffer, act, epsilon, seed
        self.state = state
        state.setdefault("episodes_started", state.get("episodes", 0))
        n = len(envs)
        self.pending: list[int | None] = [None] * n  # the action each env is stepping, None while it resets
        self.obs: list[dict | None] = [None] * n
        self.ep_return, self.ep_len = [0.0] * n, [0] * n
        self.i = 0
        self.collected = 0
        self.wait_s = 0.0
        for k in range(n):
            self._reset(k)

    def _reset(self, k: int) -> None:
        self.envs[k].send("reset", self.state["episodes_started"])
        self.state["episodes_started"] += 1
        self.pending[k] = None

    def next(self) -> Collected:
        i, st = self.i, self.state
        t0 = time.perf_counter()
        out = self.envs[i].recv()
        self.wait_s += time.perf_counter() - t0
        got = Collected(stepped=self.pending[i] is not None)
        if not got.stepped:
            self.obs[i] = out[0]
            self.buf.start(self.obs[i], i)
        else:
            nobs, reward, term, trunc, ninfo = out
            st["env_steps"] += 1
            self.collected += 1
            self.ep_return[i] += reward
            self.ep_len[i] += 1
            self.buf.add(self.pending[i], reward, bool(term), nobs, i)
            self.obs[i] = nobs
            if term or trunc:
                st["episodes"] += 1
                got.episode = {"episode_return": self.ep_return[i], "episode_length": self.ep_len[i],
                               "episode_success": float(ninfo["success"]), "episode_collision": float(ninfo["collision"])}
                self.ep_return[i], self.ep_len[i] = 0.0, 0
                self.obs[i] = None
        if self.obs[i] is None:
            self._reset(i)
        else:
            rng = np.random.default_rng([self.seed, 11, st["env_steps"], i])
            a = int(rng.integers(7)) if rng.random() < self.epsilon(st["env_steps"]) else self.act(self.obs[i])
            self.envs[i].send("step", a)  # the env steps in its worker while the learner updates
            self.pending[i] = a
        self.i = (i + 1) % len(self.envs)
        return got

    def close(self) -> None:
        for w in self.envs:
            w.close()
