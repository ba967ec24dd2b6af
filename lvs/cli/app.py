"""The ``lvs`` command line: thin Typer commands that parse options and hand off to one function.

Errors in the user's input (``lvs.errors.UserError``, bad option values) become one line on stderr
and exit code 2, without a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

try:  # typer >= 0.20 vendors click
    from typer._click import exceptions as cx
except ImportError:  # pragma: no cover
    from click import exceptions as cx

from lvs.errors import UserError

app = typer.Typer(
    name="lvs",
    help="Learned visual servoing for navigation: PyBullet scenes, LeRobot datasets, supervised "
    "pretraining, DQN finetuning and evaluation against classical IBVS.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.command()
def preview(
    out: Annotated[Path, typer.Option(help="Folder for the PNGs (one per scene).")] = Path("docs/preview"),
    scene: Annotated[
        Optional[list[str]],
        typer.Option(help="Scene id such as textured_0000 (repeatable). Default: the first train scene of each family."),
    ] = None,
    resolution: Annotated[int, typer.Option(help="Image size in pixels: 64, 128 or 256.")] = 128,
    seed: Annotated[int, typer.Option(help="Seed of the sampled start/goal pairs.")] = 0,
) -> None:
    """Render scene previews (PNG): top-down occupancy map with sampled start/goal pairs, and the robot's RGB, depth, goal view and coloured correspondence map."""
    from lvs.camera import check_resolution
    from lvs.preview import preview as run
    from lvs.scenes import FAMILIES, load_scene, scene_id

    _user(check_resolution, resolution)
    ids = scene or [scene_id(f, 0) for f in FAMILIES]
    for sid in ids:
        _user(load_scene, sid)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; give a folder for the preview PNGs")
    for path in run(ids, out, resolution, seed):
        typer.echo(str(path))


@app.command()
def scenes(
    split: Annotated[str, typer.Option(help="train or test.")] = "train",
) -> None:
    """List the default scenes of a split with their family, size and object counts."""
    from lvs.scenes import default_scene_ids, load_scene

    for sid in _user(default_scene_ids, split):
        s = load_scene(sid)
        w, h = s.extent
        kinds = [b.kind for b in s.boxes]
        typer.echo(f"{sid}\t{s.family}\t{w:.1f} x {h:.1f} m\twalls={kinds.count('wall')}\tfurniture={kinds.count('furniture')}")


@app.command()
def benchmark(
    seconds: Annotated[float, typer.Option(help="Seconds spent on each timed figure.")] = 2.0,
    datagen_episodes: Annotated[
        int, typer.Option(help="Episodes of the one-worker datagen run (twice as many with 2 workers); 0 skips it.")
    ] = 16,
    out: Annotated[Optional[Path], typer.Option(help="Also write the JSON to this file.")] = None,
) -> None:
    """Print benchmark figures as JSON: bare render fps at 64/128/256, correspondence + overlap ms per frame and its share of a render, env step fps beside bare render fps, datagen frames/s (1 and 2 workers), oracle success rate and bytes per frame, pretrain ms per step of every model at 128/256 and loader samples/s against what training consumes, finetune collector env steps/s beside bare render fps, ms per DQN update at batch 128 per CPU variant and the extrapolated hours of the paper's 50k updates."""
    from lvs.bench import bench_env, bench_world

    res = {"world": bench_world(seconds=seconds), "env": bench_env(seconds=max(seconds, 3.0))}
    if datagen_episodes > 0:
        from datagen.bench import bench_datagen
        from train.bench import bench_pretrain

        # the pretrain loader is measured on the benchmark's own freshly generated dataset
        res["datagen"], res["pretrain"] = bench_datagen(episodes=datagen_episodes, then=lambda d: bench_pretrain(d))
    else:
        from train.bench import bench_pretrain

        res["pretrain"] = bench_pretrain(None)
    from train.bench import bench_finetune

    res["finetune"] = bench_finetune(seconds=max(seconds, 3.0))
    text = json.dumps(res, indent=2)
    typer.echo(text)
    if out is not None:
        out.write_text(text + "\n")


