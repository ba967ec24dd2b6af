"""``lvs report page``: one results page from run folders and ``lvs eval`` results folders.

It writes ``OUT/README.md`` and a static ``OUT/index.html`` (open the file; no server), with the
pictures and videos copied under ``OUT/assets/``:

- for every evaluation folder, its table with the paper's numbers beside ours (``eval.suites``),
  methods that differ only in their training ``--seed`` grouped into one row: the mean success, the
  spread across seeds and each seed's rate with its 95% Wilson interval; then its plots and videos;
  first, where some method's seeds were scored in different folders on the same episodes, one table
  of every scored method with those seeds grouped (:func:`across`);
- the training runs (pretrain, finetune, pose regressor and correspondence estimator runs): what
  chose their checkpoints (the ``--val`` split) and their learning curves,
  with the test success of the evaluated snapshots (``evals/update-N/``) where an evaluation holds them.

Evaluations on a val (or train) split are shown after the scores, each marked as what chose a
test-time option or a variant, never as a score. Every input is checked before anything is written:
a folder that is neither a run nor an evaluation, or evaluations of different *test* datasets, stop
with one line (exit 2).
"""

from __future__ import annotations

import html
import json
import os
import shutil
from pathlib import Path

from eval.pageplots import corr_plot, curves_plot, pretrain_plot
from eval.seeds import Group, across, aggregate, group, read_json
from lvs.errors import UserError
from lvs.metrics import chosen_success

RUN_KINDS = ("lvs-pretrain", "lvs-finetune", "lvs-pose", "lvs-corr")
SUITE_TITLES = {"table1": "Table I: perception inputs", "table2": "Table II: rewards and distances",
                "table3": "Table III: IBVS variants by scene family", "noise": "Noise figure: offset noise and coverage",
                "detector": "Object goals from an imperfect detector", "corr": "Correspondence from RGB alone (against the GT map)"}


def classify(paths: list[Path]) -> tuple[list, list, list]:
    """(runs, scored, chosen): each path's config.json or results.json, the evaluations split into scores (a test split)
    and choices (a val or train split); a UserError for anything else."""
    runs, evals = [], []
    for p in map(Path, paths):
        if (p / "results.json").is_file():
            try:
                evals.append((p, json.loads((p / "results.json").read_text())))
            except ValueError:
                raise UserError(f"{p}/results.json is not valid JSON; rerun `lvs eval --out {p} --overwrite`") from None
        elif (cfg := read_json(p / "config.json")).get("kind") in RUN_KINDS:
            runs.append((p, cfg))
        else:
            raise UserError(f"{p} is neither a run folder (config.json of lvs pretrain/finetune, a pose regressor or a correspondence estimator) nor an `lvs eval` "
                            "results folder (results.json); give only such folders")
    scored = [(p, r) for p, r in evals if _scored(r)]
    chosen = [(p, r) for p, r in evals if not _scored(r)]
    ids = {(r.get("dataset_id") or r["dataset"]) for _, r in scored}
    if len(ids) > 1:
        names = ", ".join(f"{p} ({r['dataset']})" for p, r in scored)
        raise UserError(f"the evaluations were run on different test datasets ({names}); "
                        "report one test dataset at a time (rerun `lvs eval` on the same --dataset)")
    return runs, scored, chosen


def _scored(results: dict) -> bool:
    """Whether an evaluation is a score (a test split); a val or train one chose or diagnosed."""
    return results.get("split", "test") == "test"


def val_of(cfg: dict) -> tuple[str, str] | None:
    """(name, split) of the dataset that chose a run's checkpoints, or None (no --val)."""
    val = cfg.get("identity", {}).get("val")
    if not val:
        return None
    split = cfg.get("val_split") or read_json(Path(val) / "meta" / "lvs.json").get("split", "unknown")
    return Path(val).name, split


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.1f}"


