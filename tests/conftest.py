import os
import tempfile

import pytest

# textures and other caches go to a per-session temp dir unless the user set one
os.environ.setdefault("LVS_CACHE", os.path.join(tempfile.gettempdir(), "lvs-test-cache"))


@pytest.fixture(scope="session")
def textured_scene():
    from lvs.scenes import make_scene

    return make_scene("textured", 0)


@pytest.fixture(scope="session")
def tiny_datasets(tmp_path_factory):
    """A small real train (6 episodes) and test (3 episodes) dataset at 64x64, made in-process."""
    from datagen.generate import DatagenConfig, run

    root = tmp_path_factory.mktemp("tiny")
    train = run(DatagenConfig(out=root / "train", split="train", episodes=6, seed=1, resolution=64, shard_size=3))
    test = run(DatagenConfig(out=root / "test", split="test", episodes=3, seed=1, resolution=64, shard_size=3))
    return train, test


@pytest.fixture(scope="session")
def tiny_val(tmp_path_factory):
    """A small real val-split dataset (3 episodes at 64x64) for the choosing that --val does."""
    from datagen.generate import DatagenConfig, run

    return run(DatagenConfig(out=tmp_path_factory.mktemp("tinyval") / "val", split="val", episodes=3, seed=1,
                             resolution=64, shard_size=3))


@pytest.fixture(scope="session")
def corr_run(tiny_datasets, tiny_val, tmp_path_factory):
    """A tiny correspondence estimator run (6 real training steps on ``tiny_datasets``' train set)."""
    from train.corrtrain import CorrTrainConfig, run

    train, _ = tiny_datasets
    out = tmp_path_factory.mktemp("corr") / "corr"
    run(CorrTrainConfig(dataset=train, out=out, steps=6, batch_size=4, val=tiny_val, eval_every=3, checkpoint_every=3,
                        val_pairs=8))
    return out
