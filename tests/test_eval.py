import json
import math

import numpy as np
import pytest

from eval.ibvs import IBVS, interaction_matrix
from lvs.camera import project, renderer_intrinsics, world_to_camera
from lvs.episodes import Episode
from lvs.geometry import step_pose, wrap
from lvscli import lvs, one_line_exit2


@pytest.fixture(scope="module")
def eval_dataset(tmp_path_factory):
    from datagen.generate import DatagenConfig, run

    return run(DatagenConfig(out=tmp_path_factory.mktemp("ev") / "test", split="test", episodes=12, seed=4,
                             resolution=64, shard_size=6))


def test_interaction_matrix_matches_finite_differences():
    K = renderer_intrinsics(128)
    rng = np.random.default_rng(0)
    pose = (1.0, 2.0, 0.3)
    pts = np.stack([pose[0] + rng.uniform(1, 4, 20) * math.cos(pose[2]) - rng.uniform(-1, 1, 20) * math.sin(pose[2]),
                    pose[1] + rng.uniform(1, 4, 20) * math.sin(pose[2]) + rng.uniform(-1, 1, 20) * math.cos(pose[2]),
                    rng.uniform(0.0, 1.0, 20)], 1)
    cam = world_to_camera(pts, pose)
    uv = project(cam, K)
    L = interaction_matrix(uv, cam[:, 2], K)
    eps = 1e-5
    # forward motion v_z: the camera moves along its optical axis (the robot's heading)
    fwd = (pose[0] + eps * math.cos(pose[2]), pose[1] + eps * math.sin(pose[2]), pose[2])
    duv = (project(world_to_camera(pts, fwd), K) - uv) / eps
    assert np.allclose(duv.reshape(-1), L[:, 1], rtol=1e-3, atol=1e-3)
    # rotation omega_y about the camera's (downward) y axis = a clockwise robot turn
    rot = (pose[0], pose[1], wrap(pose[2] - eps))
    duv = (project(world_to_camera(pts, rot), K) - uv) / eps
    assert np.allclose(duv.reshape(-1), L[:, 2], rtol=1e-3, atol=1e-3)
    # lateral motion v_x: the camera moves to its right
    right = (pose[0] + eps * math.sin(pose[2]), pose[1] - eps * math.cos(pose[2]), pose[2])
    duv = (project(world_to_camera(pts, right), K) - uv) / eps
    assert np.allclose(duv.reshape(-1), L[:, 0], rtol=1e-3, atol=1e-3)


def test_ibvs_gt_converges_on_easy_episodes():
    from lvs.env import ServoNavEnv
    from lvs.rollout import run_episode

    env = ServoNavEnv(scenes="train", resolution=128)
    rng = np.random.default_rng(2)
    wins, n = 0, 0
    while n < 8:
        sid = env.scene_ids[n % len(env.scene_ids)]
        scene = env.world_for(sid).scene
        start = scene.sample_open_pose(rng, 0.6, 2.0)
        goal = start
        for a in [3] * int(rng.integers(5, 12)) + [int(rng.choice([2, 4]))]:
            goal = step_pose(goal, a)
        rec = run_episode(env, IBVS("gt4", "gtdepth"), Episode(sid, start, goal))
        wins += rec.success
        n += 1
    env.close()
    assert wins >= 7, wins


def test_eval_oracle_and_results_contract(eval_dataset, tmp_path):
    out = tmp_path / "res"
    r = lvs("eval", "--dataset", eval_dataset, "--out", out, "--method", "oracle", "--method", "ibvs")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert {"methods", "split", "seed"} <= set(res) and res["split"] == "test"
    for name in ("oracle", "ibvs"):
        m = res["methods"][name]
        for k in ("success_rate", "success_rate_short", "success_rate_long", "spl", "episodes",
                  "final_position_error_m", "final_heading_error_rad", "collisions"):
            assert k in m, k
        assert m["episodes"] == 12
    assert res["methods"]["oracle"]["success_rate"] >= 0.98
    assert res["methods"]["oracle"]["spl"] > 0.9
    assert (out / "episodes.csv").exists() and (out / "success.png").exists() and (out / "trajectories.png").exists()