@app.command()
def datagen(
    out: Annotated[
        Optional[Path], typer.Option(help="Dataset folder. Default: datasets/{split}-{resolution}.")
    ] = None,
    split: Annotated[str, typer.Option(help="train or test: which scenes (disjoint sets) to use.")] = "train",
    episodes: Annotated[int, typer.Option(help="Number of episodes to write.")] = 100,
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives the same episodes for any --workers.")] = 0,
    resolution: Annotated[int, typer.Option(help="Image size in pixels: 64, 128 or 256.")] = 128,
    workers: Annotated[int, typer.Option(help="Worker processes (one PyBullet client each).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a complete dataset at --out.")] = False,
    shard_size: Annotated[int, typer.Option(help="Episodes per shard (the unit of resume and of parallel work).")] = 10,
    max_steps: Annotated[int, typer.Option(help="Episode step limit.")] = 50,
    scene: Annotated[
        Optional[list[str]], typer.Option(help="Scene id (repeatable). Default: the split's default scenes.")
    ] = None,
) -> None:
    """Sample start/goal pairs (overlap >= 1/256 of the image, oracle must succeed), roll out the oracle and write RGB, depth, correspondence, poses and oracle actions as a LeRobot dataset. Rerun the same command to resume after an interruption."""
    from datagen.generate import DatagenConfig, run

    cfg = DatagenConfig(
        out=out or Path("datasets") / f"{split}-{resolution}",
        split=split,
        episodes=episodes,
        seed=seed,
        resolution=resolution,
        workers=workers,
        overwrite=overwrite,
        shard_size=shard_size,
        max_steps=max_steps,
        scenes=list(scene or []),
        argv=["lvs", *sys.argv[1:]] if sys.argv and sys.argv[0].endswith("lvs") else [],
    )
    path = run(cfg)
    typer.echo(str(path))


