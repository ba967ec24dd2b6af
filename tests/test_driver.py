"""DAgger's data: `lvs datagen --driver` records another controller's rollouts of the oracle-checked
pairs, labelled by the oracle at every visited state; and the estimator trained on them
(`lvs pretrain --model corr --extra-dataset ... --init ...`)."""

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lvs import features as F
from lvscli import lvs, one_line_exit2
from test_datagen import RES, datagen

COLS = ["episode_index", "frame_index", F.ACTION, F.STATE, F.REWARD, F.ORACLE_VALUES, F.CORRESPONDENCE]


def _table(root, extra=()):
    files = sorted((Path(root) / "data").rglob("*.parquet"))
    t = pa.concat_tables([pq.read_table(f, columns=COLS + list(extra)) for f in files])
    order = np.lexsort((np.asarray(t["frame_index"].to_pylist()), np.asarray(t["episode_index"].to_pylist())))
    return {k: np.asarray([t[k].to_pylist()[i] for i in order], dtype=np.float32) for k in COLS + list(extra)}


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return datagen(tmp_path_factory.mktemp("drv") / "plain", episodes=4)


def test_the_oracle_as_driver_gives_the_oracle_dataset_back(plain, tmp_path):
    """Same pairs, same states; the label and the analytic reward of the oracle's action match what
    the env gave the oracle's own rollout."""
    driven = datagen(tmp_path / "oracle-driven", episodes=4, extra=("--driver", "oracle"))
    a, b = _table(plain), _table(driven, [F.DRIVER_ACTION])
    for k in COLS:
        np.testing.assert_allclose(b[k], a[k], atol=1e-5, err_msg=k)
    np.testing.assert_array_equal(b[F.DRIVER_ACTION], b[F.ACTION])


def test_another_driver_visits_other_states_labelled_by_the_oracle(plain, tmp_path):
    driven = datagen(tmp_path / "ibvs-driven", episodes=4, extra=("--driver", "ibvs-gt4-constdepth"))
    a, b = _table(plain), _table(driven, [F.DRIVER_ACTION])
    assert np.array_equal(np.unique(a["episode_index"]), np.unique(b["episode_index"]))
    first = lambda t: t[F.STATE][t["frame_index"] == 0]  # noqa: E731  (the pairs are the oracle-checked ones)
    np.testing.assert_allclose(first(b), first(a), atol=1e-5)
    assert len(a[F.STATE]) != len(b[F.STATE]) or not np.allclose(a[F.STATE], b[F.STATE], atol=1e-3)
    np.testing.assert_array_equal(b[F.ACTION].ravel(), np.argmax(b[F.ORACLE_VALUES], 1))  # the oracle's label at each state
    assert (b[F.DRIVER_ACTION].ravel() != b[F.ACTION].ravel()).any() and (b[F.REWARD] >= 0).all()


def test_a_bad_driver_is_one_line_and_writes_nothing(tmp_path):
    r = lvs("datagen", "--out", tmp_path / "x", "--split", "train", "--episodes", 2, "--resolution", RES,
            "--driver", "no/such/run")
    assert "unknown method" in one_line_exit2(r)
    assert not (tmp_path / "x").exists()


def test_the_estimator_trains_on_driven_frames_from_an_init(plain, tmp_path):
    from lvs.corrnet import CorrConfig
    from train.corrtrain import CorrTrainConfig, run
    from train.data import TrainData
    from lvs.errors import UserError

    driven = datagen(tmp_path / "oracle-driven", episodes=2, extra=("--driver", "oracle"))
    first = run(CorrTrainConfig(dataset=plain, out=tmp_path / "c0", steps=2, batch_size=2,
                                model=CorrConfig(dim=32, layers=1, dustbin=False)))
    a, b = TrainData.load(plain), TrainData.load(driven)
    u = TrainData.load_union([plain, driven])
    assert len(u) == len(a) + len(b)
    i = len(a) + 1  # a frame of the second part keeps its own goal image and its own episode
    np.testing.assert_array_equal(u.goal_rgb[u.goal_of[i]], b.goal_rgb[b.goal_of[1]])
    assert not set(u.episode[:len(a)]) & set(u.episode[len(a):])
    assert not u.has_next[len(a) - 1]  # no frame "follows" across the seam
    np.testing.assert_array_equal(u.held_of[len(a):] >= len(a), b.held_of >= 0)
    cfg = CorrTrainConfig(dataset=plain, extra=[driven], init=first, out=tmp_path / "c1", steps=1, batch_size=2)
    assert cfg.model.dim == 32 and cfg.model.dustbin is False  # the model of the init run
    run(cfg)
    with pytest.raises(UserError, match="train-split"):
        CorrTrainConfig(dataset=plain, extra=[datagen(tmp_path / "val", split="val", episodes=1)], out=tmp_path / "c2")


def test_the_policy_pretrains_on_a_union_and_refuses_a_val_extra(plain, tmp_path):
    """`lvs pretrain --model lvs --extra-dataset`: DAgger's aggregate of the rounds; the extra
    dataset is part of the run's identity, and only a train split may join."""
    import json

    driven = datagen(tmp_path / "ibvs-driven", episodes=2, extra=("--driver", "ibvs-gt4-constdepth"))
    out = tmp_path / "p"
    r = lvs("pretrain", "--dataset", plain, "--extra-dataset", driven, "--out", out, "--steps", 2, "--batch-size", 4)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "config.json").read_text())["identity"]["extra"] == [str(driven.resolve())]
    r = lvs("pretrain", "--dataset", plain, "--out", out, "--steps", 2, "--batch-size", 4)  # same folder, no extra
    assert r.returncode == 2 and (out / "model.safetensors").exists()
    val = datagen(tmp_path / "val", split="val", episodes=1)
    assert "train-split" in one_line_exit2(lvs("pretrain", "--dataset", plain, "--extra-dataset", val,
                                               "--out", tmp_path / "q", "--steps", 1))
    assert not (tmp_path / "q").exists()