def test_eval_bad_inputs(eval_dataset, tiny_datasets, tmp_path):
    one_line_exit2(lvs("eval", "--dataset", eval_dataset, "--out", tmp_path / "a", "--method", "ibvs-foo-bar"), "unknown method")
    one_line_exit2(lvs("eval", "--dataset", eval_dataset, "--out", tmp_path / "a", "--method", "nonsense"), "unknown method")
    other = tmp_path / "other"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    one_line_exit2(lvs("eval", "--dataset", eval_dataset, "--out", other, "--method", "oracle"), "other files")
    assert (other / "mine.txt").read_text() == "keep"
    # a 64x64 policy on a dataset of another resolution
    from train.models import ModelConfig, build_model, save_model

    run_dir = tmp_path / "run128"
    save_model(build_model(ModelConfig(name="lvs", resolution=128)), run_dir)
    one_line_exit2(lvs("eval", "--dataset", eval_dataset, "--out", tmp_path / "b", "--method", run_dir), "resolution")


def test_eval_of_a_run_with_corrupt_weights_is_one_line(eval_dataset, tmp_path):
    from train.models import ModelConfig, build_model, save_model

    run_dir = tmp_path / "broken"
    save_model(build_model(ModelConfig(name="lvs", resolution=64)), run_dir)
    (run_dir / "model.safetensors").write_bytes(b"\xff" * 64)  # a header length far past the file
    r = lvs("eval", "--dataset", eval_dataset, "--out", tmp_path / "c", "--method", run_dir)
    lines = [l for l in r.stderr.strip().splitlines() if l.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert "model.safetensors" in lines[0] and "corrupt" in lines[0]
    assert not (tmp_path / "c").exists()


def test_every_controller_explains_its_last_action(eval_dataset, tmp_path):
    """The Controller protocol's explain(): the 7 action values the last act() chose from (argmax =
    the action) and, for controllers that read one, the correspondence map they saw."""
    from lvs.controllers import Explanation, Oracle
    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv
    from lvs.rollout import run_episode
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController
    from lvs.sources import CorrespondenceSource

    save_model(build_model(ModelConfig(name="lvs", resolution=64)), tmp_path / "m")
    eset = load_episodes(eval_dataset, 2)
    env = ServoNavEnv(scenes=eset.scenes, resolution=64, max_steps=5)
    seen = []

    def hook(obs, info, action, reward, term, trunc, ninfo, ctrl):
        why = ctrl.explain()
        assert isinstance(why, Explanation) and why.values.shape == (7,)
        assert int(np.argmax(why.values)) == action
        seen.append((ctrl.name, why.correspondence is not None))

    ctrls = [Oracle(), IBVS("gt4", "gtdepth"), PolicyController.from_run(tmp_path / "m", CorrespondenceSource(smooth=5))]
    for ctrl in ctrls:
        for ep in eset.episodes:
            run_episode(env, ctrl, ep, on_step=hook)
    env.close()
    assert {n for n, has_map in seen if has_map} == {"m@smooth5"}
    assert {n for n, _ in seen} >= {"oracle", "m@smooth5"}


def test_eval_trained_policy_with_correspondence_sources(eval_dataset, tiny_datasets, tmp_path):
    from train.pretrain import PretrainConfig, run

    train, _ = tiny_datasets
    run_dir = run(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "lvs64", steps=4, batch_size=16,
                                 checkpoint_every=2))
    sib = run(PretrainConfig(dataset=train, model="locomotion", out=tmp_path / "loco64", steps=2, batch_size=8,
                             checkpoint_every=2))
    out = tmp_path / "res"
    r = lvs("eval", "--dataset", eval_dataset, "--out", out, "--episodes", 3, "--method", run_dir,
            "--method", f"{run_dir}@smooth5@sigma4@coverage0.8", "--method", f"{run_dir}@dis", "--method",
            f"{run_dir}@sift", "--method", sib, "--video", 2)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert set(res["methods"]) == {"lvs64", "lvs64@sigma4@coverage0.8@smooth5", "lvs64@dis", "lvs64@sift", "loco64"}
    # the Figure-1 style video: one frame per step of the first 2 episodes (+ 4 held frames each)
    import av

    with av.open(str(out / res["methods"]["lvs64"]["video"])) as v:
        n_frames = sum(1 for _ in v.decode(video=0))
    import csv

    with open(out / "episodes.csv") as f:
        steps = sum(int(r_["steps"]) for r_ in csv.DictReader(f) if r_["method"] == "lvs64" and int(r_["episode"]) < 2)
    assert n_frames == steps + 2 * 4
    assert all(m["episodes"] == 3 for m in res["methods"].values())
    r = lvs("eval", "--dataset", eval_dataset, "--out", tmp_path / "c", "--method", f"{run_dir}@blur3")
    one_line_exit2(r, "@blur3")


