"""Suites that reproduce the paper's comparisons, with the paper's figures beside ours.

- ``table1``: perception inputs (the given pretrain runs: locomotion, siamese, lvs, lvs@smooth5);
- ``table2``: rewards and distances (the given ``lvs finetune`` runs, labelled by their own
  ``--reward`` / ``--distance``);
- ``table3``: IBVS variants by scene family (plus the given lvs run, the paper's last row);
- ``noise``: offset-noise sigma and coverage sweeps of each given lvs run, smoothed as in the paper
  (the figure shows their mean, each run faintly);
- ``detector``: on object goals, the crop from an imperfect detector (jittered and rescaled boxes,
  partial detections) for each given method (the figure shows each method's mean over seeds);
- ``corr``: correspondence estimated from RGB alone (DIS, SIFT, each ``corr:RUN``) against the GT
  map, on the dataset's frames (``eval.corrsuite``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lvs.errors import UserError

SUITES = ("table1", "table2", "table3", "noise", "detector", "corr")

PAPER_TABLE1 = {  # success short / long
    "locomotion": (26.5, 18.2),
    "siamese": (14.3, 28.8),
    "lvs": (85.7, 80.3),
    "lvs@smooth5": (90.9, 86.9),
}
PAPER_TABLE2 = {  # success overall, by (reward, distance)
    ("dist-minimize", "polar"): 83.5,
    ("progress", "polar"): 73.2,
    ("progress", "pose"): 54.9,
}
PAPER_TABLE3 = {  # textured / non-textured / corridor
    "ibvs-gt4-gtdepth": ("GtCorr + GtDepth", (80.4, 72.2, 80.4)),
    "ibvs-orb-gtdepth": ("LearnedCorr + GtDepth (ORB stands in)", (40.0, 23.2, 32.9)),
    "ibvs-sift-gtdepth": ("SIFT + GtDepth", (41.3, 18.5, 24.7)),
    "ibvs-gt4-noisydepth": ("GtCorr + noisyDepth", (52.0, 42.5, 46.8)),
    "ibvs-gt4-constdepth": ("GtCorr + constantDepth", (57.0, 56.2, 48.3)),
    "ibvs-gt4-nodepth": ("GtCorr + noDepth", (32.8, 29.9, 28.2)),
    "lvs": ("LVS (GtDenseCorr + noDepth)", (87.6, 88.8, 84.8)),
}
NOISE_SIGMAS = (0, 4, 8, 16, 32)
NOISE_COVERAGES = (0.9, 0.8, 0.7, 0.6, 0.5)
PAPER_SIGMA = (87.6, 86.6, 82.3, 79.9, 80.2)
PAPER_COVERAGE = (86.5, 86.4, 85.1, 80.6, 77.0)
DETECTOR_BOX = (0, 0.05, 0.1, 0.2, 0.3)  # sigma of the crop's shift and log-scale, of its size
DETECTOR_PART = (0.25, 0.5)  # share of the crop cut off one side


def seed_group(name: str) -> str:
    """A run folder's or method's name without its seed folder's ``-sK`` (a plot's grouping by name;
    the page's tables group by the runs' configs instead)."""
    return re.sub(r"-s\d+(?=/|$|@)", "", name)


def _runs(methods: list[str]) -> list[str]:
    return [m for m in methods if m != "oracle" and not m.startswith("ibvs")]


def expand(suite: str, methods: list[str]) -> list[str]:
    """The methods a suite evaluates, given the user's ``--method`` list."""
    if suite not in SUITES:
        raise UserError(f"unknown --suite {suite!r}; use one of {', '.join(SUITES)}")
    if suite == "corr":
        from eval.corrsuite import check_methods

        return check_methods(methods)
    runs = _runs(methods)
    if suite == "detector":  # every controller that reads the crop (the oracle drives to the true pose)
        ms = [m for m in methods if m != "oracle"]
        if not ms:
            raise UserError("--suite detector needs --method RUN or an IBVS variant (the oracle does not read the crop)")
        return [m + (f"@box{b:g}" if b else "") for m in dict.fromkeys(ms) for b in DETECTOR_BOX] \
            + [f"{m}@part{q:g}" for m in dict.fromkeys(ms) for q in DETECTOR_PART]
    if suite == "table3":
        return list(dict.fromkeys(["oracle", *[k for k in PAPER_TABLE3 if k != "lvs"], *methods]))
    if not runs:
        raise UserError(f"--suite {suite} needs at least one lvs pretrain run as --method RUN")
    if suite == "table2":
        for r in runs:
            if _reward_of(r) is None:
                raise UserError(f"--suite table2 compares lvs finetune runs; {r} is not one (no --reward in its config.json)")
        return list(dict.fromkeys(methods))
    if suite == "table1":
        out = list(methods)
        for r in runs:
            if "@" not in r and _model_of(r) == "lvs":  # smoothing applies to correspondence maps only
                out.append(f"{r}@smooth5")
        return list(dict.fromkeys(out))
    out = []
    for base in dict.fromkeys(r.split("@")[0] for r in runs):  # each run's sweep (seeds are grouped by the report)
        out += [f"{base}@sigma{s}@smooth5" if s else f"{base}@smooth5" for s in NOISE_SIGMAS]
        out += [f"{base}@coverage{c}@smooth5" for c in NOISE_COVERAGES]
    return list(dict.fromkeys(out))


