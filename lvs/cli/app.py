"""The ``lvs`` command line: thin Typer commands that parse options and hand off to one function.

Errors in the user's input (``lvs.errors.UserError``, bad option values) become one line on stderr
and exit code 2, without a traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

try:  # typer >= 0.20 vendors click
    from typer._click import exceptions as cx
except ImportError:  # pragma: no cover
    from click import exceptions as cx

from lvs.errors import Diverged, UserError
from train.configs import FinetuneConfig as FT
from train.configs import doc
from lvs.cli.helptext import BACKEND_HELP, BENCH_HELP, RAY_ADDRESS_HELP
from lvs.cli.helptext import METHOD_HELP as _METHOD_HELP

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
    split: Annotated[str, typer.Option(help="train, val or test.")] = "train",
) -> None:
    """List the default scenes of a split with their family, size and object counts."""
    from lvs.scenes import default_scene_ids, load_scene

    for sid in _user(default_scene_ids, split):
        s = load_scene(sid)
        w, h = s.extent
        kinds = [b.kind for b in s.boxes]
        typer.echo(f"{sid}\t{s.family}\t{w:.1f} x {h:.1f} m\twalls={kinds.count('wall')}\tfurniture={kinds.count('furniture')}")


from lvs.cli.benchcmd import benchmark  # noqa: E402  (the benchmark command, in its own file)

app.command(help=BENCH_HELP)(benchmark)


@app.command()
def datagen(
    out: Annotated[
        Optional[Path], typer.Option(help="Dataset folder. Default: datasets/{split}-{resolution}.")
    ] = None,
    split: Annotated[str, typer.Option(help="train, val or test: which scenes (disjoint layouts; test also has unseen textures) to use. Val is for choosing checkpoints and settings; test is only scored.")] = "train",
    episodes: Annotated[int, typer.Option(help="Number of episodes to write.")] = 100,
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives the same episodes for any --workers.")] = 0,
    resolution: Annotated[int, typer.Option(help="Image size in pixels: 64, 128 or 256.")] = 128,
    workers: Annotated[int, typer.Option(help="Worker processes (one PyBullet client each).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a complete dataset at --out.")] = False,
    shard_size: Annotated[int, typer.Option(help="Episodes per shard (the unit of resume and of parallel work).")] = 10,
    max_steps: Annotated[int, typer.Option(help="Episode step limit.")] = 50,
    scene: Annotated[
        Optional[list[str]], typer.Option(help="Scene id (repeatable). Default: the split's default scenes. Val scenes from index 750 on (e.g. textured_0750) show a val texture set of their own, unseen in training and disjoint from test's.")
    ] = None,
    goal: Annotated[str, typer.Option(help="view (the goal is a whole view), object (a furniture piece's crop: the goal view black outside its box, the map restricted to it; textured scenes only) or mixed (half object goals where a scene has furniture).")] = "view",
    crop_share: Annotated[Optional[float], typer.Option(help="With --goal mixed: the share of episodes with a crop goal, each on a furnished scene drawn at random (the others: view goals on any scene). Default: half of the episodes on the furnished scenes, the scenes in turn.")] = None,
    backend: Annotated[str, typer.Option(help="Where shards run: " + BACKEND_HELP)] = "local",
    ray_address: Annotated[Optional[str], typer.Option(help=RAY_ADDRESS_HELP)] = None,
    driver: Annotated[Optional[str], typer.Option(help="Record the rollouts of this controller (lvs eval's --method syntax, e.g. RUN@corr:CORR_RUN@eps0.2) instead of the oracle's, on the same oracle-checked pairs: every frame keeps the oracle's action and values at the visited state as its label (DAgger's data), and driver.action holds what was done.")] = None,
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
        goal=goal, crop_share=crop_share, backend=backend, ray_address=ray_address,
        driver=driver, driver_factory="eval.methods:make_controller" if driver else None,
    )
    path = run(cfg)
    typer.echo(str(path))


from lvs.cli.pretraincmd import pretrain  # noqa: E402  (the pretrain command, in its own file)

app.command()(pretrain)


@app.command()
def finetune(
    out: Annotated[Path, typer.Option(help=doc(FT, "out"))],
    init: Annotated[Optional[Path], typer.Option(help=doc(FT, "init"))] = None,
    model: Annotated[Optional[str], typer.Option(help=doc(FT, "model"))] = None,
    steps: Annotated[int, typer.Option(help=doc(FT, "steps"))] = FT.steps,
    val: Annotated[Optional[Path], typer.Option(help=doc(FT, "val"))] = None,
    reward: Annotated[str, typer.Option(help=doc(FT, "reward"))] = FT.reward,
    distance: Annotated[str, typer.Option(help=doc(FT, "distance"))] = FT.distance,
    success_bonus: Annotated[float, typer.Option(help=doc(FT, "success_bonus"))] = FT.success_bonus,
    collision_penalty: Annotated[Optional[float], typer.Option(help=doc(FT, "collision_penalty"))] = None,
    resolution: Annotated[Optional[int], typer.Option(help=doc(FT, "resolution"))] = None,
    batch_size: Annotated[int, typer.Option(help=doc(FT, "batch_size"))] = FT.batch_size,
    lr: Annotated[float, typer.Option(help=doc(FT, "lr"))] = FT.lr,
    gamma: Annotated[float, typer.Option(help=doc(FT, "gamma"))] = FT.gamma,
    buffer_size: Annotated[int, typer.Option(help=doc(FT, "buffer_size"))] = FT.buffer_size,
    learning_starts: Annotated[int, typer.Option(help=doc(FT, "learning_starts"))] = FT.learning_starts,
    target_update: Annotated[int, typer.Option(help=doc(FT, "target_update"))] = FT.target_update,
    tau: Annotated[float, typer.Option(help=doc(FT, "tau"))] = FT.tau,
    double: Annotated[bool, typer.Option(help=doc(FT, "double"))] = FT.double,
    eps_start: Annotated[Optional[float], typer.Option(help=doc(FT, "eps_start"))] = None,
    eps_end: Annotated[float, typer.Option(help=doc(FT, "eps_end"))] = FT.eps_end,
    eps_decay: Annotated[float, typer.Option(help=doc(FT, "eps_decay"))] = FT.eps_decay,
    freeze_encoder: Annotated[bool, typer.Option("--freeze-encoder", help=doc(FT, "freeze_encoder"))] = FT.freeze_encoder,
    calibrate_head: Annotated[bool, typer.Option(help=doc(FT, "calibrate_head"))] = FT.calibrate_head,
    dueling: Annotated[bool, typer.Option(help=doc(FT, "dueling"))] = FT.dueling,
    oracle_margin: Annotated[float, typer.Option(help=doc(FT, "oracle_margin"))] = FT.oracle_margin,
    smooth: Annotated[Optional[int], typer.Option(help=doc(FT, "smooth"))] = None,
    corr: Annotated[Optional[Path], typer.Option(help=doc(FT, "corr"))] = None,
    goal: Annotated[Optional[str], typer.Option(help=doc(FT, "goal"))] = None,
    crop_share: Annotated[Optional[float], typer.Option(help=doc(FT, "crop_share"))] = None,
    eval_every: Annotated[int, typer.Option(help=doc(FT, "eval_every"))] = FT.eval_every,
    eval_episodes: Annotated[Optional[int], typer.Option(help=doc(FT, "eval_episodes"))] = None,
    checkpoint_every: Annotated[int, typer.Option(help=doc(FT, "checkpoint_every"))] = FT.checkpoint_every,
    scene: Annotated[Optional[list[str]], typer.Option(help=doc(FT, "scenes"))] = None,
    workers: Annotated[int, typer.Option(help=doc(FT, "workers"))] = FT.workers,
    amp: Annotated[Optional[bool], typer.Option("--amp/--no-amp", help=doc(FT, "amp"))] = None,
    compile: Annotated[bool, typer.Option(help=doc(FT, "compile"))] = FT.compile,
    threads: Annotated[Optional[int], typer.Option(help=doc(FT, "threads"))] = None,
    device: Annotated[str, typer.Option(help=doc(FT, "device"))] = FT.device,
    seed: Annotated[int, typer.Option(help=doc(FT, "seed"))] = FT.seed,
) -> None:
    """Finetune a policy online with DQN in the simulator over the train scenes, from a pretrained perception module (--init) or from scratch (--model lvs). Writes model.safetensors (last), best/ (best --val success, the start included), evals/update-N/ (each evaluated policy), metrics.jsonl, TensorBoard and learning_curve.png. The defaults (dist-delta reward, success bonus, oracle margin) hold the pretrained policy's gains; --reward dist-minimize --success-bonus 0 --oracle-margin 0 is the paper's DQN."""
    cfg = FT(
        out=out, init=init, model=model, steps=steps, val=val, reward=reward, distance=distance, success_bonus=success_bonus,
        collision_penalty=collision_penalty,
        resolution=resolution, batch_size=batch_size, lr=lr, gamma=gamma, buffer_size=buffer_size,
        learning_starts=learning_starts, target_update=target_update, tau=tau, double=double, eps_start=eps_start,
        eps_end=eps_end, eps_decay=eps_decay, freeze_encoder=freeze_encoder, calibrate_head=calibrate_head, dueling=dueling, smooth=smooth, corr=str(corr) if corr else None, goal=goal,
        crop_share=crop_share, oracle_margin=oracle_margin, eval_every=eval_every, eval_episodes=eval_episodes, checkpoint_every=checkpoint_every, scenes=list(scene or []),
        workers=workers, amp=amp, compile=compile, threads=threads, device=device, seed=seed,
    )
    from train.finetune import run

    typer.echo(str(run(cfg)))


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
        typer.Option(help="table1 (perception inputs: give the pretrain or finetune runs), table2 (rewards: give lvs finetune runs trained with different --reward / --distance), table3 (IBVS variants by family, plus any --method), noise (sigma / coverage sweeps of each run given), detector (on an object-goal dataset: each --method with the detector's crop jittered, @box0.05 … @box0.3, and cut, @part0.25 / @part0.5), corr (correspondence estimators against the GT map: dis, sift and each --method corr:CORR_RUN); the paper's figures are printed beside ours."),
    ] = None,
    backend: Annotated[str, typer.Option(help="Where chunks of each method's episodes run: " + BACKEND_HELP)] = "local",
    ray_address: Annotated[Optional[str], typer.Option(help=RAY_ADDRESS_HELP)] = None,
    workers: Annotated[int, typer.Option(help="With --backend ray and no --ray-address: CPUs of the local Ray instance.")] = 2,
    compile: Annotated[bool, typer.Option("--compile", help="Run the servo networks (learned correspondence estimator, pose regressor, clearance check) through torch.compile (TorchInductor; needs a C++ compiler): on a CPU the estimator runs 1.25-1.5x faster (lvs benchmark), its maps equal up to float rounding; the weights are frozen into the graphs, which halves the pose regressors' batch-1 read; compiles once per process (seconds to a minute). Recorded in results.json.")] = False,
) -> None:
    """Score controllers on the same held-out episodes: success overall / short / long / per family with 95% intervals, SPL, final errors, collisions."""
    from eval.runner import EvalConfig, run

    cfg = EvalConfig(dataset=dataset, out=out, methods=list(method), episodes=episodes, seed=seed, overwrite=overwrite,
                     suite=suite, video=video, backend=backend, ray_address=ray_address, workers=workers,
                     compile=compile)
    run(cfg)
    typer.echo((out / "results.md").read_text(), nl=False)


report_app = typer.Typer(help="Summaries of run folders: held-out accuracy of pretrain runs, the learning curves of finetune runs, and the results page (`lvs report page`).",
                         no_args_is_help=True)
app.add_typer(report_app, name="report")


@report_app.command(name="pretrain")
def report_pretrain(
    runs: Annotated[list[Path], typer.Argument(help="lvs pretrain (or finetune) run folders.")],
    dataset: Annotated[Path, typer.Option(help="Held-out dataset to score them on (an `lvs datagen` output).")],
) -> None:
    """Held-out action accuracy of pretrain runs (JSON): plain and mirror-TTA, within one action, and on clear decisions vs. near-ties of the oracle."""
    from eval.report import pretrain_report_json

    typer.echo(pretrain_report_json(dataset, list(runs)), nl=False)


@report_app.command(name="finetune")
def report_finetune(
    runs: Annotated[list[Path], typer.Argument(help="lvs finetune run folders.")],
) -> None:
    """A markdown table of finetune runs: success before, at the best evaluation and at the end, ms per update, and every evaluation."""
    from eval.report import finetune_report

    typer.echo(finetune_report(list(runs)), nl=False)


@report_app.command(name="page")
def report_page(
    paths: Annotated[list[Path], typer.Argument(help="Run folders (lvs pretrain / finetune) and `lvs eval` results folders, all scored on one test dataset.")],
    out: Annotated[Path, typer.Option(help="Folder to write README.md, index.html and assets/ into.")] = Path("report"),
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier report in --out.")] = False,
) -> None:
    """The results page: every evaluation's table with the paper beside ours, runs that differ only in --seed grouped (mean, spread, each seed's Wilson interval), learning curves, plots and videos. Open OUT/index.html in a browser."""
    from eval.page import write

    typer.echo(str(write(list(paths), out, overwrite) / "index.html"))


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
    except Diverged as e:
        print(f"lvs: stopped: {e}", file=sys.stderr)
        sys.exit(3)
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


from lvs.cli.demo import demo  # noqa: E402  (in a module of its own)
from lvs.cli.reproduce import reproduce  # noqa: E402

app.command()(demo)
app.command()(reproduce)

if __name__ == "__main__":
    main()