def _gt_view_pairs(scene, seed: int, n: int = 3):
    """``n`` (rgb, goal_rgb, GT correspondence) triples: a start pose and a goal 2 steps ahead."""
    from lvs.correspondence import correspondence_map
    from lvs.sim import World

    world = World(scene, 128)
    rng = np.random.default_rng(seed)
    try:
        for _ in range(n):
            start = scene.sample_free_pose(rng, 0.6)
            goal = step_pose(step_pose(start, 3), 4)
            rgb, d = world.render(start)
            grgb, gd = world.render(goal)
            yield rgb, grgb, correspondence_map(d, start, gd, goal, world.intrinsics)
    finally:
        world.close()


def _agreement(est, gt):
    """Share of pixels valid in both maps, and the median offset error there."""
    both = (gt[..., 2] > 0) & (est[..., 2] > 0)
    return both.mean(), np.median(np.hypot(*(est[both][:, :2] - gt[both][:, :2]).T))


def test_dis_correspondence_agrees_with_ground_truth(textured_scene):
    from lvs.sources import dis_correspondence

    errs = []
    for rgb, grgb, gt in _gt_view_pairs(textured_scene, 3):
        cover, err = _agreement(dis_correspondence(rgb, grgb), gt)
        assert cover > 0.2
        errs.append(err)
    assert max(errs) < 1.5, errs


def test_sift_densified_correspondence_agrees_with_ground_truth(textured_scene):
    from lvs.sources import CorrespondenceSource

    src = CorrespondenceSource.parse(["sift"])
    rng = np.random.default_rng(5)
    errs, cover = [], []
    for rgb, grgb, gt in _gt_view_pairs(textured_scene, 5):
        src.reset()
        est = src.apply({"rgb": rgb, "goal_rgb": grgb, "correspondence": gt * np.nan}, rng)  # never reads GT
        c, e = _agreement(est, gt)
        cover.append(c)
        errs.append(e)
    assert min(cover) > 0.1, cover
    assert max(errs) < 4.0, errs  # nearest-match offsets: coarser than dense flow, far below a wrong match


def test_keypoint_matches_do_not_depend_on_what_the_process_ran_before(textured_scene):
    """The epipolar check gives the same inliers on every call for the same two images, also where
    few matches survive the ratio test. OpenCV's legacy FM_RANSAC left its mask unwritten below 15
    matches (here pair 5, 9 matches: mask values 56, 85, ...), so the inliers there came from
    whatever the heap held, and an IBVS episode ended differently as the first episode of a Ray
    worker and deep in a local run. That symptom depended on the heap, so it is checked end to end
    by the Ray eval test; this test pins the behaviour of the USAC check that replaced it."""
    from lvs.sim import World
    from lvs.sources import KeypointMatcher

    world = World(textured_scene, 128)
    rng = np.random.default_rng(11)
    verified = 0
    try:
        for _ in range(30):
            start = textured_scene.sample_free_pose(rng, 0.6)
            goal = start
            for a in rng.integers(1, 5, 4):  # a goal 4 random steps on: often few matches, where RANSAC varied
                goal = step_pose(goal, int(a))
            rgb, _ = world.render(start)
            grgb, _ = world.render(goal)
            m = KeypointMatcher("sift")
            runs = [np.concatenate(m.match(rgb, grgb), 1) for _ in range(4)]
            verified += len(runs[0]) >= 8
            assert all(np.array_equal(runs[0], r) for r in runs[1:])
            assert len(runs[0]) == 0 or len(runs[0]) >= 7  # a model needs 7 points: inliers are all or none
    finally:
        world.close()
    assert verified >= 10