def _model_of(method: str) -> str | None:
    import json

    try:
        return json.loads((Path(method.split("@")[0]) / "config.json").read_text())["model"]["name"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _reward_of(method: str) -> tuple[str, str] | None:
    """(reward, distance) of an ``lvs finetune`` run, from its config.json."""
    import json

    try:
        ident = json.loads((Path(method.split("@")[0]) / "config.json").read_text())["identity"]
        return ident["reward"], ident["distance"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _pct(x) -> str:
    return "–" if x != x else f"{100 * x:.1f}"


def paper_reference(suite: str | None, method: str | None, summary: dict | None) -> tuple[list[str], list[str]]:
    """The paper's columns for ``suite`` and their values for one method (``method`` None: the
    columns only): Table I short / long by input, Table II overall by reward, Table III by family,
    the noise figure by corruption."""
    cols = {"table1": ["short", "long"], "table2": ["overall"], "table3": ["textured", "non-textured", "corridor"],
            "noise": ["success"]}.get(suite or "", [])
    if method is None:
        return cols, []
    blank = ["–"] * len(cols)
    if suite == "table1":
        key = (summary or {}).get("model", "") + ("@smooth5" if "@smooth" in method else "")
        return cols, [str(v) for v in PAPER_TABLE1.get(key, blank)]
    if suite == "table2":
        return cols, [str(PAPER_TABLE2.get(_reward_of(method), "–"))]
    if suite == "table3":
        ref = PAPER_TABLE3.get(method) or (PAPER_TABLE3["lvs"] if (summary or {}).get("model") == "lvs" else None)
        return cols, [str(v) for v in ref[1]] if ref else blank
    if suite == "noise":
        m = re.search(r"@sigma(\d+)", method)
        c = re.search(r"@coverage([0-9.]+)", method)
        if m and int(m.group(1)) in NOISE_SIGMAS:
            return cols, [str(PAPER_SIGMA[NOISE_SIGMAS.index(int(m.group(1)))])]
        if c and float(c.group(1)) in NOISE_COVERAGES:
            return cols, [str(PAPER_COVERAGE[NOISE_COVERAGES.index(float(c.group(1)))])]
        return cols, [str(PAPER_SIGMA[0])] if "@smooth5" in method else blank
    return cols, blank


def report(suite: str, results: dict, names: dict[str, str], out: Path) -> str:
    """A markdown table (and for ``noise`` a PNG) with the paper's numbers beside ours.
    ``names`` maps each method string to its results key."""
    meth = results["methods"]
    lines: list[str] = []
    if suite == "table1":
        lines += ["| input (model) | ours short | ours long | ours overall | paper short | paper long |", "|---|---|---|---|---|---|"]
        for m, key in names.items():
            if m.startswith("ibvs") or m == "oracle":
                continue
            model = meth[key].get("model", "")
            paper_key = model + ("@smooth5" if "@smooth" in m else "")
            p = PAPER_TABLE1.get(paper_key, ("–", "–"))
            r = meth[key]
            lines.append(f"| {key} ({model}) | {_pct(r['success_rate_short'])} | {_pct(r['success_rate_long'])} | "
                         f"{_pct(r['success_rate'])} | {p[0]} | {p[1]} |")
    elif suite == "table2":
        lines += ["| reward + distance | run | ours overall | ours short | ours long | paper overall |", "|---|---|---|---|---|---|"]
        for m, key in names.items():
            rd = _reward_of(m)
            if rd is None:
                continue
            r = meth[key]
            label = {"dist-minimize": "DistMinimize", "dist-delta": "DistDelta", "progress": "Progress"}.get(rd[0], rd[0]) \
                + " + " + {"polar": "d_polar", "pose": "d_pose"}.get(rd[1], rd[1])
            lines.append(f"| {label} | `{key}` | {_pct(r['success_rate'])} | {_pct(r['success_rate_short'])} | "
                         f"{_pct(r['success_rate_long'])} | {PAPER_TABLE2.get(rd, '–')} |")
    elif suite == "table3":
        fams = ("textured", "nontextured", "corridor")
        lines += ["| method | ours textured | ours non-textured | ours corridor | ours overall | collisions | paper textured | paper non-textured | paper corridor |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for m, key in names.items():
            r = meth[key]
            label, paper = PAPER_TABLE3.get(m, (None, None))
            if label is None and r.get("model") == "lvs":
                label, paper = PAPER_TABLE3["lvs"]
            by = r["success_rate_by_family"]
            ours = [_pct(by[f]["rate"]) if f in by else "–" for f in fams]
            paper = paper or ("–", "–", "–")
            lines.append(f"| {label or key} (`{key}`) | " + " | ".join(ours) + f" | {_pct(r['success_rate'])} | {r['collisions']} / {r['episodes']} | "
                         + " | ".join(map(str, paper)) + " |")
    elif suite == "detector":
        lines += _detector_report(meth, names, out)
    else:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys, n = list(names.values()), len(NOISE_SIGMAS) + len(NOISE_COVERAGES)
        per_run = [[meth[k]["success_rate"] for k in keys[i : i + n]] for i in range(0, len(keys), n)]  # one sweep per run
        mean = np.mean(per_run, 0)
        sig, cov = mean[: len(NOISE_SIGMAS)], mean[len(NOISE_SIGMAS) :]
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
        for sweep in per_run if len(per_run) > 1 else []:
            ax[0].plot(NOISE_SIGMAS, [100 * v for v in sweep[: len(NOISE_SIGMAS)]], "-", color="C0", alpha=0.3)
            ax[1].plot(NOISE_COVERAGES, [100 * v for v in sweep[len(NOISE_SIGMAS) :]], "-", color="C0", alpha=0.3)
        label = f"ours (mean of {len(per_run)} runs)" if len(per_run) > 1 else "ours"
        ax[0].plot(NOISE_SIGMAS, [100 * s for s in sig], "o-", color="C0", label=label)
        ax[0].plot(NOISE_SIGMAS, PAPER_SIGMA, "s--", color="C1", label="paper")
        ax[0].set_xlabel("offset noise sigma [px at the evaluated resolution]")
        ax[1].plot(NOISE_COVERAGES, [100 * c for c in cov], "o-", color="C0", label=label)
        ax[1].plot(NOISE_COVERAGES, PAPER_COVERAGE, "s--", color="C1", label="paper")
        ax[1].set_xlabel("coverage")
        ax[1].invert_xaxis()
        for a in ax:
            a.set_ylabel("success [%]")
            a.set_ylim(0, 100)
            a.legend()
        fig.tight_layout()
        fig.savefig(out / "noise.png", dpi=90)
        plt.close(fig)
        lines += ["| corruption | ours | paper |", "|---|---|---|"]
        for s, v, p in zip(NOISE_SIGMAS, sig, PAPER_SIGMA):
            lines.append(f"| sigma {s} px | {_pct(v)} | {p} |")
        for c, v, p in zip(NOISE_COVERAGES, cov, PAPER_COVERAGE):
            lines.append(f"| coverage {c} | {_pct(v)} | {p} |")
    text = "\n".join(lines) + "\n"
    (out / f"{suite}.md").write_text(text)
    return text


def _detector_report(meth: dict, names: dict[str, str], out: Path) -> list[str]:
    """Object reached against the detector's box noise and partial detections, one line per method
    (runs that differ only in the seed folder, ``…-sK/``, are averaged); ``detector.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.methods import detector_of

    rows: dict[str, dict] = {}  # method (seeds merged) -> detector setting -> object reached of each seed
    for m, key in names.items():
        base, det = detector_of(m)
        label = seed_group(base)
        rows.setdefault(label, {}).setdefault(det, []).append(meth[key].get("object_success_rate", float("nan")))
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    lines = ["| method | seeds | " + " | ".join(f"box σ {b:g}" for b in DETECTOR_BOX) + " | "
             + " | ".join(f"part {q:g}" for q in DETECTOR_PART) + " |", "|---|---|" + "---|" * (len(DETECTOR_BOX) + len(DETECTOR_PART))]
    for i, (label, by) in enumerate(rows.items()):
        mean = lambda d: float(np.mean(by.get(d, [float("nan")])))
        box = [mean((b, 0.0)) for b in DETECTOR_BOX]
        part = [mean((0.0, 0.0))] + [mean((0.0, q)) for q in DETECTOR_PART]
        ax[0].plot(DETECTOR_BOX, [100 * v for v in box], "o-", color=f"C{i % 10}", label=label.split("/")[-2] if "/" in label else label)
        ax[1].plot((0, *DETECTOR_PART), [100 * v for v in part], "o-", color=f"C{i % 10}")
        lines.append(f"| {label} | {len(by.get((0.0, 0.0), []))} | " + " | ".join(_pct(v) for v in box) + " | "
                     + " | ".join(_pct(v) for v in part[1:]) + " |")
    ax[0].set_xlabel("detector box noise σ [of the crop's size]")
    ax[1].set_xlabel("partial detection: share of the crop cut off one side")
    ax[0].set_ylabel("object reached [%]")
    ax[0].set_ylim(0, 100)
    ax[0].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "detector.png", dpi=90)
    plt.close(fig)
    return lines
