"""``lvs eval --suite corr``: correspondence estimated from the two RGB images, scored against the
exact GT map on a held-out dataset's frames.

Methods: ``dis`` (OpenCV DIS flow with a forward-backward check), ``sift`` (SIFT matches, ratio test,
epipolar RANSAC, densified) and ``corr:CORR_RUN`` (our learned estimator, ``lvs.corrnet``). Each
frame of the dataset is one pair (its current view, its episode's goal view). Metrics
(``lvs.correspondence.finish_errors``): end-point error on the pixels both maps mark valid, the share
within 1 / 3 / 5 px, validity IoU, coverage, precision, and the error of the 16 x 16 pooled maps the
policy effectively reads; and milliseconds per pair at batch 1 on this machine, frames in episode
order, so the learned estimator reuses its goal features within an episode as it does when servoing.
The same metrics are also given per scene family (``corridor``, ``textured`` and ``nontextured``,
the flat-shaded rooms), since an estimator's failures concentrate where walls carry no texture.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from lvs.errors import UserError

MAX_FRAMES = 600  # frames scored (a fixed random subset of the dataset, in episode order)
BASELINES = ("dis", "sift")


def check_methods(methods: list[str]) -> list[str]:
    """The suite's methods: DIS and SIFT always, then every ``corr:RUN`` given."""
    from lvs.corrnet import read_config

    runs = []
    for m in methods:
        if m in BASELINES or m == "oracle":
            continue
        if not m.startswith("corr:"):
            raise UserError(f"--suite corr scores correspondence estimators: give --method corr:CORR_RUN (an `lvs pretrain "
                            f"--model corr` run), dis or sift, not {m!r}")
        read_config(Path(m[5:]), "--method corr:")
        runs.append(m)
    return [*BASELINES, *dict.fromkeys(runs)]


def _estimators(methods: list[str], resolution: int) -> dict:
    from lvs.estimator import Estimator
    from lvs.sources import KeypointMatcher, densify_matches, dis_correspondence

    out = {}
    for m in methods:
        if m == "dis":
            out[m] = lambda rgb, goal: dis_correspondence(rgb, goal)
        elif m == "sift":
            matcher = KeypointMatcher("sift")

            def sift(rgb, goal, matcher=matcher):
                matcher.reset_goal()
                cur, tgt = matcher.match(rgb, goal)
                return densify_matches(cur, tgt, rgb.shape[:2])

            out[m] = sift
        else:
            out[m] = Estimator(Path(m[5:]), resolution, what="--method corr:").estimate
    return out


def run(cfg) -> dict:
    from tqdm import tqdm

    from lvs.correspondence import colorize, estimate_errors, finish_errors
    from lvs.dataset import check_view_goals, dataset_id, dataset_meta
    from lvs.scenes import parse_scene_id
    from train.data import TrainData

    meta = dataset_meta(cfg.dataset)
    check_view_goals(cfg.dataset, meta, "--dataset", "--suite corr")
    if meta["split"] == "train":
        print(f"lvs: warning: {cfg.dataset} is a train split: the estimator was trained on such scenes", file=sys.stderr)
    est = _estimators(cfg.methods, int(meta["resolution"]))
    from eval.runner import _check_out

    _check_out(cfg)
    data = TrainData.load(cfg.dataset)
    frames = np.arange(len(data))
    if cfg.episodes is not None:
        frames = frames[data.episode < np.unique(data.episode)[: cfg.episodes].max() + 1]
    if len(frames) > MAX_FRAMES:
        frames = np.sort(np.random.default_rng(cfg.seed).choice(frames, MAX_FRAMES, replace=False))
    results = {"suite": "corr", "split": meta["split"], "seed": cfg.seed, "dataset": str(cfg.dataset),
               "dataset_id": dataset_id(cfg.dataset), "resolution": data.resolution, "frames": int(len(frames)),
               "episodes": int(len(np.unique(data.episode[frames]))), "methods": {}}
    family = {int(e.get("episode_index", i)): parse_scene_id(e["scene"])[0] for i, e in enumerate(meta["episodes"])}
    examples = frames[np.linspace(0, len(frames) - 1, 4).astype(int)]
    tiles: dict[str, list] = {"rgb": [data.rgb[i] for i in examples], "goal": [data.goal_rgb[data.goal_of[i]] for i in examples],
                              "GT": [colorize(data.corr[i].astype(np.float32)) for i in examples]}
    for m in cfg.methods:
        acc, secs, by_family = [], 0.0, {}
        for i in tqdm(frames, desc=f"corr {m}", unit="pair", file=sys.stderr, dynamic_ncols=True):
            rgb, goal = data.rgb[i], data.goal_rgb[data.goal_of[i]]
            t0 = time.perf_counter()
            pred = est[m](rgb, goal)
            secs += time.perf_counter() - t0
            acc.append(estimate_errors(pred[None], data.corr[i][None].astype(np.float32)))
            by_family.setdefault(family[int(data.episode[i])], []).append(acc[-1])
            if i in examples:
                tiles.setdefault(m, []).append(colorize(pred))
        summary = finish_errors(acc)
        summary["ms_per_pair"] = 1000.0 * secs / len(frames)
        summary["method"] = m
        summary["by_family"] = {f: finish_errors(v) for f, v in sorted(by_family.items())}
        results["methods"][m] = summary
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "results.json").write_text(json.dumps(results, indent=1))
    (cfg.out / "results.md").write_text(markdown(results))
    _figure(cfg.out / "corr_examples.png", tiles)
    return results