def _seed_cell(g: Group) -> str:
    parts = []
    for seed, s in zip(g.seeds, g.summaries):
        lo, hi = s.get("success_rate_ci95", [float("nan")] * 2)
        parts.append(f"{'s' + str(seed) + ': ' if seed is not None else ''}{_pct(s['success_rate'])} [{_pct(lo)}–{_pct(hi)}]")
    return "; ".join(parts)


def eval_table(results: dict) -> list[list[str]]:
    """Rows (header first) of one evaluation: every group with its seeds, the paper beside ours."""
    from eval.suites import paper_reference

    suite = results.get("suite")
    head = ["method", "seeds", "success (mean ± sd over seeds)", "each seed [95% Wilson]", "short", "long", "SPL",
            "collisions"]
    ref_cols = paper_reference(suite, None, None)[0]
    obj = any("object_success_rate" in m for m in results["methods"].values())  # object-goal episodes (lvs.objects)
    rows = [head + ["object reached"] * obj + [f"paper {c}" for c in ref_cols]]
    for g in group(results):
        a = aggregate(g)
        spread = f" ± {_pct(a['sd'])} (range {_pct(a['min'])}–{_pct(a['max'])})" if a["n"] > 1 else ""
        mean = lambda k: _pct(aggregate(g, k)["mean"])
        coll = sum(s["collisions"] for s in g.summaries)
        eps = sum(s["episodes"] for s in g.summaries)
        ref = paper_reference(suite, g.method, g.summaries[0])[1]
        rows.append([g.label, str(a["n"]), _pct(a["mean"]) + spread, _seed_cell(g), mean("success_rate_short"),
                     mean("success_rate_long"), f"{aggregate(g, 'spl')['mean']:.3f}", f"{coll} / {eps}",
                     *[mean("object_success_rate") if "object_success_rate" in g.summaries[0] else "–"] * obj, *ref])
    return rows


def run_rows(runs: list[tuple[Path, dict]]) -> list[list[str]]:
    """One row per training run: what it is, what chose its best/ and where its val curve ended."""
    from train.rundir import read_metrics

    rows = [["run", "kind", "model", "seed", "steps", "chosen on (--val)", "val at start", "best val (at)", "val at end"]]
    for p, cfg in runs:
        ident = cfg.get("identity", {})
        val = val_of(cfg)
        m = read_metrics(p) if (p / "metrics.jsonl").exists() else []
        if cfg["kind"] in ("lvs-pose", "lvs-corr"):
            rows.append((_pose_row if cfg["kind"] == "lvs-pose" else _corr_row)(p, cfg, m))
            continue
        ft = cfg["kind"] == "lvs-finetune"
        key, at = ("eval_success_rate", "updates") if ft else ("val_accuracy", "step")
        score = (lambda x: chosen_success(x, "eval_")) if ft else (lambda x: x[key])  # what chose best/
        ev = [x for x in m if key in x]
        best = max(ev, key=score) if ev else None
        f = lambda x: _pct(score(x)) if x else "–"
        rows.append([p.name, cfg["kind"].removeprefix("lvs-"), cfg.get("model", {}).get("name", "?"), str(ident.get("seed", "?")),
                     str(cfg.get("steps", "?")), f"{val[0]} ({val[1]}{' - chosen on test' if val[1] == 'test' else ''})" if val else "– (none)",
                     f(ev[0] if ev else None), f"{f(best)} ({best[at]})" if best else "–", f(ev[-1] if ev else None)])
    return rows


def _pose_row(p: Path, cfg: dict, m: list[dict]) -> list[str]:
    """A pose regressor's row: nothing chooses its weights (each round keeps its last; the rounds are
    fixed), so the val columns give the monitor's median bearing error on val first frames."""
    ident = cfg.get("identity", {})
    ev = [x for x in m if "val_alpha_median_deg" in x]
    f = lambda x: f"{x['val_alpha_median_deg']:.1f}° bearing" if x else "–"  # noqa: E731
    best = min(ev, key=lambda x: x["val_alpha_median_deg"]) if ev else None
    steps = ident.get("steps", 0) + cfg.get("rounds", 0) * ident.get("round_steps", 0)
    return [p.name, "pose", f"pose ({cfg.get('model', {}).get('inputs', 'map')}), round {cfg.get('round', '?')}",
            str(ident.get("seed", "?")), str(steps), "– (nothing; the rounds are fixed, the monitor is on val pairs)",
            f(ev[0] if ev else None), f"{f(best)} ({best['step']})" if best else "–", f(ev[-1] if ev else None)]


