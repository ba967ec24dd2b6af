"""The benchmarks' own pieces run on the default configs (`lvs benchmark` is long; these parts are not)."""

import math

import pytest


@pytest.mark.parametrize("amp,channels_last", [(False, False), (True, True)])
def test_update_benchmark_runs_the_default_finetune_update(amp, channels_last):
    """One DQN update of the default finetune (its expert-margin loss included), as the finetune
    benchmark times it, at a small size."""
    from train.bench import _update_ms

    ms = _update_ms(64, 8, 1, amp, channels_last, False)
    assert math.isfinite(ms) and ms > 0
