"""Average the weights of a finetune run's val snapshots (SWA over one run; BatchNorm running
statistics are averaged too, the batch counters taken from the last) into a run folder ``lvs eval``
takes as a method. Tried on val for the object-goal recipe and not chosen (docs/object-goals-history.md).

    .venv/bin/python scripts/average_snapshots.py RUN FIRST LAST OUT

averages ``RUN/evals/update-NNNNNNN`` for every snapshot with FIRST <= updates <= LAST."""

import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def main(run: str, first: int, last: int, out: str) -> None:
    snaps = sorted(p for p in Path(run, "evals").glob("update-*") if first <= int(p.name[7:]) <= last)
    if not snaps:
        sys.exit(f"no snapshot of {run}/evals between updates {first} and {last}")
    sds = [load_file(p / "model.safetensors") for p in snaps]
    avg = {k: torch.stack([sd[k] for sd in sds]).mean(0) if v.dtype.is_floating_point else sds[-1][k] for k, v in sds[0].items()}
    Path(out).mkdir(parents=True, exist_ok=True)
    save_file(avg, Path(out) / "model.safetensors")
    shutil.copy(snaps[-1] / "config.json", Path(out) / "config.json")
    print(f"{out}: the mean of {len(snaps)} snapshots, updates {snaps[0].name[7:]} ... {snaps[-1].name[7:]}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
