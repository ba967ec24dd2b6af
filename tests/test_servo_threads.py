"""A closed-loop servo runs on one torch thread (``lvs.proc.use_servo_threads``), and ``lvs eval``
gives a caller that trains next (the demo) its threads back."""

import torch


def test_eval_runs_its_episodes_on_one_thread_and_restores_the_callers(tmp_path, monkeypatch):
    from datagen.generate import DatagenConfig, run as datagen
    from eval import runner

    test = datagen(DatagenConfig(out=tmp_path / "test", split="test", episodes=2, seed=4, resolution=64))
    seen = []
    score = runner.score_episodes
    monkeypatch.setattr(runner, "score_episodes", lambda *a, **k: (seen.append(torch.get_num_threads()), score(*a, **k))[1])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        res = runner.run(runner.EvalConfig(dataset=test, out=tmp_path / "res", methods=["oracle"]))
        assert res["methods"]["oracle"]["episodes"] == 2 and seen == [1]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
