"""Run folders, shared by pretrain and finetune (CONTRACTS §4).

A run folder holds ``config.json`` (its kind, the settings that define it, the model config),
``model.safetensors`` (the latest weights), ``metrics.jsonl`` + ``tb/`` (the same rows, for
TensorBoard) and ``checkpoints/PREFIX-NNNNNNN/`` (every tensor the job needs to resume, the
optimizer state and a ``state.json`` of counters). Everything is written under a temporary name and
renamed, so a killed run leaves either the old or the new file, never half of one; nothing is
pickled. Rerunning the same command resumes from the latest checkpoint, and the metrics rows a
killed run wrote after it are dropped, so the log has each step once.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from lvs.errors import UserError


def write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def write_tensors(tensors: dict, path: Path, metadata: dict | None = None) -> None:
    """A dict of tensors as safetensors, atomically."""
    from safetensors.torch import save_file

    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def read_tensors(path: Path, device: str = "cpu") -> dict:
    """The one loader of weight files: a missing or corrupt file is a UserError naming it."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} is missing; the run is incomplete (rerun its command to finish it)")
    try:
        return load_file(str(path), device=device)
    except Exception as e:
        raise UserError(f"{path} is corrupt ({type(e).__name__}); rerun the job that wrote it, or use another run") from None


def save_optimizer(optimizer, path: Path) -> None:
    """Optimizer state as safetensors (tensors) + its param groups as JSON metadata - no pickle."""
    sd = optimizer.state_dict()
    tensors = {f"{pid}.{k}": v for pid, st in sd["state"].items() for k, v in st.items()}
    write_tensors(tensors, path, metadata={"param_groups": json.dumps(sd["param_groups"])})


def load_optimizer(optimizer, path: Path) -> None:
    from safetensors import safe_open

    state: dict = {}
    with safe_open(str(path), framework="pt") as f:
        groups = json.loads(f.metadata()["param_groups"])
        for g in groups:  # JSON has no tuples
            if isinstance(g.get("betas"), list):
                g["betas"] = tuple(g["betas"])
        for key in f.keys():
            pid, name = key.split(".", 1)
            state.setdefault(int(pid), {})[name] = f.get_tensor(key)
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def read_run_config(run: Path, what: str) -> dict:
    """``config.json`` of a run folder, or a UserError naming ``what`` (the option) and the folder."""
    run = Path(run)
    if not run.exists():
        raise UserError(f"{what} {run} does not exist; give an `lvs pretrain` (or `lvs finetune`) run directory")
    try:
        return json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{what} {run} is not a run directory (no readable config.json); give an `lvs pretrain` run") from None


def _settled(d):
    """An identity without its unset (None) options, recursively: an option added to lvs later,
    unset, still matches a run written before it existed, so that run resumes."""
    if isinstance(d, dict):
        return {k: _settled(v) for k, v in d.items() if v is not None}
    return d


def prepare_run_dir(run: Path, kind: str, identity: dict, label: str) -> bool:
    """Create the run folder, or check that it holds a run of ``kind`` with the same ``identity``
    (the options that define the run). Returns True when resuming. Never touches other files."""
    if run.exists() and not run.is_dir():
        raise UserError(f"--out {run} is a file; give a folder for the run")
    if run.is_dir() and any(run.iterdir()):
        try:
            old = json.loads((run / "config.json").read_text())
        except (OSError, ValueError):
            raise UserError(f"--out {run} holds other files (no lvs run config.json); choose a new folder") from None
        if old.get("kind") != kind:
            raise UserError(f"--out {run} holds a run of another kind ({old.get('kind')!r}); choose a new folder")
        if _settled(old.get("identity")) != _settled(identity):
            was = old.get("identity") or {}
            diff = ", ".join(f"--{k.replace('_', '-')} {was.get(k)} there, {identity.get(k)} now"
                             for k in sorted(set(was) | set(identity)) if was.get(k) != identity.get(k))
            raise UserError(f"--out {run} holds a {label} run with other settings ({diff}); rerun with the same options "
                            "to resume, or choose a new --out")
        return True
    run.mkdir(parents=True, exist_ok=True)
    return False


class Checkpoints:
    """``checkpoints/{prefix}-NNNNNNN/`` of a run: the policy (``model.safetensors`` + ``config.json``,
    loadable as any policy), further tensor files by name, the optimizer and ``state.json``."""

    def __init__(self, run: Path, prefix: str, keep: int = 2, top_level: bool = True):
        self.run, self.prefix, self.keep, self.top_level = Path(run), prefix, keep, top_level
        self.dir = self.run / "checkpoints"

    def latest(self) -> Path | None:
        ck = sorted(self.dir.glob(f"{self.prefix}-*[0-9]")) if self.dir.exists() else []
        return ck[-1] if ck else None

    def save(self, step: int, model, optimizer, state: dict, config: dict, tensors: dict | None = None) -> Path:
        """Write the checkpoint of ``step`` under a temporary name, rename it, then refresh the run's
        top-level ``model.safetensors`` and ``config.json`` (unless ``top_level`` is False: a run whose
        top level holds only finished work); keep the newest ``keep``."""
        from train.models import save_model

        final = self.dir / f"{self.prefix}-{step:07d}"
        tmp = final.with_name(final.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        save_model(model, tmp, config)
        for name, t in (tensors or {}).items():
            write_tensors(t, tmp / f"{name}.safetensors")
        save_optimizer(optimizer, tmp / "optimizer.safetensors")
        write_json_atomic(tmp / "state.json", state)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        if self.top_level:
            save_model(model, self.run, config)
        for old in sorted(self.dir.glob(f"{self.prefix}-*[0-9]"))[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def load(self, ckpt: Path, optimizer, modules: dict) -> dict:
        """Load ``modules`` (file name -> module; ``model`` is the policy) and the optimizer from
        ``ckpt``; returns its ``state.json``. A damaged checkpoint is a UserError."""
        try:
            for name, module in modules.items():
                module.load_state_dict(read_tensors(ckpt / f"{name}.safetensors"))
            load_optimizer(optimizer, ckpt / "optimizer.safetensors")
            return json.loads((ckpt / "state.json").read_text())
        except Exception as e:
            raise UserError(f"checkpoint {ckpt} is corrupt ({type(e).__name__}); delete it to resume from the one before, or use a new --out") from None


class MetricsLog:
    """``metrics.jsonl`` (one JSON object per row) and the same scalars in TensorBoard (``tb/``),
    indexed by ``key`` (``step`` or ``updates``). Opened at ``resume_at`` (the loaded checkpoint's
    step, or None for a fresh start), it first drops the rows a killed run wrote after that step."""

    def __init__(self, run: Path, key: str, resume_at: int | None):
        from torch.utils.tensorboard import SummaryWriter

        self.key = key
        path = Path(run) / "metrics.jsonl"
        if path.exists():
            rows = path.read_text().splitlines()
            keep = [r for r in rows if resume_at is not None and r.strip() and json.loads(r).get(key, 0) <= resume_at]
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(r + "\n" for r in keep))
            os.replace(tmp, path)
        self.file = open(path, "a")
        self.tb = SummaryWriter(str(Path(run) / "tb"))

    def __call__(self, row: dict) -> None:
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()
        for k, v in row.items():
            if k not in (self.key, "env_steps") and isinstance(v, (int, float)) and not isinstance(v, bool):
                self.tb.add_scalar(k, v, row[self.key])

    def close(self) -> None:
        self.file.close()
        self.tb.close()


def read_metrics(run: Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl``."""
    path = Path(run) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