def _corr_row(p: Path, cfg: dict, m: list[dict]) -> list[str]:
    """A correspondence estimator's row: its ``best/`` is the lowest 16x16 pooled end-point error on
    the --val pairs, so the val columns give that error in px (lower is better)."""
    ident, mod = cfg.get("identity", {}), cfg.get("model", {})
    val = val_of(cfg)
    ev = [x for x in m if "val_pooled16_epe_px" in x]
    f = lambda x: f"{x['val_pooled16_epe_px']:.2f} px pooled" if x else "–"  # noqa: E731
    best = min(ev, key=lambda x: x["val_pooled16_epe_px"]) if ev else None
    chose = f"{val[0]} ({val[1]}{' - chosen on test' if val[1] == 'test' else ''}), 16x16 pooled EPE" if val else "– (none)"
    return [p.name, "corr", f"corr (dim {mod.get('dim', '?')}, {mod.get('layers', '?')} layers)", str(ident.get("seed", "?")),
            str(cfg.get("steps", "?")), chose, f(ev[0] if ev else None), f"{f(best)} ({best['step']})" if best else "–",
            f(ev[-1] if ev else None)]


def build(runs: list[tuple[Path, dict]], scored: list[tuple[Path, dict]], chosen: list[tuple[Path, dict]],
          out: Path) -> list[tuple[str, object]]:
    """The page of ``classify``'s runs, scores and choices as blocks: ("h1"|"h2"|"p", text), ("table",
    rows), ("img"|"video", relative path)."""
    blocks: list[tuple[str, object]] = [("h1", "lvs results")]
    if scored:
        r0 = scored[0][1]
        chose = sorted({v for v in (val_of(c) for _, c in runs) if v})
        on_test = [n for n, sp in chose if sp == "test"]
        said = ", ".join(f"{n} ({sp} split)" for n, sp in chose) or "no --val dataset among the given runs"
        blocks.append(("p", f"Scored on {r0['dataset']} ({r0['split']} split, {r0['episodes']} episodes). The given runs' "
                            f"checkpoints were chosen on: {said}. "
                            + (f"CHOSEN ON TEST: {', '.join(on_test)} - those figures are optimistic. " if on_test else "")
                            + "Intervals are 95% Wilson intervals of each seed's success; the spread is the sample "
                            "standard deviation across training seeds."))
        if (merged := across(scored)) is not None:
            blocks.append(("h2", "Every scored method, seeds grouped across the evaluations"))
            blocks.append(("p", "Some methods' seeds were scored in different evaluation folders on the same test episodes; "
                                "here they are one row each. The folders' own tables follow."))
            blocks.append(("table", eval_table(merged)))
    for i, (p, r) in enumerate(scored + chosen):
        if i == len(scored):
            blocks.append(("h2", "Choices made on val (not scores)"))
            blocks.append(("p", "These evaluations ran on a val (or train) split. They chose test-time options, variants or "
                                "settings, or diagnose a failure; the scores above are the test split's, each run once."))
        where = "" if i < len(scored) else f" - {r.get('split')} split, {r['dataset']}: chooses, not a score"
        blocks.append(("h2", f"{SUITE_TITLES.get(r.get('suite'), 'Evaluation')} ({p.name}){where}"))
        if r.get("suite") == "corr":
            from eval.corrsuite import family_rows, table_rows

            blocks.append(("table", table_rows(r)))
            if len(fam := family_rows(r)) > 1:
                blocks.append(("p", "By scene family (nontextured = the flat-shaded rooms):"))
                blocks.append(("table", fam))
        else:
            blocks.append(("table", eval_table(r)))
        dst = out / "assets" / p.name
        for f in sorted(p.glob("*.png")):
            dst.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dst / f.name)
            blocks.append(("img", f"assets/{p.name}/{f.name}"))
        for f in sorted((p / "videos").glob("*.mp4")) if (p / "videos").is_dir() else []:
            (dst / "videos").mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dst / "videos" / f.name)
            blocks.append(("video", f"assets/{p.name}/videos/{f.name}"))
    if runs:
        blocks.append(("h2", "training runs"))
        blocks.append(("table", run_rows(runs)))
        plot = pretrain_plot(runs, out)
        if plot is not None:
            blocks.append(("p", "Pretrain learning curves: action accuracy on the val frames (points) and on training batches (faint)."))
            blocks.append(("img", str(plot.relative_to(out))))
        plot = corr_plot(runs, out)
        if plot is not None:
            blocks.append(("p", "Correspondence estimator curves: end-point error on the val pairs, per pixel (points) and "
                                "after the policy's 16x16 pooling (squares; it chooses best/), and on training batches (faint)."))
            blocks.append(("img", str(plot.relative_to(out))))
        plot = curves_plot(runs, scored, out)
        if plot is not None:
            blocks.append(("p", "Finetune learning curves: success on the val episodes that chose best/ (solid) and, "
                                "where evaluated, the test success of the same snapshots (dashed)."))
            blocks.append(("img", str(plot.relative_to(out))))
    return blocks


