"""Real small datagen runs through the CLI, read back with stock LeRobotDataset."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lvs import features as F
from lvs.correspondence import min_overlap
from lvscli import lvs, one_line_exit2

RES = 64


def datagen(out, split="train", episodes=4, seed=0, workers=1, extra=()):
    r = lvs("datagen", "--out", out, "--split", split, "--episodes", episodes, "--seed", seed,
            "--resolution", RES, "--workers", workers, "--shard-size", 2, *extra)
    assert r.returncode == 0, r.stderr[-3000:]
    return Path(out)


@pytest.fixture(scope="module")
def train_ds(tmp_path_factory):
    return datagen(tmp_path_factory.mktemp("dg") / "train", episodes=4, workers=1)


@pytest.fixture(scope="module")
def train_ds_2workers(tmp_path_factory):
    return datagen(tmp_path_factory.mktemp("dg") / "train2", episodes=4, workers=2)


@pytest.fixture(scope="module")
def test_ds(tmp_path_factory):
    return datagen(tmp_path_factory.mktemp("dg") / "test", split="test", episodes=3)


def _open(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("lvs/test", root=root, video_backend="pyav", depth_output_unit="m")


class _Cols(dict):
    def __len__(self):
        return len(self["episode_index"])


def _columns(root):
    """The parquet columns of every frame, ordered by (episode, frame) - what is stored, no decoding."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").rglob("*.parquet"))
    t = pa.concat_tables([pq.read_table(f, columns=["episode_index", "frame_index", F.ACTION, F.STATE, F.CORRESPONDENCE])
                          for f in files])
    ep = np.asarray(t["episode_index"].to_pylist())
    fr = np.asarray(t["frame_index"].to_pylist())
    order = np.lexsort((fr, ep))
    cols = _Cols(episode_index=ep[order], frame_index=fr[order])
    for k in (F.ACTION, F.STATE, F.CORRESPONDENCE):
        vals = t[k].to_pylist()
        cols[k] = np.asarray([vals[i] for i in order], dtype=np.float32)
    return cols


def test_stock_lerobot_opens_and_every_feature_decodes(train_ds):
    ds = _open(train_ds)
    meta = json.loads((train_ds / "meta" / "lvs.json").read_text())
    assert ds.num_episodes == 4 == len(meta["episodes"])
    assert ds.num_frames == sum(e["oracle_steps"] for e in meta["episodes"])
    item = ds[0]
    n = RES
    expect = {
        F.RGB: ((3, n, n), "float32"),
        F.GOAL_RGB: ((3, n, n), "float32"),
        F.DEPTH: ((1, n, n), "float32"),
        F.GOAL_DEPTH: ((1, n, n), "float32"),
        F.CORRESPONDENCE: ((n, n, 3), "float32"),
        F.STATE: ((3,), "float32"),
        F.GOAL_POSE: ((3,), "float32"),
        F.ORACLE_VALUES: ((7,), "float32"),
    }
    for key, (shape, dtype) in expect.items():
        assert tuple(item[key].shape) == shape, key
        assert str(item[key].dtype) == f"torch.{dtype}", key
    assert str(item[F.ACTION].dtype) == "torch.int64"
    assert str(item[F.DONE].dtype) == "torch.bool" and str(item[F.SUCCESS].dtype) == "torch.bool"
    info = json.loads((train_ds / "meta" / "info.json").read_text())
    assert info["features"][F.ACTION]["shape"] == [1] and info["features"][F.CORRESPONDENCE]["dtype"] == "float16"
    assert info["features"][F.DEPTH]["info"]["is_depth_map"] is True
    # depth is metric and exact (lossless TIFF): compare with a fresh render of the stored pose
    from lvs.scenes import load_scene
    from lvs.sim import World

    ep0 = meta["episodes"][0]
    world = World(load_scene(ep0["scene"]), n)
    rgb, depth = world.render(ep0["start_pose"])
    world.close()
    assert np.allclose(item[F.DEPTH][0].numpy(), depth, atol=1e-4)
    assert np.abs(item[F.RGB].permute(1, 2, 0).numpy() * 255 - rgb).max() <= 1
    for k in ("intrinsics", "camera_height", "robot_radius", "actions", "split", "seed", "scenes", "max_steps", "generator"):
        assert k in meta
    assert len(meta["actions"]) == 7


def test_first_frames_meet_overlap_and_episodes_end_in_success(train_ds):
    df = _columns(train_ds)
    ds = _open(train_ds)
    meta = json.loads((train_ds / "meta" / "lvs.json").read_text())
    need = min_overlap(RES, RES)
    for e in meta["episodes"]:
        rows = np.nonzero(df["episode_index"] == e["episode_index"])[0]
        assert e["overlap_px"] >= need
        assert e["range"] in ("short", "mid", "long")
        assert len(rows) == e["oracle_steps"]
        # the stored first-frame map (float16 in parquet) meets the threshold too
        assert int((df[F.CORRESPONDENCE][rows[0]][..., 2] > 0.5).sum()) >= need
    for ep in range(ds.num_episodes):
        start = ds.meta.episodes[ep]["dataset_from_index"]
        end = ds.meta.episodes[ep]["dataset_to_index"] - 1
        first, last = ds[start], ds[end]
        valid = int((first[F.CORRESPONDENCE][..., 2] > 0.5).sum())
        assert valid >= need
        assert bool(last[F.SUCCESS]) and bool(last[F.DONE])
        assert not bool(first[F.DONE]) or start == end
        assert np.hypot(*(last[F.GOAL_POSE][:2] - last[F.STATE][:2]).numpy()) < 0.2 + 0.1 + 1e-5


