"""The benchmarks build their policies from the presets as they stand (a recipe change once broke three)."""

from abc_core.models.policy import ABCPolicy
from abc_core.train.checkpoint import load_checkpoint
from bench import eval as bench_eval
from bench import privileged, vla_connectors
from bench import robot as bench_robot
from bench import train as bench_train


def test_each_benchmark_builds_its_policies(tmp_path):
    assert ABCPolicy(bench_train.tiny()).config.conditioning == "adaln"  # the tiny recipe, less the state target
    assert privileged.privileged_policy(1).config.state_dim == 34 + privileged.POSE_DIM  # tool space, and the pose
    recipe = {"conditioning": "estimate", "environment_input": True, "environment_at": "start"}  # the image policy's
    assert privileged.privileged_policy(1, recipe).config.conditioning == "adaln"  # reads the pose in its state
    assert load_checkpoint(bench_eval.untrained_checkpoint(tmp_path)).policy.config.preset == "tiny"
    assert vla_connectors.VLA_CONNECTORS == ("adaln", "xattn", "xattn-fast")
    flops = bench_train.vla_flops(1)  # vla-4b on the meta device
    assert 15 < flops["backbone"] < 20 and 0 < flops["head"] < 0.1
    ticks = bench_robot.jitter(60.0, spin=True, busy=False, seconds=0.5)
    assert 20 <= ticks["ticks"] <= 35 and ticks["p50"] < 5000  # a node ticked at its rate, timed by its messages
