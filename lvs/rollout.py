"""The one rollout loop: every controller (oracle, IBVS, learned policies) is driven through it by
datagen, finetune evaluation and ``lvs eval``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from lvs.controllers import STOP, Controller, Motion
from lvs.episodes import Episode
from lvs.geometry import heading_error, position_error


@dataclass
class EpisodeRecord:
    episode: Episode
    poses: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    success: bool = False
    collision: bool = False
    steps: int = 0
    final_position_error_m: float = 0.0
    final_heading_error_rad: float = 0.0
    stopped: bool = False  # the controller stopped (e.g. IBVS converged or lost its features)
    object_success: bool | None = None  # object goals: the final view reaches the object (lvs.objects)

    @property
    def path_length(self) -> float:
        return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(self.poses, self.poses[1:]))


#: ``on_step(obs, info, action, reward, terminated, truncated, next_info, controller)`` is called once
#: per step, after the env stepped; ``obs``/``info`` are what the controller acted on.
StepHook = Callable[..., None]


def run_episode(env, controller: Controller, episode: Episode, on_step: StepHook | None = None) -> EpisodeRecord:
    """Drive ``controller`` on ``episode`` in ``env`` until success, collision, the step limit or the
    controller's ``STOP``."""
    obs, info = env.reset(options={"episode": episode})
    controller.reset(env.episode)
    rec = EpisodeRecord(env.episode, poses=[info["pose"]])
    while True:
        action = controller.act(obs, info)
        if isinstance(action, Motion):  # a continuous step (IBVS's continuous execution)
            nobs, reward, terminated, truncated, ninfo = env.step_motion(action.forward, action.heading_offset)
        else:
            action = int(action)
            if action == STOP:
                rec.stopped = True
                break
            nobs, reward, terminated, truncated, ninfo = env.step(action)
        if on_step is not None:
            on_step(obs, info, action, reward, terminated, truncated, ninfo, controller)
        rec.actions.append(action)
        rec.rewards.append(reward)
        rec.poses.append(ninfo["pose"])
        obs, info = nobs, ninfo
        if terminated or truncated:
            break
    rec.success = bool(info["success"])
    rec.collision = bool(info["collision"])
    rec.steps = info["steps"]
    rec.final_position_error_m = position_error(info["pose"], info["goal"])
    rec.final_heading_error_rad = heading_error(info["pose"], info["goal"])
    if info.get("goal_object") is not None:  # the env reports it when the episode ends; a controller's STOP ends it here
        rec.object_success = bool(info["object_success"] if "object_success" in info else env.object_outcome()["object_success"])
    return rec


def run_episodes(env, controller: Controller, episodes: list[Episode]) -> list[EpisodeRecord]:
    """:func:`run_episode` of ``controller`` on each of ``episodes``, in order."""
    return [run_episode(env, controller, ep) for ep in episodes]
