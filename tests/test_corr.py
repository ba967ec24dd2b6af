"""The learned correspondence estimator: its contract, its training loop, the corr suite, the sources
that use it (policy @corr:, IBVS corr:, the env's learned: map) and their bad input."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from lvs.corrnet import CorrConfig, build
from lvs.estimator import Estimator
from lvs.correspondence import estimate_errors, finish_errors, pooled
from train.corrtrain import CorrTrainConfig, batch, loss_terms, run
from train.data import TrainData
from lvscli import lvs, one_line_exit2


def test_errors_of_the_gt_map_against_itself_and_of_an_empty_map(tiny_datasets):
    data = TrainData.load(tiny_datasets[0])
    gt = data.corr[:8].astype(np.float32)
    same = finish_errors([estimate_errors(gt, gt)])
    assert same["epe_px"] == 0 and same["valid_iou"] == 1 and same["pooled16_epe_px"] == 0 and same["within_1px"] == 1
    empty = finish_errors([estimate_errors(np.zeros_like(gt), gt)])
    assert empty["coverage"] == 0 and empty["valid_iou"] == 0 and empty["epe_median_px"] is None
    json.dumps(empty, allow_nan=False)  # strict JSON: no NaN where no pixel is valid in both maps
    # the pooled error of an empty map is the mean pooled GT offset: what a policy would miss
    pg = pooled(gt)
    cells = pg[..., 2] > 0
    assert empty["pooled16_epe_px"] == pytest.approx(float(np.hypot(pg[..., 0], pg[..., 1])[cells].mean()), rel=1e-5)


def test_map_follows_the_contract_and_goal_caching_changes_nothing(corr_run, tiny_datasets):
    data = TrainData.load(tiny_datasets[0])
    est = Estimator(corr_run, data.resolution)
    rgb, goal = data.rgb[:3], data.goal_rgb[data.goal_of[:3]]
    maps = est.estimate_batch(rgb, goal)
    assert maps.shape == (3, data.resolution, data.resolution, 3) and maps.dtype == np.float32
    invalid = maps[..., 2] < 0.5
    assert set(np.unique(maps[..., 2])) <= {0.0, 1.0}
    assert np.all(maps[..., :2][invalid] == 0)
    one = np.stack([est.estimate(r, g) for r, g in zip(rgb, goal)])  # goal features cached within an episode
    np.testing.assert_allclose(one, maps, atol=1e-3)
    # @validP: a lower co-visibility threshold keeps every pixel the default keeps, with the same offsets
    from lvs.errors import UserError
    from lvs.sources import CorrespondenceSource

    src = CorrespondenceSource.parse([f"corr:{corr_run}", "valid0.2"])
    src.load(data.resolution)
    loose = src._estimator.estimate_batch(rgb, goal)
    kept = maps[..., 2] > 0.5
    assert (loose[..., 2][kept] == 1).all() and loose[..., 2].sum() >= maps[..., 2].sum() and src.tag.endswith("valid0.2")
    np.testing.assert_allclose(loose[..., :2][kept], maps[..., :2][kept], atol=1e-3)
    with pytest.raises(UserError, match="@validP"):
        CorrespondenceSource.parse(["valid1.5"])
    # @fbPX: the forward-backward check keeps a subset of the default's matches, with their offsets
    checked = np.stack([est.estimate(r, g, 2.0) for r, g in zip(rgb, goal)])
    kept = checked[..., 2] > 0.5
    assert (maps[..., 2][kept] == 1).all() and kept.sum() < maps[..., 2].sum()
    np.testing.assert_allclose(checked[..., :2][kept], maps[..., :2][kept], atol=1e-3)
    assert CorrespondenceSource.parse([f"corr:{corr_run}", "fb3"]).tag.endswith("fb3")


def test_training_lowers_the_end_point_error_on_a_fixed_batch(tiny_datasets):
    data = TrainData.load(tiny_datasets[0])
    torch.manual_seed(0)
    net = build(CorrConfig(resolution=data.resolution))
    idx = np.arange(0, len(data), max(1, len(data) // 8))[:8]
    cur, goal, gt = batch(data, idx, None, "cpu")
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    epe = []
    for _ in range(60):
        terms = loss_terms(net(cur, goal), gt, 5.0)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        epe.append(terms["epe"].item())
    assert np.mean(epe[-5:]) < 0.6 * np.mean(epe[:3])


def test_mirror_augmentation_keeps_the_labels_consistent(tiny_datasets):
    data = TrainData.load(tiny_datasets[0])
    idx = np.arange(4)
    rng = np.random.default_rng(0)
    cur, goal, gt = batch(data, idx, rng, "cpu")
    ref_gt = torch.from_numpy(data.corr[idx].astype(np.float32)).permute(0, 3, 1, 2)
    for i in range(4):  # every sample is either the label itself or its mirror image with du negated
        mirrored = ref_gt[i].flip(2) * torch.tensor([-1.0, 1.0, 1.0])[:, None, None]
        assert torch.equal(gt[i], ref_gt[i]) or torch.equal(gt[i], mirrored)


def test_reverse_maps_invert_the_dataset_maps_and_train_backwards(tiny_datasets, tiny_val, tmp_path):
    """``--reverse``: each frame's exact goal -> current map, from the dataset's own depth, sends
    the forward map's targets back where they came from; swapped pairs carry it with the images
    exchanged; a run logs the val pairs both ways and chooses best/ on their mean."""
    from train.reverse import load_reverse

    data = TrainData.load(tiny_datasets[0])
    rev = load_reverse([tiny_datasets[0]])
    assert rev.shape == data.corr.shape and rev.dtype == np.float16
    back = []
    for i in range(len(data)):
        fwd, r = data.corr[i].astype(np.float32), rev[i].astype(np.float32)
        v, u = np.nonzero(fwd[..., 2] > 0.5)
        qu, qv = np.rint(u + fwd[v, u, 0]).astype(int), np.rint(v + fwd[v, u, 1]).astype(int)
        ok = (qu >= 0) & (qu < 64) & (qv >= 0) & (qv < 64)
        rr = r[qv[ok], qu[ok]]
        m = rr[:, 2] > 0.5
        back.extend(np.hypot(qu[ok][m] + rr[m, 0] - u[ok][m], qv[ok][m] + rr[m, 1] - v[ok][m]))
    assert len(back) > 1000 and np.median(back) < 1.0  # round trip within a pixel (targets rounded to the pixel)
    idx = np.arange(6)
    swap = np.array([True, False] * 3)
    cur, goal, gt = batch(data, idx, None, "cpu", swap=swap, rev=rev)
    c0, g0, _ = batch(data, idx, None, "cpu")
    assert torch.equal(cur[0], g0[0]) and torch.equal(goal[0], c0[0]) and torch.equal(cur[1], c0[1])
    assert torch.equal(gt[0], torch.from_numpy(rev[0].astype(np.float32)).permute(2, 0, 1))
    out = tmp_path / "rev"
    run(CorrTrainConfig(dataset=tiny_datasets[0], out=out, steps=2, batch_size=4, val=tiny_val, eval_every=2, checkpoint_every=2,
                        val_pairs=8, reverse=0.5))
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("val_rev_pooled16_epe_px" in r for r in rows)
    assert json.loads((out / "best" / "config.json").read_text())["chosen_on"].startswith("mean of val pooled16_epe_px both ways")
    assert json.loads((out / "config.json").read_text())["identity"]["reverse"] == 0.5


def test_run_folder_resume_and_best(corr_run, tiny_datasets, tiny_val, tmp_path):
    import shutil

    corr_run = shutil.copytree(corr_run, tmp_path / "corr")  # resumed below: a copy, so the session's fixture stays as trained
    cfg = json.loads((corr_run / "config.json").read_text())
    assert cfg["kind"] == "lvs-corr" and cfg["model"]["resolution"] == 64 and cfg["val_split"] == "val"
    assert (corr_run / "best" / "model.safetensors").exists() and (corr_run / "model.safetensors").exists()
    rows = [json.loads(r) for r in (corr_run / "metrics.jsonl").read_text().splitlines()]
    assert any("val_pooled16_epe_px" in r for r in rows)
    # a rerun with more steps resumes from step 6
    run(CorrTrainConfig(dataset=tiny_datasets[0], out=corr_run, steps=7, batch_size=4, val=tiny_val, eval_every=3,
                        checkpoint_every=3, val_pairs=8))
    steps = [json.loads(r)["step"] for r in (corr_run / "metrics.jsonl").read_text().splitlines()]
    assert steps.count(6) >= 1 and max(steps) == 7


def test_corr_suite_scores_the_estimator_beside_dis_and_sift(corr_run, tiny_datasets, tiny_val, tmp_path):
    _, test = tiny_datasets
    r = lvs("eval", "--suite", "corr", "--dataset", test, "--out", tmp_path / "ev", "--method", f"corr:{corr_run}")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert list(res["methods"]) == ["dis", "sift", f"corr:{corr_run}"] and res["suite"] == "corr"
    from lvs.dataset import dataset_meta

    families = {e["scene"].rpartition("_")[0] for e in dataset_meta(test)["episodes"]}
    for m in res["methods"].values():
        assert 0 <= m["valid_iou"] <= 1 and m["ms_per_pair"] > 0 and m["pooled16_epe_px"] >= 0
        fam = m["by_family"]  # the same metrics per scene family: the frames split among them, the mean between theirs
        assert set(fam) == families and sum(f["pairs"] for f in fam.values()) == m["pairs"] == res["frames"]
        epe = [f["epe_px"] for f in fam.values()]
        assert min(epe) - 1e-9 <= m["epe_px"] <= max(epe) + 1e-9
    assert "By scene family" in (tmp_path / "ev" / "results.md").read_text()
    assert (tmp_path / "ev" / "corr_examples.png").exists()
    r = lvs("report", "page", tmp_path / "ev", corr_run, "--out", tmp_path / "report")  # the results page shows the table
    assert r.returncode == 0, r.stderr
    page = (tmp_path / "report" / "README.md").read_text()
    assert "Correspondence from RGB alone" in page and "16x16 pooled EPE px" in page and "corr_examples.png" in page
    assert "By scene family" in page and f"| corr:{corr_run} | {sorted(families)[0]} |" in page
    # and the estimator's run: what chose its best/ and the pooled error there, which the run's metrics hold
    ev = [json.loads(x) for x in (corr_run / "metrics.jsonl").read_text().splitlines() if "val_pooled16_epe_px" in x]
    best = min(ev, key=lambda x: x["val_pooled16_epe_px"])
    assert f"| {corr_run.name} | corr | corr (dim 64, 2 layers) | 0 |" in page, page
    assert f"{tiny_val.name} (val), 16x16 pooled EPE | {ev[0]['val_pooled16_epe_px']:.2f} px pooled | {best['val_pooled16_epe_px']:.2f} px pooled ({best['step']})" in page, page
    assert (tmp_path / "report" / "assets" / "corr-curves.png").stat().st_size > 0


def test_policy_and_ibvs_run_on_the_estimated_map(corr_run, tiny_datasets, tmp_path):
    from lvs.dataset import load_episodes
    from lvs.rollout import run_episode
    from eval.methods import make_controller
    from lvs.env import ServoNavEnv

    _, test = tiny_datasets
    eset = load_episodes(test, 1)
    env = ServoNavEnv(scenes=eset.scenes, resolution=64, max_steps=5)
    ibvs = make_controller(f"ibvs-corr:{corr_run}-gtdepth", 64)
    rec = run_episode(env, ibvs, eset.episodes[0])
    assert rec.steps >= 1
    env.close()
    e = gym.make("lvs/ServoNav-v0", resolution=64, correspondence=f"learned:{corr_run}")
    obs, info = e.reset(seed=0)
    assert obs["correspondence"].shape == (64, 64, 3) and info["correspondence_gt"].shape == (64, 64, 3)
    assert e.observation_space.contains(obs)
    e.close()


def test_grow_appends_layers_that_start_as_the_identity_and_then_train(corr_run, tiny_datasets, tiny_val, tmp_path):
    from dataclasses import asdict

    from train.corrtrain import load_init

    train = tiny_datasets[0]
    data = TrainData.load(train)
    cur, goal, _ = batch(data, np.arange(3), None, "cpu")
    base_cfg = CorrConfig.from_dict(json.loads((corr_run / "config.json").read_text())["model"])
    base, grown = build(base_cfg), build(CorrConfig.from_dict({**asdict(base_cfg), "layers": base_cfg.layers + 2}))
    load_init(base, corr_run)
    load_init(grown, corr_run, grow=2)
    with torch.no_grad():
        a, b = base.eval()(cur, goal), grown.eval()(cur, goal)
    for k in ("coarse", "flow", "valid_logit"):  # the grown net computes exactly what its --init does
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)
    from lvs.errors import UserError

    with pytest.raises(UserError, match="does not fit its config.json"):  # weights of another width: not "corrupt"
        load_init(build(CorrConfig.from_dict({**asdict(base_cfg), "dim": 2 * base_cfg.dim})), corr_run)
    out = tmp_path / "grown"
    run(CorrTrainConfig(dataset=train, out=out, steps=4, batch_size=4, val=tiny_val, eval_every=2, checkpoint_every=2,
                        val_pairs=8, init=corr_run, grow=2))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model"]["layers"] == base_cfg.layers + 2 and cfg["identity"]["grow"] == 2
    est = Estimator(out, data.resolution)  # the grown run reads like any estimator, and its new layers have learnt
    assert est.estimate_batch(data.rgb[:2], data.goal_rgb[data.goal_of[:2]]).shape == (2, data.resolution, data.resolution, 3)
    from safetensors.torch import load_file

    w = load_file(str(out / "model.safetensors"))[f"layers.{base_cfg.layers + 1}.self_attn.out_proj.weight"]
    assert float(w.abs().sum()) > 0
    for args, msg in ((("--model", "corr", "--grow", 1), "give --init CORR_RUN"), (("--model", "lvs", "--grow", 1), "use it with --model corr")):
        r = lvs("pretrain", "--dataset", train, "--out", tmp_path / "g", "--steps", 2, *args)
        one_line_exit2(r, msg)
        assert not (tmp_path / "g").exists()


def test_bad_estimators_are_one_line_and_exit_2(corr_run, tiny_datasets, tmp_path):
    train, test = tiny_datasets
    pre = tmp_path / "pre"
    assert lvs("pretrain", "--dataset", train, "--model", "lvs", "--out", pre, "--steps", 2).returncode == 0
    for method in (f"{pre}@corr:{pre}", f"ibvs-corr:{pre}-gtdepth"):  # a policy run is not an estimator
        r = lvs("eval", "--dataset", test, "--out", tmp_path / "e", "--method", method, "--episodes", 1)
        one_line_exit2(r, "not a correspondence estimator")
    cfg = json.loads((corr_run / "config.json").read_text())
    other = tmp_path / "corr128"
    other.mkdir()
    cfg["model"]["resolution"] = 128
    (other / "config.json").write_text(json.dumps(cfg))
    (other / "model.safetensors").write_bytes((corr_run / "model.safetensors").read_bytes())
    r = lvs("eval", "--dataset", test, "--out", tmp_path / "e", "--method", f"{pre}@corr:{other}", "--episodes", 1)
    one_line_exit2(r, "trained at 128x128")
    cfg["model"]["resolution"] = 64
    (other / "config.json").write_text(json.dumps(cfg))
    (other / "model.safetensors").write_bytes(b"not a safetensors file")
    r = lvs("eval", "--dataset", test, "--out", tmp_path / "e", "--method", f"{pre}@corr:{other}", "--episodes", 1)
    one_line_exit2(r, "corrupt")
    assert not (tmp_path / "e").exists()
    with pytest.raises(Exception, match="not a correspondence estimator"):
        gym.make("lvs/ServoNav-v0", resolution=64, correspondence=f"learned:{pre}")
    r = lvs("pretrain", "--dataset", test, "--model", "corr", "--out", tmp_path / "c")
    one_line_exit2(r, "train split")
    r = lvs("pretrain", "--dataset", train, "--model", "corr", "--out", tmp_path / "c0", "--steps", 0)  # 0 is not "the default"
    one_line_exit2(r, "--steps must be positive")
    assert not (tmp_path / "c0").exists()


def test_policy_trained_and_finetuned_on_estimated_maps(corr_run, tiny_datasets, tiny_val, tmp_path):
    from train.policy import PolicyController

    train, test = tiny_datasets
    pre = tmp_path / "pre-corr"
    r = lvs("pretrain", "--dataset", train, "--model", "lvs", "--corr", corr_run, "--out", pre, "--steps", 3, "--val", tiny_val)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((pre / "config.json").read_text())["model"]["corr"] == str(corr_run.resolve())
    est, gt = TrainData.load(train, corr=corr_run), TrainData.load(train)  # the maps it trained on are the estimator's
    ref = Estimator(corr_run, 64).estimate_batch(gt.rgb[:2], gt.goal_rgb[gt.goal_of[:2]])
    np.testing.assert_allclose(est.corr[:2].astype(np.float32), ref, atol=0.06)  # stored as float16
    assert not np.array_equal(est.corr, gt.corr)
    assert PolicyController.from_run(pre).source.estimate == "corr"  # and it reads them at test time by default
    gt_pre = tmp_path / "pre-gt"  # a policy trained on GT maps, finetuned on the estimate (--corr)
    assert lvs("pretrain", "--dataset", train, "--model", "lvs", "--out", gt_pre, "--steps", 2).returncode == 0
    r = lvs("finetune", "--init", gt_pre, "--corr", gt_pre, "--out", tmp_path / "bad", "--steps", 4)
    one_line_exit2(r, "not a correspondence estimator")
    assert not (tmp_path / "bad").exists()
    ft = tmp_path / "ft"
    r = lvs("finetune", "--init", gt_pre, "--corr", corr_run, "--out", ft, "--steps", 4, "--batch-size", 16, "--learning-starts", 32, "--buffer-size", 200,
            "--scene", "textured_0000", "--workers", 1, "--no-compile", "--threads", 1, "--val", tiny_val, "--eval-every", 4)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((ft / "best" / "config.json").read_text())["model"]["corr"] == str(corr_run.resolve())
    r = lvs("pretrain", "--dataset", train, "--model", "siamese", "--corr", corr_run, "--out", tmp_path / "s")
    one_line_exit2(r, "--corr applies to --model lvs")
    assert not (tmp_path / "s").exists()


def test_match_targets_point_at_the_goal_cell_of_the_pooled_gt_offset(tiny_datasets):
    from train.corrtrain import match_targets

    data = TrainData.load(tiny_datasets[0])
    gt = torch.from_numpy(data.corr[:16].astype(np.float32)).permute(0, 3, 1, 2)
    cells = data.resolution // 8
    idx, has = match_targets(gt, cells)
    assert idx.shape == (16, cells * cells) and has.any() and (~has).any()
    assert (idx[~has] == cells * cells).all() and (idx[has] < cells * cells).all()
    # the target cell's centre minus the cell's own is the pooled GT offset, to within half a cell
    pg = torch.from_numpy(pooled(data.corr[:16].astype(np.float32), cells)).reshape(16, -1, 3)
    mean = pg[..., :2] / pg[..., 2:3].clamp_min(1e-6)  # the mean offset over the cell's valid pixels
    own = torch.arange(cells * cells)
    d = torch.stack([(idx % cells - own % cells), (idx // cells - own // cells)], -1).float() * 8
    err = (d - mean).abs()[has]
    assert err.max() <= 4.0 + 1e-4


def test_the_match_term_trains_the_global_match_and_the_dustbin(tiny_datasets):
    data = TrainData.load(tiny_datasets[0])
    torch.manual_seed(0)
    net = build(CorrConfig(resolution=data.resolution, dustbin=True))
    idx = np.arange(0, len(data), max(1, len(data) // 8))[:8]
    cur, goal, gt = batch(data, idx, None, "cpu")
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    nll = []
    for _ in range(40):
        terms = loss_terms(net(cur, goal), gt, 5.0, 1.0)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        nll.append(terms["match_nll"].item())
    assert np.mean(nll[-5:]) < 0.7 * np.mean(nll[:3])
    # runs saved before the dustbin existed load without one
    assert CorrConfig.from_dict({"resolution": 64}).dustbin is False
