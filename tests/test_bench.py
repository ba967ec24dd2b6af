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


def test_bfloat16_autocast_is_on_only_where_the_cpu_has_it_in_hardware(tmp_path):
    """An emulated bfloat16 (AVX2) made a finetune update 7x slower, so the default follows the CPU."""
    from lvs.proc import bf16_native
    from train.configs import FinetuneConfig

    flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split()
    assert bf16_native() == ("amx_bf16" in flags or "avx512_bf16" in flags)
    assert FinetuneConfig(out=tmp_path / "f", model="lvs").amp is None  # resolved by the run
    assert FinetuneConfig(out=tmp_path / "g", model="lvs", amp=True).amp is True


def test_finetune_benchmark_names_the_variant_finetune_runs_here():
    from lvs.proc import bf16_native
    from train.bench import bench_finetune

    r = bench_finetune(resolution=64, seconds=0.3, reps=1, compile=False)
    assert r["bf16_native"] == bf16_native()
    assert r["default_variant"] == ("channels_last_bf16" if bf16_native() else "channels_last")
    assert r["update_ms_64_" + r["default_variant"]] > 0 and r["collector_env_steps_per_s_64_2_workers"] > 0