@app.command()
def pretrain(
    dataset: Annotated[Path, typer.Option(help="Training dataset (an `lvs datagen` output).")],
    model: Annotated[str, typer.Option(help="lvs, inverse-dynamics, siamese or locomotion.")] = "lvs",
    out: Annotated[Optional[Path], typer.Option(help="Run folder. Default: runs/pretrain-{model}.")] = None,
    steps: Annotated[int, typer.Option(help="Optimizer steps (a rerun with more steps extends the run).")] = 1500,
    batch_size: Annotated[int, typer.Option(help="Batch size.")] = 128,
    lr: Annotated[float, typer.Option(help="Adam learning rate (peak, with --lr-schedule cosine).")] = 1e-3,
    lr_schedule: Annotated[str, typer.Option(help="cosine (decay to 0 over --steps) or constant.")] = "cosine",
    val: Annotated[Optional[Path], typer.Option(help="Held-out dataset for validation accuracy (the test split).")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed of initialisation and batch sampling.")] = 0,
    smooth: Annotated[int, typer.Option(help="lvs: averaging filter size on the correspondence map (0 = off).")] = 0,
    valid_mask: Annotated[bool, typer.Option(help="lvs: feed the correspondence valid mask as a third channel.")] = True,
    augment: Annotated[bool, typer.Option(help="Left-right mirror augmentation (image flipped, action a -> 6 - a).")] = True,
    eval_every: Annotated[int, typer.Option(help="Steps between validation passes.")] = 250,
    checkpoint_every: Annotated[int, typer.Option(help="Steps between checkpoints.")] = 250,
    coords: Annotated[bool, typer.Option(help="lvs: append two pixel-coordinate channels to the map (beyond the paper).")] = False,
    head_hidden: Annotated[int, typer.Option(help="Hidden ReLU layer of this width in the action module (0 = the paper's single linear layer).")] = 0,
    head_dropout: Annotated[float, typer.Option(help="Dropout on that hidden layer (needs --head-hidden).")] = 0.0,
) -> None:
    """Train a model supervised on the oracle's actions (cross-entropy): the paper's perception module on the correspondence map (lvs) or a learned baseline on RGB. Rerun the same command to resume after an interruption."""
    from train.pretrain import Diverged, PretrainConfig, run

    cfg = PretrainConfig(
        dataset=dataset, model=model, out=out or Path("runs") / f"pretrain-{model}", steps=steps,
        batch_size=batch_size, lr=lr, lr_schedule=lr_schedule, val=val, device=device, seed=seed, smooth=smooth,
        use_valid_mask=valid_mask, augment=augment, eval_every=eval_every, checkpoint_every=checkpoint_every,
        coords=coords, head_hidden=head_hidden, head_dropout=head_dropout,
    )
    try:
        typer.echo(str(run(cfg)))
    except Diverged as e:
        print(f"lvs: stopped: {e}", file=sys.stderr)
        raise typer.Exit(3) from None


@app.command()
def finetune(
    out: Annotated[Path, typer.Option(help="Run folder (rerun the same command to resume after an interruption).")],
    init: Annotated[Optional[Path], typer.Option(help="Start from this lvs pretrain (or finetune) run.")] = None,
    model: Annotated[Optional[str], typer.Option(help="Start from scratch with this model (lvs, siamese, inverse-dynamics) instead of --init.")] = None,
    steps: Annotated[int, typer.Option(help="DQN updates (one per environment step after --learning-starts); a rerun with more extends the run.")] = 10000,
    val: Annotated[Optional[Path], typer.Option(help="Test-split dataset whose episodes are evaluated every --eval-every updates (success, SPL); picks best/.")] = None,
    reward: Annotated[str, typer.Option(help="dist-minimize (the paper's) or progress (Sadeghi's).")] = "dist-minimize",
    distance: Annotated[str, typer.Option(help="Distance the reward uses: polar (d_polar) or pose (LaValle).")] = "polar",
    success_bonus: Annotated[float, typer.Option(help="Reward added on success (the authors' code used 50; off by default).")] = 0.0,
    resolution: Annotated[Optional[int], typer.Option(help="Image size from scratch (64, 128, 256); with --init it must match the run.")] = None,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 128,
    lr: Annotated[float, typer.Option(help="RMSprop learning rate.")] = 1e-5,
    gamma: Annotated[float, typer.Option(help="Discount factor.")] = 0.97,
    buffer_size: Annotated[int, typer.Option(help="Replay buffer capacity in frames (about 100 kB each at 128x128).")] = 50000,
    learning_starts: Annotated[int, typer.Option(help="Environment steps collected before the first update (and after a resume).")] = 1000,
    target_update: Annotated[int, typer.Option(help="Episodes between hard target-network copies (the authors: 10 goal images).")] = 10,
    tau: Annotated[float, typer.Option(help="Polyak factor per update; 1 = hard copies every --target-update episodes.")] = 1.0,
    double: Annotated[bool, typer.Option(help="Double DQN targets (online net picks a', target net scores it).")] = True,
    eps_start: Annotated[Optional[float], typer.Option(help="Initial epsilon. Default 0.9 from scratch (the authors), 0.3 with --init.")] = None,
    eps_end: Annotated[float, typer.Option(help="Final epsilon.")] = 0.05,
    eps_decay: Annotated[float, typer.Option(help="Epsilon time constant in environment steps: eps_end + (eps_start - eps_end) exp(-t / eps_decay).")] = 10000.0,
    freeze_encoder: Annotated[bool, typer.Option("--freeze-encoder", help="Train only the action head (the inverse-dynamics baseline).")] = False,
    calibrate_head: Annotated[bool, typer.Option(help="With --init: rescale the pretrained logits to the returns' scale before the first update (argmax kept).")] = True,
    dueling: Annotated[bool, typer.Option(help="Dueling Q = V(s) + A(s, a) - mean A: a new state-value stream beside the (pretrained) action head.")] = True,
    smooth: Annotated[Optional[int], typer.Option(help="Averaging filter on the correspondence map. Default: the init run's (0 from scratch).")] = None,
    eval_every: Annotated[int, typer.Option(help="Updates between test evaluations.")] = 1000,
    eval_episodes: Annotated[Optional[int], typer.Option(help="Evaluate on only the first N --val episodes.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Updates between checkpoints.")] = 1000,
    scene: Annotated[Optional[list[str]], typer.Option(help="Training scene id (repeatable). Default: the train split's scenes.")] = None,
    workers: Annotated[int, typer.Option(help="Env worker processes, each stepping its own episode while the learner updates; 0 runs the env in the learner's process.")] = 2,
    amp: Annotated[bool, typer.Option(help="bfloat16 autocast of the encoder on the CPU (head and loss stay float32).")] = True,
    compile: Annotated[bool, typer.Option(help="torch.compile the encoder for the minibatch passes (about a minute to compile, then ~1.4x faster updates).")] = True,
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads of the learner (default: torch's choice).")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    seed: Annotated[int, typer.Option(help="Seed of initialisation, exploration, episodes and minibatches.")] = 0,
) -> None:
    """Finetune a policy online with DQN in the simulator over the train scenes, from a pretrained perception module (--init) or from scratch (--model lvs). Writes model.safetensors (last), best/ (best test success), metrics.jsonl, TensorBoard and learning_curve.png."""
    from train.finetune import FinetuneConfig, run
    from train.pretrain import Diverged

    cfg = FinetuneConfig(
        out=out, init=init, model=model, steps=steps, val=val, reward=reward, distance=distance, success_bonus=success_bonus,
        resolution=resolution, batch_size=batch_size, lr=lr, gamma=gamma, buffer_size=buffer_size,
        learning_starts=learning_starts, target_update=target_update, tau=tau, double=double, eps_start=eps_start,
        eps_end=eps_end, eps_decay=eps_decay, freeze_encoder=freeze_encoder, calibrate_head=calibrate_head, dueling=dueling, smooth=smooth,
        eval_every=eval_every, eval_episodes=eval_episodes, checkpoint_every=checkpoint_every, scenes=list(scene or []),
        workers=workers, amp=amp, compile=compile, threads=threads, device=device, seed=seed,
    )
    try:
        typer.echo(str(run(cfg)))
    except Diverged as e:
        print(f"lvs: stopped: {e}", file=sys.stderr)
        raise typer.Exit(3) from None


_IBVS_FEATURES = ("gt4", "gtdense", "sift", "orb", "akaze")  # mirrors eval.ibvs (kept light: no cv2 import)
_IBVS_DEPTHS = ("gtdepth", "constdepth", "noisydepth", "nodepth")
_METHOD_HELP = (
    "Method, repeatable. oracle; ibvs (= ibvs-gt4-gtdepth); "
    + ", ".join(f"ibvs-{f}-{d}" for f in _IBVS_FEATURES for d in _IBVS_DEPTHS)
    + "; or an lvs pretrain run directory RUN, optionally followed by correspondence options "
    "@smoothK, @sigmaPX, @coverageP, @dis, @sift, and @mirror (test-time mirror augmentation) "
    "(e.g. runs/pretrain-lvs@smooth5@sigma8)."
)


@app.command(name="eval")
def evaluate(
    dataset: Annotated[Path, typer.Option(help="Test dataset (lvs datagen --split test): its episodes are the benchmark.")],
    out: Annotated[Path, typer.Option(help="Results folder: results.json, episodes.csv, results.md, PNG figures.")],
    method: Annotated[list[str], typer.Option(help=_METHOD_HELP)] = ["oracle"],
    episodes: Annotated[Optional[int], typer.Option(help="Use only the first N episodes.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of noisy depth / corrupted correspondence.")] = 0,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace earlier results in --out.")] = False,
    video: Annotated[int, typer.Option(help="Record the first N episodes of every method as videos/METHOD.mp4: current view, goal view, coloured correspondence and the action values (the paper's Figure 1).")] = 0,
    suite: Annotated[
        Optional[str],
        typer.Option(help="table1 (perception inputs: give the pretrain or finetune runs), table2 (rewards: give lvs finetune runs trained with different --reward / --distance), table3 (IBVS variants by family, plus any --method), noise (sigma / coverage sweeps of the first run given); the paper's figures are printed beside ours."),
    ] = None,
) -> None:
    """Score controllers on the same held-out episodes: success overall / short / long / per family with 95% intervals, SPL, final errors, collisions."""
    from eval.runner import EvalConfig, run

    cfg = EvalConfig(dataset=dataset, out=out, methods=list(method), episodes=episodes, seed=seed, overwrite=overwrite,
                     suite=suite, video=video)
    run(cfg)
    typer.echo((out / "results.md").read_text(), nl=False)


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for everything the demo writes.")] = Path("out/demo"),
    demo_finetune_steps: Annotated[int, typer.Option("--finetune-steps", help="DQN updates of the demo's finetune.")] = 1500,
) -> None:
    """Run the pipeline at a small scale: scene previews, train and test datasets, a pretrained lvs policy, its DQN finetune, and an evaluation against the oracle and IBVS on the held-out episodes (with videos). Rerunning reuses the datasets and resumes the runs."""
    from lvs.preview import preview as run_preview
    from lvs.scenes import FAMILIES, scene_id

    from datagen.generate import DatagenConfig, run as run_datagen
    from eval.runner import EvalConfig, markdown_table, run as run_eval
    from train.finetune import FinetuneConfig, run as run_finetune
    from train.pretrain import PretrainConfig, run as run_pretrain

    typer.echo("[demo] scene previews")
    for path in run_preview([scene_id(f, 0) for f in FAMILIES], out / "preview"):
        typer.echo(f"  {path}")
    sets = {}
    for split, n in (("train", 60), ("test", 24)):
        typer.echo(f"[demo] datagen {split}: {n} episodes at 128x128")
        ds = sets[split] = out / f"{split}-128"
        if (ds / "meta" / "lvs.json").exists():
            typer.echo(f"  {ds} (already there)")
            continue
        run_datagen(DatagenConfig(out=ds, split=split, episodes=n, seed=0, workers=2, shard_size=10))
        typer.echo(f"  {ds} (card: {ds / 'README.md'})")
    run_dir = out / "pretrain-lvs"
    typer.echo("[demo] pretrain lvs (perception module on the correspondence map), 400 steps")
    run_pretrain(PretrainConfig(dataset=sets["train"], val=sets["test"], model="lvs", out=run_dir, steps=400,
                                eval_every=100, checkpoint_every=100))
    val = [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines() if "val_accuracy" in l]
    typer.echo(f"  held-out action accuracy {val[-1]['val_accuracy']:.1%}")
    ft_dir = out / "finetune-lvs"
    typer.echo(f"[demo] finetune lvs online with DQN from the pretrained run, {demo_finetune_steps} updates")
    run_finetune(FinetuneConfig(out=ft_dir, init=run_dir, steps=demo_finetune_steps, val=sets["test"],
                                eval_every=max(demo_finetune_steps // 3, 1), checkpoint_every=max(demo_finetune_steps // 3, 1),
                                learning_starts=500, buffer_size=10000))
    evs = [json.loads(l) for l in (ft_dir / "metrics.jsonl").read_text().splitlines() if "eval_success_rate" in l]
    typer.echo(f"  test success {evs[0]['eval_success_rate']:.1%} before, {evs[-1]['eval_success_rate']:.1%} after "
               f"(learning curve: {ft_dir / 'learning_curve.png'})")
    typer.echo("[demo] eval on the held-out test episodes")
    res = run_eval(EvalConfig(dataset=sets["test"], out=out / "eval",
                              methods=["oracle", "ibvs", "ibvs-gt4-nodepth", str(run_dir), f"{run_dir}@smooth5", f"{run_dir}@dis",
                                       str(ft_dir), f"{ft_dir}@smooth5"],
                              overwrite=True, video=2))
    typer.echo(markdown_table(res), nl=False)
    typer.echo(f"[demo] figures: {out / 'eval' / 'success.png'}, {out / 'eval' / 'trajectories.png'}; videos: {out / 'eval' / 'videos'}")


def _user(fn, *args, **kwargs):
    """Call ``fn``; a ValueError it raises is the user's input being wrong."""
    try:
        return fn(*args, **kwargs)
    except ValueError as e:
        raise UserError(str(e)) from None


def main(argv: list[str] | None = None) -> None:
    # OpenMP threads that spin after each parallel region steal the second core from the env
    # workers and other processes (measured: finetune collector 0.71x -> 0.88x render fps, DQN
    # update time unchanged); torch loads OpenMP lazily, inside the commands, so this takes effect
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        rc = app(args=argv, standalone_mode=False)  # returns the code of a typer.Exit in this mode
        if isinstance(rc, int) and rc:
            sys.exit(rc)
    except UserError as e:
        print(f"lvs: error: {e}", file=sys.stderr)
        sys.exit(2)
    except cx.NoArgsIsHelpError:
        sys.exit(0)
    except cx.UsageError as e:
        hint = f" (see: lvs {e.ctx.info_name} --help)" if e.ctx is not None and e.ctx.parent is not None else " (see: lvs --help)"
        print(f"lvs: error: {e.format_message()}{hint}", file=sys.stderr)
        sys.exit(2)
    except typer.Abort:
        print("lvs: interrupted", file=sys.stderr)
        sys.exit(130)
    except typer.Exit as e:
        sys.exit(e.exit_code)


if __name__ == "__main__":
    main()
