"""How the results page (``eval.page``) groups methods that differ only in their training seed:
one row each, with the mean, the spread and each seed's rate, within one evaluation folder or
across the folders that scored the same test episodes."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


def read_json(p: Path) -> dict:
    """A JSON file's object, or {} where it is missing or not JSON."""
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}


@dataclass
class Group:
    """The rows of one evaluation that are one method up to the training seed."""

    label: str
    method: str  # the first seed's method string
    seeds: list = field(default_factory=list)
    summaries: list = field(default_factory=list)


def method_key(method: str) -> tuple[str, str, int | None]:
    """(group key, label, seed) of a method string: a run's identity without its seed, the part of the
    run it names (``best``, ``evals/update-N``) and its ``@`` options; other methods are their own key."""
    path, *opts = method.split("@")
    cfg = read_json(Path(path) / "config.json")
    if "identity" not in cfg:
        return method, method, None
    p = Path(path)
    part = "best" if p.name == "best" else f"evals/{p.name}" if p.parent.name == "evals" else ""
    root = p.parent.parent if part.startswith("evals") else p.parent if part else p
    label = re.sub(r"[-_]?s(eed)?\d+$", "", root.name) + (f"/{part}" if part else "") + "".join(f"@{o}" for o in opts)
    key = json.dumps([cfg.get("kind"), _seedless(p), part, opts], sort_keys=True)
    return key, label, cfg["identity"].get("seed")


def _seedless(run: Path):
    """A run's identity without its seed and with its init run's the same way (a finetune of each
    seed's own pretrain run is the same up to seeds), None values left out; its path if it has none."""
    ident = _without_none(read_json(run / "config.json").get("identity") or {})
    if not ident:
        return str(run)
    ident.pop("seed", None)
    if ident.get("init"):
        ident["init"] = _seedless(Path(ident["init"]))
        ident.pop("init_weights", None)  # each seed's own init's weights (a pose run's --init): its identity stands for them
    return ident


def _without_none(d: dict) -> dict:
    """``d`` without its None values, nested dicts too: a field added later with default None (as
    ``model.corr``) is absent from older runs' identities and must not split their seeds apart."""
    return {k: _without_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}


def group(results: dict) -> list[Group]:
    out: dict[str, Group] = {}
    for name, s in results["methods"].items():
        key, label, seed = method_key(s.get("method", name))
        g = out.setdefault(key, Group(label, s.get("method", name)))
        g.seeds.append(seed)
        g.summaries.append(s)
    return list(out.values())


def aggregate(g: Group, key: str = "success_rate") -> dict:
    v = np.array([s[key] for s in g.summaries], float)
    ok = v[np.isfinite(v)] if np.isfinite(v).any() else np.array([np.nan])
    return {"mean": float(ok.mean()), "sd": float(ok.std(ddof=1)) if ok.size > 1 else 0.0,
            "min": float(ok.min()), "max": float(ok.max()), "n": int(len(v))}


def across(scored: list[tuple[Path, dict]]) -> dict | None:
    """One evaluation of every scored evaluation's methods (the first folder's row where two hold the
    same method), when some method's seeds were scored in different folders on the same episodes
    (``classify`` has checked the dataset); None when that changes no group."""
    evals = [(p, r) for p, r in scored if r.get("suite") != "corr"]
    if len(evals) < 2 or len({(r["episodes"], r.get("seed")) for _, r in evals}) != 1:
        return None
    methods, origin = {}, {}
    for p, r in evals:
        for name, s in r["methods"].items():
            m = s.get("method", name)
            if m not in methods:
                methods[m], origin[m] = {**s, "method": m}, p.name
    merged = {"methods": methods, "suite": None}
    spans = any(len({origin[s["method"]] for s in g.summaries}) > 1 for g in group(merged))
    return merged if spans else None
