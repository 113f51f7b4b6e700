"""The benchmarks build their policies from the presets as they stand (a recipe change once broke three)."""

from abc_core.models.policy import ABCPolicy
from abc_core.train.checkpoint import load_checkpoint
from bench import eval as bench_eval
from bench import privileged
from bench import train as bench_train


def test_each_benchmark_builds_its_policies(tmp_path):
    assert ABCPolicy(bench_train.tiny()).config.conditioning == "adaln"  # the tiny recipe, less the state target
    assert privileged.privileged_policy(1).config.state_dim == 14 + privileged.POSE_DIM
    assert load_checkpoint(bench_eval.tiny_checkpoint(tmp_path)).policy.config.preset == "tiny"
