"""The settings of every training job, as plain dataclasses: one line of documentation per field
(which is also the field's ``--help`` in the CLI), every check in ``__post_init__`` (a bad value is a
``UserError`` naming the option), and the CLI's defaults read from here, so each is written once.

No torch import: the CLI builds and checks a config before any heavy module loads.
"""

from __future__ import annotations

import ast
import inspect
from dataclasses import asdict, dataclass, field
from functools import cache
from pathlib import Path

from lvs.errors import UserError
from train.checks import check_corr, check_device, extra_datasets, not_test, positive
from train.modelconfig import MODEL_NAMES, NUM_ACTIONS, ONLINE_MODELS, ModelConfig  # noqa: F401  (re-exported)

PRETRAIN_KIND = "lvs-pretrain"
FINETUNE_KIND = "lvs-finetune"


@cache
def _field_docs(cls) -> dict[str, str]:
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(getattr(b, "value", None), ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


def doc(cls, name: str) -> str:
    """The one-line documentation of field ``name`` of config class ``cls`` (the CLI's help)."""
    return _field_docs(cls)[name]


def run_identity(cfg, drop: tuple[str, ...]) -> dict:
    """A config's identity: its fields as JSON values (paths resolved), less ``drop``."""
    d = {k: (str(v.resolve()) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}  # paths from any cwd
    for k in drop:  # what a resumed run may change (its length, its folder, how it runs, how often it reports)
        d.pop(k)
    return d


@dataclass
class PretrainConfig:
    dataset: Path
    """Training dataset (an `lvs datagen` output)."""
    out: Path = Path("runs/pretrain-lvs")
    """Run folder (rerun the same command to resume after an interruption)."""
    model: ModelConfig | str = field(default_factory=ModelConfig)
    """The network (its resolution is the dataset's); a name stands for that model's defaults."""
    steps: int = 1500
    """Optimizer steps (a rerun with more steps extends the run)."""
    batch_size: int = 128
    """Batch size."""
    lr: float = 1e-3
    """Adam learning rate (peak, with --lr-schedule cosine)."""
    lr_schedule: str = "cosine"
    """cosine (decay to 0 over --steps) or constant."""
    val: Path | None = None
    """A val-split dataset (`lvs datagen --split val`) for validation accuracy; a test split is refused."""
    device: str = "cpu"
    """cpu or cuda."""
    seed: int = 0
    """Seed of initialisation and batch sampling."""
    eval_every: int = 250
    """Steps between validation passes."""
    checkpoint_every: int = 250
    """Steps between checkpoints."""
    augment: bool = True
    """Left-right mirror augmentation (image flipped, action a -> 6 - a)."""
    val_frames: int = 4096
    """Validation frames (a fixed random subset of --val)."""
    extra: list[Path] = field(default_factory=list)
    """More train-split datasets whose frames join --dataset's, e.g. rounds of `lvs datagen --driver` (DAgger: the states the servo visits, labelled by the oracle)."""

    def __post_init__(self):
        from lvs.dataset import dataset_meta

        self.dataset, self.out = Path(self.dataset), Path(self.out)
        self.val = Path(self.val) if self.val else None
        positive(self, "steps", "batch_size", "eval_every", "checkpoint_every", "val_frames")
        if not self.lr > 0:
            raise UserError(f"--lr must be positive, got {self.lr}")
        if self.lr_schedule not in ("cosine", "constant"):
            raise UserError(f"unknown --lr-schedule {self.lr_schedule!r}; use cosine or constant")
        check_device(self.device)
        res = int(dataset_meta(self.dataset)["resolution"])
        self.extra = [p for p, _ in extra_datasets(self.extra, res)]
        if self.val is not None:
            vmeta = dataset_meta(self.val)
            if (vres := int(vmeta["resolution"])) != res:
                raise UserError(f"--val {self.val} is {vres}x{vres} but --dataset is {res}x{res}; use datasets of one resolution")
            not_test("--val", self.val, vmeta["split"])
        m = ModelConfig(name=self.model) if isinstance(self.model, str) else self.model
        self.model = ModelConfig.from_dict({**asdict(m), "resolution": res})
        if self.model.corr:
            check_corr(self.model.corr, self.model.name, res)
            self.model.corr = str(Path(self.model.corr).resolve())  # from any cwd

    def identity(self) -> dict:
        d = run_identity(self, ("steps", "out", "device", "eval_every", "checkpoint_every", "val_frames"))
        d["extra"] = [str(p.resolve()) for p in self.extra]
        if not d["extra"]:  # runs from before --extra-dataset keep their identity
            d.pop("extra")
        return d


@dataclass
class FinetuneConfig:
    # --- where from, where to
    out: Path
    """Run folder (rerun the same command to resume after an interruption)."""
    init: Path | None = None
    """Start from this lvs pretrain (or finetune) run."""
    model: str | None = None
    """Start from scratch with this model (lvs, siamese, inverse-dynamics) instead of --init."""
    steps: int = 6000
    """DQN updates (one per environment step after --learning-starts); a rerun with more extends the run."""
    resolution: int | None = None
    """Image size from scratch (64, 128, 256); with --init it must match the run."""
    # --- the task
    reward: str = "dist-delta"
    """dist-minimize (the paper's), dist-delta (the same without max(0, .): retreating costs) or progress (Sadeghi's)."""
    distance: str = "polar"
    """Distance the reward uses: polar (d_polar) or pose (LaValle)."""
    success_bonus: float = 1.0
    """Reward added on success (1 = a whole path's distance reward; the authors' code used 50 on their scale)."""
    collision_penalty: float | None = None
    """Reward -P for a step that collides (the episode ends either way). Default: none, a collision just ends the episode with reward 0."""
    smooth: int | None = None
    """Averaging filter on the correspondence map. Default: the init run's (0 from scratch)."""
    corr: str | None = None
    """Estimator run whose maps the env workers give the policy (RGB only). Default: the init run's --corr (none: the GT map)."""
    goal: str | None = None
    """Training goals: view (whole views, the default), object (furniture crops; textured scenes only) or mixed (half crops)."""
    crop_share: float | None = None
    """With --goal mixed: the share of episodes with a crop goal, each on a furnished scene (default: half of the episodes, a view goal where the scene has no furniture: about 1 in 5 on the train split)."""
    # --- DQN (the paper, the authors' code)
    batch_size: int = 128
    """Minibatch size."""
    lr: float = 1e-5
    """RMSprop learning rate."""
    gamma: float = 0.97
    """Discount factor."""
    buffer_size: int = 50000
    """Replay buffer capacity in frames (about 100 kB each at 128x128)."""
    learning_starts: int = 1000
    """Environment steps collected before the first update (and after a resume)."""
    train_freq: int = 1
    """Environment steps per DQN update."""
    target_update: int = 10
    """Episodes between hard target-network copies (the authors: 10 goal images)."""
    tau: float = 1.0
    """Polyak factor per update; 1 = hard copies every --target-update episodes."""
    double: bool = True
    """Double DQN targets (online net picks a', target net scores it)."""
    grad_clip: float = 1.0
    """Gradients clamped to +- this value (the authors)."""
    oracle_margin: float = 0.05
    """DQfD large-margin loss toward the expert's action at visited states (DAgger labels); 0 = plain DQN."""
    # --- exploration
    eps_start: float | None = None
    """Initial epsilon. Default 0.9 from scratch (the authors), 0.3 with --init."""
    eps_end: float = 0.05
    """Final epsilon."""
    eps_decay: float = 10000.0
    """Epsilon time constant in environment steps: eps_end + (eps_start - eps_end) exp(-t / eps_decay)."""
    # --- the Q-network
    freeze_encoder: bool = False
    """Train only the action head (the inverse-dynamics baseline)."""
    calibrate_head: bool = True
    """With --init: rescale the pretrained logits to the returns' scale before the first update (argmax kept)."""
    dueling: bool = True
    """Dueling Q = V(s) + A(s, a) - mean A: a new state-value stream beside the (pretrained) action head."""
    # --- evaluation and checkpoints
    val: Path | None = None
    """A val-split dataset whose episodes are evaluated every --eval-every updates (success, SPL); picks best/."""
    eval_every: int = 1000
    """Updates between evaluations on --val."""
    eval_episodes: int | None = None
    """Evaluate on only the first N --val episodes."""
    checkpoint_every: int = 1000
    """Updates between checkpoints."""
    max_steps: int = 50
    """Step limit of the training episodes (evaluation uses the --val dataset's own)."""
    # --- training episodes, machine
    device: str = "cpu"
    """cpu or cuda."""
    threads: int | None = None
    """Torch CPU threads of the learner (default: torch's choice)."""
    seed: int = 0
    """Seed of initialisation, exploration, episodes and minibatches."""
    workers: int = 2
    """Env worker processes, each stepping its own episode while the learner updates; 0 runs the env in the learner's process."""
    scenes: list[str] = field(default_factory=list)
    """Training scene id (repeatable). Default: the train split's scenes."""
    amp: bool | None = None
    """bfloat16 autocast of the encoder on the CPU (head and loss stay float32). Default: on where the CPU has bfloat16 in hardware (AMX or AVX-512 BF16), off elsewhere (emulated there: ~7x slower updates)."""
    compile: bool = True
    """torch.compile the encoder for the minibatch passes (about a minute to compile, then ~1.4x faster updates)."""
    channels_last: bool = True
    """Channels-last memory format of the encoder's tensors."""

    def __post_init__(self):
        from lvs.camera import check_resolution
        from lvs.geometry import DISTANCES, REWARDS

        self.out = Path(self.out)
        self.init = Path(self.init) if self.init else None
        self.val = Path(self.val) if self.val else None
        if self.init is None and self.model is None:
            raise UserError("give --init RUN (an lvs pretrain run) or --model lvs to start from scratch")
        if self.init is not None and self.model is not None:
            raise UserError("give either --init RUN or --model NAME, not both (the init run fixes the model)")
        if self.model is not None and self.model not in ONLINE_MODELS:
            raise UserError(f"--model {self.model!r} cannot be finetuned; use {', '.join(ONLINE_MODELS)}")
        if self.reward not in REWARDS:
            raise UserError(f"unknown --reward {self.reward!r}; use one of {', '.join(REWARDS)}")
        if self.distance not in DISTANCES:
            raise UserError(f"unknown --distance {self.distance!r}; use one of {', '.join(DISTANCES)}")
        positive(self, "steps", "batch_size", "buffer_size", "train_freq", "target_update", "eval_every",
                  "checkpoint_every", "max_steps")
        if self.learning_starts < self.batch_size:
            raise UserError(f"--learning-starts ({self.learning_starts}) must be at least --batch-size ({self.batch_size})")
        if self.buffer_size < self.learning_starts:
            raise UserError(f"--buffer-size ({self.buffer_size}) must hold --learning-starts ({self.learning_starts}) transitions")
        if not (self.lr > 0 and 0 < self.gamma < 1 and 0 < self.tau <= 1 and self.grad_clip > 0 <= self.oracle_margin):
            raise UserError("need --lr > 0, 0 < --gamma < 1, 0 < --tau <= 1, --grad-clip > 0 and --oracle-margin >= 0")
        if self.collision_penalty is not None and not self.collision_penalty >= 0:
            raise UserError(f"--collision-penalty must be >= 0 (the reward of a colliding step is minus it), got {self.collision_penalty}")
        if self.eps_start is None:
            self.eps_start = 0.9 if self.init is None else 0.3
        if not (0 <= self.eps_end <= self.eps_start <= 1 and self.eps_decay > 0):
            raise UserError("need 0 <= --eps-end <= --eps-start <= 1 and --eps-decay > 0")
        if not 0 <= self.workers <= 16:
            raise UserError(f"--workers must be 0 (env in the learner's process) to 16 env worker processes, got {self.workers}")
        for name in ("eval_episodes", "threads"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        check_device(self.device)
        if self.goal not in (None, "view", "object", "mixed"):
            raise UserError(f"unknown --goal {self.goal!r}; use view, object or mixed")
        if self.crop_share is not None:
            from lvs.objects import crop_share_problem
            from lvs.scenes import default_scene_ids, load_scene

            scenes = {sid: load_scene(sid) for sid in (self.scenes or default_scene_ids("train"))}
            if why := crop_share_problem(self.goal, self.crop_share, scenes, cli=True):
                raise UserError(why)
        if self.goal == "object":
            from lvs.objects import furniture
            from lvs.scenes import default_scene_ids, load_scene

            if bare := [s for s in (self.scenes or default_scene_ids("train")) if not furniture(load_scene(s))]:
                raise UserError(f"--goal object: scenes {', '.join(bare)} have no furniture; give --scene of textured scenes or --goal mixed")
        if self.scenes:
            from lvs.scenes import load_scene

            for sid in self.scenes:
                try:
                    load_scene(sid)
                except ValueError as e:
                    raise UserError(f"--scene: {e}") from None
        if self.init is not None:
            self.model_config = self._init_model_config()
        else:
            try:
                res = check_resolution(self.resolution or 128)
            except ValueError as e:
                raise UserError(str(e)) from None
            self.model_config = ModelConfig(name=self.model, resolution=res, smooth=self.smooth or 0)
        if self.smooth is not None:
            self.model_config.smooth = self.smooth
        if self.corr is not None:
            check_corr(self.corr, self.model_config.name, self.model_config.resolution)
            self.model_config.corr = str(Path(self.corr).resolve())
        if self.val is not None:
            from lvs.dataset import load_episodes

            vset = load_episodes(self.val, resolution=self.model_config.resolution, what="--val")  # checks it now
            not_test("--val", self.val, vset.split)

    def _init_model_config(self) -> ModelConfig:
        from train.rundir import read_run_config

        rc = read_run_config(self.init, "--init")
        if rc.get("kind") not in (PRETRAIN_KIND, FINETUNE_KIND) or "model" not in rc:
            raise UserError(f"--init {self.init} is a {rc.get('kind', 'unknown')!r} directory, not an lvs pretrain or finetune run")
        mcfg = ModelConfig.from_dict(rc["model"])
        if mcfg.name not in ONLINE_MODELS:
            raise UserError(f"--init {self.init} is a {mcfg.name!r} model, which has no single-frame Q form; use {', '.join(ONLINE_MODELS)}")
        if self.resolution is not None and self.resolution != mcfg.resolution:
            raise UserError(f"--init {self.init} was trained at {mcfg.resolution}x{mcfg.resolution} but --resolution is {self.resolution}; "
                            "drop --resolution or use a run of that resolution")
        return mcfg

    def identity(self) -> dict:
        return run_identity(self, ("steps", "out", "device", "workers", "threads", "eval_every", "checkpoint_every",
                                "eval_episodes", "compile"))