def test_eval_help_lists_every_variant():
    from eval.methods import IBVS_VARIANTS

    r = lvs("eval", "--help")
    assert r.returncode == 0
    flat = " ".join(r.stdout.split()).replace("│", "").replace(" ", "")
    for v in IBVS_VARIANTS + ["oracle", "@smoothK", "@dis", "@corr:CORR_RUN", "ibvs-corr:CORR_RUN-DEPTH"]:
        assert v.replace(" ", "") in flat, v
    from eval.ibvs import DEPTHS, FEATURES
    from lvs.cli import helptext

    assert helptext._IBVS_FEATURES == FEATURES and helptext._IBVS_DEPTHS == DEPTHS


def test_suites_table3_and_noise(eval_dataset, tiny_datasets, tmp_path):
    from eval.runner import EvalConfig, run as run_eval
    from train.pretrain import PretrainConfig, run

    train, _ = tiny_datasets
    run_dir = run(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "lvs64", steps=2, batch_size=8,
                                 checkpoint_every=2))
    res = run_eval(EvalConfig(dataset=eval_dataset, out=tmp_path / "t3", suite="table3", episodes=2,
                              methods=[f"{run_dir}@smooth5"]))
    assert "ibvs-sift-gtdepth" in res["methods"] and "ibvs-gt4-nodepth" in res["methods"]
    md = (tmp_path / "t3" / "table3.md").read_text()
    assert "80.4" in md and "LVS" in md  # the paper's figures beside ours
    res = run_eval(EvalConfig(dataset=eval_dataset, out=tmp_path / "noise", suite="noise", episodes=2, methods=[str(run_dir)]))
    assert len(res["methods"]) == 10 and (tmp_path / "noise" / "noise.png").exists()
    with pytest.raises(Exception, match="needs at least one"):
        EvalConfig(dataset=eval_dataset, out=tmp_path / "x", suite="noise", methods=["oracle"])


def test_suite_table2_labels_finetune_runs_by_their_reward(eval_dataset, tiny_datasets, tmp_path):
    from eval.runner import EvalConfig, run as run_eval
    from train.finetune import FinetuneConfig, run as finetune
    from train.pretrain import PretrainConfig, run as pretrain

    train, _ = tiny_datasets
    init = pretrain(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "pre", steps=2, batch_size=8, checkpoint_every=2))
    runs = []
    for reward, distance in (("dist-minimize", "polar"), ("progress", "pose")):
        runs.append(str(finetune(FinetuneConfig(out=tmp_path / f"ft-{reward}-{distance}", init=init, steps=4, batch_size=16,
                                                learning_starts=16, buffer_size=200, reward=reward, distance=distance,
                                                scenes=["textured_0000"], workers=0, compile=False))))
    run_eval(EvalConfig(dataset=eval_dataset, out=tmp_path / "t2", suite="table2", episodes=2, methods=runs))
    md = (tmp_path / "t2" / "table2.md").read_text()
    assert "DistMinimize + d_polar" in md and "83.5" in md and "Progress + d_pose" in md and "54.9" in md
    with pytest.raises(Exception, match="not one"):
        EvalConfig(dataset=eval_dataset, out=tmp_path / "y", suite="table2", methods=[str(init)])
