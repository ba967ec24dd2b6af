"""The configs: light (no torch), documented field by field, the CLI's defaults read from them, and
offline training code free of the simulator."""

import dataclasses
import subprocess
import sys

import pytest

from train.configs import FinetuneConfig, ModelConfig, PretrainConfig, doc


def test_configs_and_offline_training_import_neither_torch_nor_pybullet():
    code = ("import sys, train.configs, lvs.cli.app; assert 'torch' not in sys.modules, 'torch';"
            "import train.pretrain, train.finetune, train.data, train.rundir, eval.report;"
            "print('pybullet' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "False"


@pytest.mark.parametrize("cls", [ModelConfig, PretrainConfig, FinetuneConfig])
def test_every_field_has_a_one_line_doc(cls):
    for f in dataclasses.fields(cls):
        d = doc(cls, f.name)
        assert d and "\n" not in d, f.name


def test_cli_defaults_are_the_dataclass_defaults():
    import inspect

    from lvs.cli import app

    for command, cls, renamed in ((app.pretrain, PretrainConfig, {}), (app.finetune, FinetuneConfig, {"scene": "scenes"}),
                                  (app.pretrain, ModelConfig, {"model": "name", "valid_mask": "use_valid_mask"})):
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for name, param in inspect.signature(command).parameters.items():
            f = fields.get(renamed.get(name, name))
            if f is None or f.default is dataclasses.MISSING or param.default is None:
                continue
            assert param.default == f.default, (cls.__name__, name)


def test_bad_values_name_the_option():
    from lvs.errors import UserError

    with pytest.raises(UserError, match="--head-dropout needs"):
        ModelConfig(head_dropout=0.5)
    with pytest.raises(UserError, match="--coords applies"):
        ModelConfig(name="siamese", coords=True)
    with pytest.raises(UserError, match="--eps-end"):
        FinetuneConfig(out="x", model="lvs", eps_start=0.01, eps_end=0.5)
    with pytest.raises(UserError, match="--threads must be positive"):
        FinetuneConfig(out="x", model="lvs", threads=0)
    with pytest.raises(UserError, match="--scene"):
        FinetuneConfig(out="x", model="lvs", scenes=["nowhere_0001"])