def render_md(blocks) -> str:
    lines = []
    for kind, x in blocks:
        if kind in ("h1", "h2"):
            lines += [("# " if kind == "h1" else "## ") + x, ""]
        elif kind == "p":
            lines += [x, ""]
        elif kind == "table":
            lines += ["| " + " | ".join(x[0]) + " |", "|" + "---|" * len(x[0])]
            lines += ["| " + " | ".join(r) + " |" for r in x[1:]] + [""]
        elif kind == "img":
            lines += [f"![{Path(x).stem}]({x})", ""]
        else:
            lines += [f"[video: {Path(x).stem}]({x})", ""]
    return "\n".join(lines)


def render_html(blocks) -> str:
    e = html.escape
    body = []
    for kind, x in blocks:
        if kind in ("h1", "h2", "p"):
            body.append(f"<{kind}>{e(x)}</{kind}>")
        elif kind == "table":
            head = "".join(f"<th>{e(c)}</th>" for c in x[0])
            rows = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in x[1:])
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif kind == "img":
            body.append(f'<figure><img src="{e(x)}" alt="{e(Path(x).stem)}"><figcaption>{e(x)}</figcaption></figure>')
        else:
            body.append(f'<figure><video src="{e(x)}" controls muted loop playsinline preload="metadata"></video>'
                        f"<figcaption>{e(x)}</figcaption></figure>")
    style = ("body{font:14px/1.45 system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px}"
             "th{background:#f3f3f3}img,video{max-width:100%}figure{margin:1em 0}figcaption{color:#666;font-size:11px}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>lvs results</title><style>{style}</style>"
            f"</head><body>{''.join(body)}</body></html>\n")


def write(paths: list[Path], out: Path, overwrite: bool = False) -> Path:
    """Check every input, build the page in a temporary folder beside ``out``, then move it in."""
    out = Path(out)
    runs, scored, chosen = classify(paths)  # every input checked before anything is written
    if out.exists() and any(out.iterdir()) and not (out / "index.html").exists():
        raise UserError(f"--out {out} holds other files; choose a new or empty folder")
    if (out / "index.html").exists() and not overwrite:
        raise UserError(f"--out {out} holds an earlier report; pass --overwrite to replace it or choose a new folder")
    tmp = out.with_name(f".{out.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        blocks = build(runs, scored, chosen, tmp)
        (tmp / "README.md").write_text(render_md(blocks))
        (tmp / "index.html").write_text(render_html(blocks))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out