def _epe(r: dict) -> str:
    """Mean / median end-point error, or a dash where the method marked no pixel that GT marks valid
    (a null median; NaN in results written before session 46)."""
    return "—" if r["epe_median_px"] is None or r["epe_median_px"] != r["epe_median_px"] else f"{r['epe_px']:.2f} / {r['epe_median_px']:.2f}"


def table_rows(results: dict) -> list[list[str]]:
    """The suite's table, header first (also the results page's)."""
    rows = [["method", "EPE px (mean / median)", "<1 / <3 / <5 px", "valid IoU", "coverage", "precision", "16x16 pooled EPE px", "ms / pair"]]
    for m, r in results["methods"].items():
        rows.append([m, _epe(r), f"{100 * r['within_1px']:.0f} / {100 * r['within_3px']:.0f} / "
                     f"{100 * r['within_5px']:.0f}%", f"{r['valid_iou']:.3f}", f"{r['coverage']:.3f}", f"{r['precision']:.3f}",
                     f"{r['pooled16_epe_px']:.2f}", f"{r['ms_per_pair']:.1f}"])
    return rows


def family_rows(results: dict) -> list[list[str]]:
    """The suite's metrics per scene family, header first (runs from before the breakdown have none)."""
    rows = [["method", "family", "pairs", "EPE px (mean / median)", "<3 px", "valid IoU", "coverage", "precision", "16x16 pooled EPE px"]]
    for m, r in results["methods"].items():
        for f, e in r.get("by_family", {}).items():
            rows.append([m, f, str(e["pairs"]), _epe(e), f"{100 * e['within_3px']:.0f}%",
                         f"{e['valid_iou']:.3f}", f"{e['coverage']:.3f}", f"{e['precision']:.3f}", f"{e['pooled16_epe_px']:.2f}"])
    return rows


def _table(rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])] + ["| " + " | ".join(r) + " |" for r in rows[1:]]


def markdown(results: dict) -> str:
    lines = [f"Correspondence from RGB alone on {results['frames']} frames of `{results['dataset']}` "
             f"({results['split']} split, {results['resolution']}x{results['resolution']}).", "", *_table(table_rows(results))]
    fam = family_rows(results)
    if len(fam) > 1:
        lines += ["", "By scene family:", "", *_table(fam)]
    return "\n".join(lines) + "\n"


def _figure(path: Path, tiles: dict) -> None:
    """Rows: current view, goal view, GT map, then each method's map, for four example pairs."""
    import cv2

    rows = []
    for name, imgs in tiles.items():
        row = np.concatenate(imgs, 1)
        label = np.zeros((row.shape[0], 110, 3), np.uint8)
        cv2.putText(label, name[:14], (4, row.shape[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([label, row], 1))
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
