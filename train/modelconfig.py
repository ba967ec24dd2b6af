"""The model's settings (``ModelConfig``): what a network reads and how it is shaped, one line of
documentation per field (the CLI's ``--help``, through ``train.configs.doc``), every check in
``__post_init__``. ``train.configs`` re-exports it beside the pretrain and finetune settings.

No torch import: the CLI builds and checks a config before any heavy module loads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from lvs.errors import UserError
from lvs.geometry import NUM_ACTIONS  # noqa: F401  (re-exported: the 7 actions are defined once, with their headings)

MODEL_NAMES = ("lvs", "inverse-dynamics", "siamese", "locomotion")
#: models with a single-frame form, usable as a Q-function online
ONLINE_MODELS = ("lvs", "siamese", "inverse-dynamics")


@dataclass
class ModelConfig:
    name: str = "lvs"
    """Model: lvs (the paper's perception module on the correspondence map), inverse-dynamics, siamese, locomotion; or corr (the correspondence estimator), pose (a pose regressor on an estimator's maps, for --corr), clearance (the free distance ahead of each action from the current RGB image: a safety layer for any servo, @safe:RUN)."""
    resolution: int = 128
    """Input image size in pixels (64, 128 or 256); set from the training dataset."""
    use_valid_mask: bool = True
    """lvs: feed the correspondence valid mask as a third input channel."""
    smooth: int = 0
    """lvs: averaging-filter size applied to the correspondence map (0 = off)."""
    coords: bool = False
    """lvs: append two pixel-coordinate channels to the map (CoordConv; beyond the paper)."""
    memory: bool | None = None  # None (off) rather than False: runs written before it existed keep their identity
    """lvs: also read the last earlier map of the episode that saw the target (zeros before one did), stacked as more channels: where the target was when it leaves the view, and how the view moved (beyond the paper)."""
    head_hidden: int = 0
    """Hidden ReLU layer of this width in the action module (0 = the paper's single linear layer)."""
    head_dropout: float = 0.0
    """Dropout on that hidden layer (needs --head-hidden)."""
    corr: str | None = None
    """lvs: a correspondence estimator run (`lvs pretrain --model corr`) whose maps the policy reads in training and at test time, RGB only; default: the GT map. pose: the estimator whose maps the regressor reads (required)."""
    num_actions: int = NUM_ACTIONS
    """Outputs of the action module."""

    def __post_init__(self):
        if self.name not in MODEL_NAMES:
            raise UserError(f"unknown --model {self.name!r}; use one of {', '.join(MODEL_NAMES)}")
        if self.resolution not in (64, 128, 256):
            raise UserError(f"unsupported resolution {self.resolution}; use 64, 128 or 256")
        if self.head_hidden < 0:
            raise UserError(f"--head-hidden must be 0 (off) or positive, got {self.head_hidden}")
        if not 0.0 <= self.head_dropout < 1.0:
            raise UserError(f"--head-dropout must be in [0, 1), got {self.head_dropout}")
        if self.head_dropout and not self.head_hidden:
            raise UserError("--head-dropout needs a hidden layer: add --head-hidden N")
        if self.coords and self.name != "lvs":
            raise UserError("--coords applies to --model lvs only")
        if self.memory and self.name != "lvs":
            raise UserError("--memory applies to --model lvs only")
        if self.smooth < 0:
            raise UserError(f"--smooth must be 0 (off) or a filter size, got {self.smooth}")
        if self.corr and self.name != "lvs":
            raise UserError(f"--corr applies to --model lvs (the policy on the correspondence map); {self.name} reads RGB images")

    @property
    def in_channels(self) -> int:
        """Channels of one encoder input."""
        if self.name == "lvs":
            return self.map_channels * (2 if self.memory else 1) + (2 if self.coords else 0)
        return 9 if self.name == "locomotion" else 3

    @property
    def map_channels(self) -> int:
        """lvs: channels of one correspondence map as the model reads it (du, dv and the valid mask)."""
        return 3 if self.use_valid_mask else 2

    @property
    def inputs(self) -> tuple[str, ...]:
        """What the model reads, in order (see ``train.inputs``)."""
        return {
            "lvs": ("correspondence", "held_correspondence") if self.memory else ("correspondence",),
            "inverse-dynamics": ("rgb", "next_rgb"),
            "siamese": ("rgb", "goal_rgb"),
            "locomotion": ("prev_rgb", "rgb", "goal_rgb"),
        }[self.name]

    def to_dict(self) -> dict:
        return {"kind": "lvs-model", **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})