def test_train_and_test_use_disjoint_scenes(train_ds, test_ds):
    a = json.loads((train_ds / "meta" / "lvs.json").read_text())
    b = json.loads((test_ds / "meta" / "lvs.json").read_text())
    assert a["split"] == "train" and b["split"] == "test"
    used_a = {e["scene"] for e in a["episodes"]}
    used_b = {e["scene"] for e in b["episodes"]}
    assert not set(a["scenes"]) & set(b["scenes"]) and not used_a & used_b


def test_workers_do_not_change_the_data(train_ds, train_ds_2workers):
    a, b = _columns(train_ds), _columns(train_ds_2workers)
    assert len(a) == len(b) > 0
    for k in ("episode_index", "frame_index", F.ACTION, F.STATE, F.CORRESPONDENCE):
        assert np.array_equal(a[k], b[k]), k


def test_killed_run_resumes_to_exactly_n_episodes(tmp_path):
    out = tmp_path / "ds"
    work = tmp_path / ".ds.lvs-work"
    args = [sys.executable, "-m", "lvs.cli.app", "datagen", "--out", str(out), "--episodes", "6", "--resolution",
            str(RES), "--shard-size", "1", "--seed", "3"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not (work / "shard-00001").exists():
        time.sleep(0.2)
    time.sleep(0.7)  # somewhere in the middle of a later shard
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists() or not (out / "meta" / "lvs.json").exists()
    assert work.exists()
    r = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ds = _open(out)
    meta = json.loads((out / "meta" / "lvs.json").read_text())
    assert ds.num_episodes == 6
    assert [e["episode_index"] for e in meta["episodes"]] == list(range(6))
    df = _columns(out)
    assert sorted(set(df["episode_index"].tolist())) == list(range(6))
    pairs = list(zip(df["episode_index"].tolist(), df["frame_index"].tolist()))
    assert len(pairs) == len(set(pairs))
    assert len(df) == sum(e["oracle_steps"] for e in meta["episodes"])
    assert not work.exists()


def test_bad_inputs_one_line_exit_2_and_nothing_touched(tmp_path, train_ds):
    def snapshot(p):
        return {str(f): f.stat().st_mtime_ns for f in Path(p).rglob("*")} if Path(p).exists() else None

    before = snapshot(train_ds)
    cases = [
        (["--out", tmp_path / "a", "--episodes", 0], "--episodes"),
        (["--out", tmp_path / "a", "--episodes", -3], "--episodes"),
        (["--out", tmp_path / "a", "--split", "validation"], "split"),
        (["--out", tmp_path / "a", "--resolution", 100], "resolution"),
        (["--out", train_ds, "--episodes", 4, "--resolution", RES, "--shard-size", 2], "--overwrite"),
    ]
    f = tmp_path / "file.txt"
    f.write_text("mine")
    cases.append((["--out", f], "is a file"))
    other = tmp_path / "other"
    (other / "meta").mkdir(parents=True)
    (other / "meta" / "info.json").write_text("{}")
    cases.append((["--out", other, "--overwrite"], "other files"))
    for args, needle in cases:
        r = lvs("datagen", *args)
        line = one_line_exit2(r)
        assert needle in line, line
    assert f.read_text() == "mine"
    assert (other / "meta" / "info.json").read_text() == "{}"
    assert snapshot(train_ds) == before
    assert not (tmp_path / "a").exists()


def test_datagen_in_process_leaves_no_process_wide_state(tmp_path):
    """`lvs demo` runs datagen, then pretrain and finetune, in one process: datagen silences the
    libraries' progress bars only while it runs, so the later stages' bars still show."""
    code = f"""
import io, logging, os
from datagen.generate import DatagenConfig, run
level = logging.getLogger().level
run(DatagenConfig(out={str(tmp_path / 'd')!r}, split="train", episodes=1, seed=0, resolution=64, shard_size=1))
from tqdm import tqdm
import datasets
bar = tqdm(total=1, file=io.StringIO())
print(bar.disable, os.environ.get("TQDM_DISABLE"), logging.getLogger().level == level, datasets.is_progress_bar_enabled())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["False", "None", "True", "True"], r.stdout


def test_merge_equals_lerobot_aggregate_datasets(tmp_path):
    """datagen/merge.py rewrites only the index columns; the dataset it writes must be the one
    LeRobot's own aggregate_datasets writes from the same shards."""
    import pyarrow.parquet as pq
    from lerobot.datasets.aggregate import aggregate_datasets

    from datagen.generate import DatagenConfig, write_shard
    from datagen.output import quiet_libraries
    from datagen.merge import merge_shards

    cfg = DatagenConfig(out=tmp_path / "ds", split="train", episodes=4, seed=2, resolution=RES, shard_size=2)
    cfg.work.mkdir(parents=True)
    shards = [cfg.work / f"shard-{k:05d}" for k in range(2)]
    ids = [f"lvs/s{k}" for k in range(2)]
    with quiet_libraries():
        for k in range(2):
            write_shard(cfg, k)
        merge_shards(shards, ids, "lvs/ours", tmp_path / "ours", lambda fn, jobs: [fn(*a) for a in jobs])
        aggregate_datasets(repo_ids=ids, aggr_repo_id="lvs/theirs", roots=shards, aggr_root=tmp_path / "theirs",
                           concatenate_data=False)
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    files = sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(ours) for p in ours.rglob("*") if p.is_file())
    assert any(str(f).startswith("data/") for f in files)
    for f in files:
        if f.suffix == ".parquet":
            a, b = pq.read_table(ours / f), pq.read_table(theirs / f)
            assert a.column_names == b.column_names, f
            for c in a.column_names:
                assert a[c].equals(b[c]), (f, c)
        else:
            assert json.loads((ours / f).read_text()) == json.loads((theirs / f).read_text()), f
