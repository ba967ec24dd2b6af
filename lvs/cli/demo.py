"""``lvs demo``: the whole pipeline at a small scale, in one process. Each stage restores any
process-wide state it changes, so the later stages keep their progress bars."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

def demo(
    out: Annotated[Path, typer.Option(help="Folder for everything the demo writes.")] = Path("out/demo"),
    demo_finetune_steps: Annotated[int, typer.Option("--finetune-steps", help="DQN updates of the demo's finetune (700 keeps a cold demo near 15 min on a 2-core AVX2 CPU).")] = 700,
) -> None:
    """Run the pipeline at a small scale: scene previews, train / val / test datasets, a pretrained lvs policy, its DQN finetune (best/ chosen on val), the servo from RGB alone (the shipped correspondence estimator models/corr-128 against DIS and SIFT, and the policies, IBVS, PBVS and the shipped pose regressors models/pose-128-ft4-s0/s1/s2 driven by the map of models/corr-128-ft4, and as the chosen servo by that of models/corr-128-ft5), an evaluation against the oracle and IBVS on the held-out test episodes (with videos), and object-crop goals. Rerunning reuses the datasets and resumes the runs."""
    from lvs.preview import preview as run_preview
    from lvs.scenes import FAMILIES, scene_id

    from datagen.generate import DatagenConfig, run as run_datagen
    from eval.runner import EvalConfig, markdown_table, run as run_eval
    from train.configs import FinetuneConfig, PretrainConfig
    from train.finetune import run as run_finetune
    from train.pretrain import run as run_pretrain
    from train.rundir import read_metrics

    typer.echo("[demo] scene previews")
    for path in run_preview([scene_id(f, 0) for f in FAMILIES], out / "preview"):
        typer.echo(f"  {path}")
    sets = {}
    for split, n in (("train", 60), ("val", 24), ("test", 24)):
        typer.echo(f"[demo] datagen {split}: {n} episodes at 128x128")
        ds = sets[split] = out / f"{split}-128"
        if (ds / "meta" / "lvs.json").exists():
            typer.echo(f"  {ds} (already there)")
            continue
        run_datagen(DatagenConfig(out=ds, split=split, episodes=n, seed=0, workers=2, shard_size=10))
        typer.echo(f"  {ds} (card: {ds / 'README.md'})")
    run_dir = out / "pretrain-lvs"
    typer.echo("[demo] pretrain lvs (perception module on the correspondence map), 400 steps")
    run_pretrain(PretrainConfig(dataset=sets["train"], val=sets["val"], out=run_dir, steps=400,
                                eval_every=100, checkpoint_every=100))
    val = [r for r in read_metrics(run_dir) if "val_accuracy" in r]
    typer.echo(f"  action accuracy on the val scenes {val[-1]['val_accuracy']:.1%}")
    ft_dir = out / "finetune-lvs"
    typer.echo(f"[demo] finetune lvs online with DQN from the pretrained run, {demo_finetune_steps} updates")
    run_finetune(FinetuneConfig(out=ft_dir, init=run_dir, steps=demo_finetune_steps, val=sets["val"],
                                eval_every=max(demo_finetune_steps // 3, 1), checkpoint_every=max(demo_finetune_steps // 3, 1),
                                learning_starts=500, buffer_size=10000))
    evs = [r for r in read_metrics(ft_dir) if "eval_success_rate" in r]
    typer.echo(f"  val success {evs[0]['eval_success_rate']:.1%} before, {evs[-1]['eval_success_rate']:.1%} after "
               f"(learning curve: {ft_dir / 'learning_curve.png'})")
    corr = Path(__file__).resolve().parents[2] / "models" / "corr-128"
    typer.echo(f"[demo] servo from RGB alone: the correspondence estimator {corr.name} (models/; trained by "
               "`lvs pretrain --model corr`, README) against DIS and SIFT on the test frames")
    cres = run_eval(EvalConfig(dataset=sets["test"], out=out / "eval-corr", methods=[f"corr:{corr}"], suite="corr", overwrite=True,
                               episodes=8))  # the frames of 8 episodes: enough to tell the methods apart here
    from eval.corrsuite import markdown

    typer.echo(markdown(cres), nl=False)
    typer.echo("[demo] eval on the held-out test episodes (the @corr, pbvs-corr and pose-128-ft4 rows see RGB only: the estimator's map, no depth; "
               "pbvs-corr steers by the planar essential matrix of the estimated matches, pose-128-ft4-s0 by a pose regressor trained on them; "
               "the last row, the val choice for the images-only servo, averages 3 such regressors on the grown estimator corr-128-ft5's map, reads each pair also mirrored (@mirror), "
               "steers by its odometry toward where it last placed the goal when the goal leaves the view (and, once there without finding it, turns one circle looking for it before following its reading again), "
               "and lets a learned clearance check veto actions that would drive into a wall)")
    res = run_eval(EvalConfig(dataset=sets["test"], out=out / "eval",
                              methods=["oracle", "ibvs", f"ibvs-corr:{corr}-gtdepth", str(run_dir), str(ft_dir),
                                       f"{ft_dir}/best", f"{ft_dir}@corr:{corr}",
                                       f"pbvs-corr:{corr}-ft2@kbeta-0.1@thr0.5",  # depth-free PBVS on the estimate; estimator, K_beta and threshold chosen on val (README)
                                       str(corr.parent / "pose-128-ft4-s0"),  # a learned pose regressor on corr-128-ft4's map (lvs pretrain --model pose, seed 0; README)
                                       # its 3 seeds as one ensemble on mirrored pairs that steers by its odometry where the goal has left
                                       # the view and looks around a spent placement, guarded by the learned clearance check, reading
                                       # the grown estimator corr-128-ft5 (the val choices of sessions 33-46; README "Where it stands")
                                       "+".join(str(corr.parent / f"pose-128-ft4-s{k}") for k in range(3))
                                       + f"@corr:{corr.parent / 'corr-128-ft5'}@mirror@keep0.2@reach0.2@search8@safe:{corr.parent / 'clearance-128'}@clear0.4"],
                              overwrite=True, video=2))
    typer.echo(markdown_table(res), nl=False)
    typer.echo(f"[demo] figures: {out / 'eval' / 'success.png'}, {out / 'eval' / 'trajectories.png'}; videos: {out / 'eval' / 'videos'}")
    typer.echo("[demo] object goals: the target is a furniture piece's crop (the goal view black outside its box; README), "
               "8 test episodes on a textured scene; the policy was trained on view goals only (@unloop: on a view it saw "
               "before, it takes its best action not yet taken there; @align: where it sees the target at the crop's size but "
               "off its place, it rotates in place to put it there)")
    obj = out / "test-object-128"
    if not (obj / "meta" / "lvs.json").exists():
        run_datagen(DatagenConfig(out=obj, split="test", episodes=8, seed=0, workers=1, goal="object", scenes=[scene_id("textured", 1000)]))
    ores = run_eval(EvalConfig(dataset=obj, out=out / "eval-object", methods=["oracle", str(ft_dir), f"{ft_dir}@unloop", f"{ft_dir}@align@unloop"], overwrite=True,
                              video=1))
    typer.echo(markdown_table(ores), nl=False)
    typer.echo(f"  video: {out / 'eval-object' / 'videos'} (another test set, so not on the page below: a page reports one test set)")
    from eval.page import write as write_page

    page = write_page([out / "eval", out / "eval-corr", run_dir, ft_dir], out / "report", overwrite=True)
    typer.echo(f"[demo] results page (open in a browser): {page / 'index.html'}")
