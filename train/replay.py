"""The replay buffer: a preallocated ring of frames that stores each frame once (the next
observation of a transition is the following slot), one segment per environment stream, with
timeouts kept non-terminal (SB3's ``handle_timeout_termination``)."""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """A preallocated ring of frames, split into one segment per environment stream (each env
    worker writes its episodes, in order, into its own segment). Slot ``i`` holds an observation;
    when ``valid[i]`` it also holds the action taken there, the reward and the terminal flag, and the
    next observation is the segment's following slot. An episode's last frame (after success,
    collision or timeout) has ``valid`` False, so each frame is stored once. Timeouts are not
    terminal: their last frame is bootstrapped from."""

    def __init__(self, capacity: int, arrays: dict[str, tuple[tuple, np.dtype]], streams: int = 1):
        self.streams = int(streams)
        self.seg = int(capacity) // self.streams
        self.capacity = self.seg * self.streams
        self.obs = {k: np.zeros((self.capacity, *shape), dtype) for k, (shape, dtype) in arrays.items()}
        self.action = np.zeros(self.capacity, np.int64)
        self.reward = np.zeros(self.capacity, np.float32)
        self.terminal = np.zeros(self.capacity, bool)
        self.valid = np.zeros(self.capacity, bool)
        self.pos = [0] * self.streams
        self.size = [0] * self.streams
        self._open = [False] * self.streams

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.obs.values())

    def _slot(self, stream: int, local: int) -> int:
        return stream * self.seg + local % self.seg

    def _write(self, obs: dict, stream: int) -> None:
        i = self._slot(stream, self.pos[stream])
        for k, a in self.obs.items():
            a[i] = obs[k]
        self.valid[i] = False
        self.pos[stream] = (self.pos[stream] + 1) % self.seg
        self.size[stream] = min(self.size[stream] + 1, self.seg)

    def start(self, obs: dict, stream: int = 0) -> None:
        """The first observation of an episode."""
        self._write(obs, stream)
        self._open[stream] = True

    def add(self, action: int, reward: float, terminal: bool, next_obs: dict, stream: int = 0) -> None:
        """The transition from the stream's last written observation."""
        if not self._open[stream]:
            raise RuntimeError("ReplayBuffer.add before start()")
        prev = self._slot(stream, self.pos[stream] - 1)
        self.action[prev], self.reward[prev], self.terminal[prev] = action, reward, terminal
        self.valid[prev] = True
        self._write(next_obs, stream)

    def next_index(self, idx: np.ndarray) -> np.ndarray:
        s = idx // self.seg
        return s * self.seg + (idx - s * self.seg + 1) % self.seg

    def transitions(self) -> int:
        return int(self.valid.sum())

    def sample(self, rng: np.random.Generator, n: int):
        idx = rng.choice(np.flatnonzero(self.valid), size=n, replace=True)
        nxt = self.next_index(idx)
        cur = {k: a[idx] for k, a in self.obs.items()}
        nob = {k: a[nxt] for k, a in self.obs.items()}
        return cur, self.action[idx], self.reward[idx], self.terminal[idx], nob

    def episode_returns(self, gamma: float) -> np.ndarray:
        """Discounted return-to-go of every valid slot, over the episodes held (NaN elsewhere).
        Timeouts are cut (no bootstrap): a mild underestimate, used only to calibrate the head."""
        g = np.full(self.capacity, np.nan, np.float32)
        for s in range(self.streams):
            acc = 0.0
            for j in range(self.size[s]):  # newest first
                i = self._slot(s, self.pos[s] - 1 - j)
                if not self.valid[i]:
                    acc = 0.0
                    continue
                acc = self.reward[i] + gamma * (0.0 if self.terminal[i] else acc)
                g[i] = acc
        return g
