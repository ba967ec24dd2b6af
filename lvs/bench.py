"""Benchmarks of the world (``lvs benchmark``): bare render fps, correspondence + overlap cost, env
step fps. Each figure is measured in the same process, one after the other, so ratios are fair."""

from __future__ import annotations

import time

import numpy as np

from lvs.correspondence import correspondence_map, overlap
from lvs.episodes import sample_start
from lvs.geometry import step_pose
from lvs.scenes import load_scene
from lvs.sim import World


def _poses(scene, n, rng):
    out = []
    while len(out) < n:
        p, _ = sample_start(scene, rng)
        if p is not None:
            out.append(p)
    return out


def bench_world(resolutions=(64, 128, 256), seconds: float = 2.0, scene_id: str = "textured_0000", seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    scene = load_scene(scene_id)
    poses = _poses(scene, 32, rng)
    out: dict = {"scene": scene_id}
    for n in resolutions:
        world = World(scene, n)
        K = world.intrinsics
        frames = [world.render(p) for p in poses[:8]]
        # bare render
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            world.render(poses[k % len(poses)])
            k += 1
        render_s = (time.perf_counter() - t0) / k
        # correspondence + overlap against a goal a few steps ahead
        goals = [step_pose(step_pose(p, 4), 3) for p in poses[:8]]
        gdepth = [world.render(g)[1] for g in goals]
        m, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 2:
            i = m % 8
            overlap(correspondence_map(frames[i][1], poses[i], gdepth[i], goals[i], K))
            m += 1
        corr_s = (time.perf_counter() - t0) / m
        world.close()
        out[f"render_fps_{n}"] = round(1.0 / render_s, 1)
        out[f"correspondence_ms_{n}"] = round(corr_s * 1e3, 3)
        out[f"correspondence_over_render_{n}"] = round(corr_s / render_s, 4)
    return out


def bench_env(resolution: int = 128, seconds: float = 3.0, seed: int = 0) -> dict:
    """Env step fps with a random forward-ish policy (resets excluded), beside the bare render fps
    (``World.render``: RGB + metric depth) of the very same poses, interleaved step by step so
    machine noise hits both alike."""
    from lvs.env import ServoNavEnv

    env = ServoNavEnv(resolution=resolution)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    step_s, render_s = [], []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        _, _, term, trunc, info = env.step(int(rng.integers(2, 5)))
        t1 = time.perf_counter()
        env.world.render(info["pose"])
        render_s.append(time.perf_counter() - t1)
        step_s.append(t1 - t0)
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    env.close()
    # medians: robust to the spikes other processes cause on a shared 2-core machine
    step_med, render_med = float(np.median(step_s)), float(np.median(render_s))
    return {
        f"env_step_fps_{resolution}": round(1.0 / step_med, 1),
        f"env_render_fps_{resolution}": round(1.0 / render_med, 1),
        f"env_step_over_render_{resolution}": round(render_med / step_med, 3),
    }
