"""The Q-function of the finetune: a :class:`train.models.ServoNet` (perception encoder + action head)
with an optional dueling state-value stream and a fixed output map, as one ``nn.Module`` whose
``state_dict`` (one safetensors file) holds it all.

    Q(s, a) = q_scale * head(z)[a] + q_offset                    (no dueling stream)
    Q(s, a) = V(z) + q_scale * (head(z)[a] - mean_a head(z))      (dueling, Wang et al. 2016)

with ``z = net.features(views)`` - the same features the pretrained policy computed, coordinate
channels included. ``q_scale`` and ``q_offset`` are buffers set once by the head calibration
(``train.dqn.calibrate_head``); they never change the argmax, so the ServoNet alone is the greedy
policy. The encoder can run under bfloat16 autocast (minibatches only: a single frame is faster in
float32) with channels-last tensors, and ``torch.compile`` for the minibatch shape.
"""

from __future__ import annotations

import sys

import torch
from torch import nn


class QNetwork(nn.Module):
    def __init__(self, net, dueling: bool = True, amp: bool = False, channels_last: bool = False,
                 compile_batch: int | None = None):
        super().__init__()
        self.net = net
        self.cfg = net.cfg
        self.value = None
        if dueling:  # V(s) starts at 0 (the calibration sets its bias to the mean return)
            self.value = nn.Linear(net.head_in_features, 1)
            nn.init.zeros_(self.value.weight)
            nn.init.zeros_(self.value.bias)
        self.register_buffer("q_scale", torch.tensor(1.0))
        self.register_buffer("q_offset", torch.tensor(0.0))
        self.amp = amp
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.net.to(memory_format=self.memory_format)
        self.compile_batch = compile_batch
        self._compiled = torch.compile(net.features, dynamic=False) if compile_batch else None

    def features(self, *views: torch.Tensor) -> torch.Tensor:
        views = [v.contiguous(memory_format=self.memory_format) for v in views]
        n = views[0].shape[0]
        fn = self.net.features
        if self._compiled is not None and n == self.compile_batch:  # one fixed shape: no recompiles
            fn = self._compiled
        # bfloat16 pays off on minibatches; a single frame (acting) is faster in float32
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.amp and n > 1 and views[0].device.type == "cpu"):
            try:
                z = fn(*views)
            except Exception as e:
                if fn is self.net.features:
                    raise
                # no C++ toolchain, unsupported platform, ...
                print(f"lvs: warning: torch.compile failed ({type(e).__name__}); running eagerly", file=sys.stderr)
                self._compiled = None
                z = self.net.features(*views)
        return z.float()

    def head_outputs(self, *views: torch.Tensor) -> torch.Tensor:
        """The action head's own outputs (before the dueling stream and the output map)."""
        return self.net.head(self.features(*views))

    def forward(self, *views: torch.Tensor) -> torch.Tensor:
        z = self.features(*views)
        a = self.net.head(z)
        if self.value is not None:
            # V reads detached features, so the encoder learns only from the action ranking and
            # keeps the pretrained features
            return self.value(z.detach()) + self.q_scale * (a - a.mean(1, keepdim=True))
        return a * self.q_scale + self.q_offset

    def trainable(self) -> list:
        """The parameters the optimizer updates (a frozen encoder's are left out)."""
        return [p for p in self.parameters() if p.requires_grad]
