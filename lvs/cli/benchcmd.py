"""``lvs benchmark``: the figures of the README's Benchmarks section, as JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer


def benchmark(
    seconds: Annotated[float, typer.Option(help="Seconds spent on each timed figure.")] = 2.0,
    datagen_episodes: Annotated[
        int, typer.Option(help="Episodes of the one-worker datagen run (twice as many with 2 workers); 0 skips it.")
    ] = 16,
    out: Annotated[Optional[Path], typer.Option(help="Also write the JSON to this file.")] = None,
    eval_episodes: Annotated[
        int, typer.Option(help="--backend ray: test episodes of the 10-method eval table (300 is the test split's size).")
    ] = 60,
    eval_dataset: Annotated[
        Optional[Path], typer.Option(help="--backend ray: the eval table's test dataset (default: one generated here).")
    ] = None,
    backend: Annotated[str, typer.Option(help="local: the figures above. ray: only the backends' scaling (needs the extra): datagen frames/s of the local pool beside Ray with 1 and 2 workers, and a 10-method eval table in one process beside Ray with 2 workers.")] = "local",
) -> None:
    from lvs.bench import bench_env, bench_world

    if backend == "ray":
        from datagen.bench import bench_datagen_backends
        from eval.bench import bench_eval_backends
        from lvs.backend import check_backend

        check_backend("ray", None)
        from lvs.errors import UserError

        if eval_episodes < 1:
            raise UserError(f"--eval-episodes must be positive, got {eval_episodes}")
        if eval_dataset is not None:
            from lvs.dataset import load_episodes

            if len(load_episodes(eval_dataset, what="--eval-dataset").episodes) < eval_episodes:  # before any work
                raise UserError(f"--eval-dataset {eval_dataset} has fewer than {eval_episodes} episodes; lower --eval-episodes")
        res = {"ray_datagen": bench_datagen_backends(episodes=datagen_episodes) if datagen_episodes else None,
               "ray_eval": bench_eval_backends(episodes=eval_episodes, dataset=eval_dataset)}
        typer.echo(json.dumps(res, indent=2))
        if out is not None:
            out.write_text(json.dumps(res, indent=2) + "\n")
        return
    res = {"world": bench_world(seconds=seconds), "env": bench_env(seconds=max(seconds, 3.0))}
    if datagen_episodes > 0:
        from datagen.bench import bench_datagen
        from train.bench import bench_pretrain

        # the pretrain loader is measured on the benchmark's own freshly generated dataset
        res["datagen"], res["pretrain"] = bench_datagen(episodes=datagen_episodes, then=lambda d: bench_pretrain(d))
    else:
        from train.bench import bench_pretrain

        res["pretrain"] = bench_pretrain(None)
    from train.bench import bench_corr, bench_finetune

    res["finetune"] = bench_finetune(seconds=max(seconds, 3.0))
    res["corr"] = bench_corr(seconds=max(seconds, 3.0))
    from eval.pbvs import bench_pbvs

    res["pbvs"] = bench_pbvs()
    text = json.dumps(res, indent=2)
    typer.echo(text)
    if out is not None:
        out.write_text(text + "\n")
